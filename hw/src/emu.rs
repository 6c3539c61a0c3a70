//! A simulated QUBE in the device's *raw* conventions, shared by the emulated SPI peer
//! ([`crate::spi::emu`]) and the emulated HIL library (`hw/emu-hil`).
//!
//! It plays the hardware, not the model: encoder counts (2048/rev, quantised, zeroable), the
//! raw voltage sign (`V_raw = -V_model` under the spec's default [`SignMap`]), the amplifier's
//! saturation, stall detection (stalled with more than 5 V applied), the stall error after
//! about 3 s of that (the amplifier then disables itself until it is disabled and re-enabled),
//! an injectable amplifier fault, mechanical end stops and static friction.
//!
//! The physics is `qube_plant`'s nonlinear model integrated with RK4 sub-steps. It sits behind
//! this one small type so it can be swapped for `qube_plant::sim::Simulator` without touching
//! the peers.

use qube_plant::device::{RawSample, SignMap};
use qube_plant::integrate::{self, Method};
use qube_plant::{Model, Params, State};

/// Settings of the emulated plant. `Default` is the QUBE-Servo 2 on HIL (+-15 V amplifier).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmuPlantConfig {
    /// The "true" plant parameters.
    pub params: Params,
    /// The raw<->model map the hardware obeys (the spec's default).
    pub sign: SignMap,
    /// Initial state in model units `[theta, alpha, theta_dot, alpha_dot]`.
    pub x0: [f64; 4],
    /// Amplifier saturation \[V\] (15 V on HIL; the SPI duty cycle reaches the 24 V supply).
    pub v_max: f64,
    /// Integration sub-step \[s\].
    pub substep: f64,
    /// Mechanical end stops at +-this arm angle \[rad\] from the start position, if any.
    pub end_stop_rad: Option<f64>,
    /// Below this arm speed [rad/s] with more than `stall_volts` applied, the motor counts as stalled.
    pub stall_speed: f64,
    /// Voltage above which a stalled motor raises "stall detected" \[V\].
    pub stall_volts: f64,
    /// Time of continuous stall before "stall error" \[s\].
    pub stall_error_s: f64,
    /// Simulate static (Coulomb) friction `Params::tau_s` on the arm.
    pub friction: bool,
}

impl Default for EmuPlantConfig {
    fn default() -> Self {
        Self {
            params: Params::default(),
            sign: SignMap::default(),
            x0: [0.0; 4],
            v_max: 15.0,
            substep: 5e-4,
            end_stop_rad: Some(137f64.to_radians()),
            stall_speed: 0.5,
            stall_volts: 5.0,
            stall_error_s: 3.0,
            friction: true,
        }
    }
}

/// The emulated plant and amplifier.
#[derive(Debug, Clone)]
pub struct EmuPlant {
    cfg: EmuPlantConfig,
    model: Model,
    x: State,
    t: f64,
    v_cmd: f64,
    enabled: bool,
    stall_time: f64,
    stall_detected: bool,
    stall_error: bool,
    amp_fault: bool,
    zero: [i32; 2],
    sign: SignMap,
}

impl EmuPlant {
    /// An emulated plant at rest hanging down, amplifier off.
    pub fn new(cfg: EmuPlantConfig) -> Self {
        let mut sign = cfg.sign;
        sign.theta_offset = 0.0;
        Self {
            model: Model::new(&cfg.params),
            x: State::from(cfg.x0),
            cfg,
            t: 0.0,
            v_cmd: 0.0,
            enabled: false,
            stall_time: 0.0,
            stall_detected: false,
            stall_error: false,
            amp_fault: false,
            zero: [0; 2],
            sign,
        }
    }

    /// Command the amplifier (raw volts); saturated at `v_max`, non-finite -> 0.
    pub fn set_voltage(&mut self, v_raw: f64) {
        self.v_cmd = if v_raw.is_finite() {
            v_raw.clamp(-self.cfg.v_max, self.cfg.v_max)
        } else {
            0.0
        };
    }

    /// The last commanded raw voltage (whether or not the amplifier passes it).
    pub fn commanded_voltage(&self) -> f64 {
        self.v_cmd
    }

    /// Enable or disable the amplifier. Disabling clears a stall error (as on the device).
    pub fn set_enable(&mut self, on: bool) {
        if !on {
            self.stall_error = false;
            self.stall_time = 0.0;
            self.stall_detected = false;
        }
        self.enabled = on;
    }

    /// The amplifier is enabled.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Inject (or clear) an amplifier fault (over-temperature shutdown).
    pub fn set_amp_fault(&mut self, on: bool) {
        self.amp_fault = on;
    }

    /// The voltage the motor actually sees (raw sign).
    pub fn applied_voltage(&self) -> f64 {
        if self.enabled && !self.stall_error && !self.amp_fault {
            self.v_cmd
        } else {
            0.0
        }
    }

    /// Advance the physics by `dt` seconds with the current command held.
    pub fn advance(&mut self, dt: f64) {
        if dt <= 0.0 {
            return;
        }
        let n = (dt / self.cfg.substep).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        for _ in 0..n {
            let v_model = self.sign.volts_to_model(self.applied_voltage());
            self.x = if self.cfg.friction && self.cfg.params.tau_s > 0.0 {
                // Smoothed Coulomb friction (0.05 rad/s band keeps RK4 stable at 0.5 ms).
                let tau_s = self.cfg.params.tau_s;
                let m = self.model;
                let f = |x: &State| m.f_with_torque(x, v_model, -tau_s * (x[2] / 0.05).tanh());
                let k1 = f(&self.x);
                let k2 = f(&(self.x + k1 * (0.5 * h)));
                let k3 = f(&(self.x + k2 * (0.5 * h)));
                let k4 = f(&(self.x + k3 * h));
                self.x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
            } else {
                integrate::step(&self.model, Method::Rk4, &self.x, v_model, h)
            };
            if let Some(stop) = self.cfg.end_stop_rad {
                if self.x[0] > stop {
                    self.x[0] = stop;
                    self.x[2] = self.x[2].min(0.0);
                } else if self.x[0] < -stop {
                    self.x[0] = -stop;
                    self.x[2] = self.x[2].max(0.0);
                }
            }
            let v = self.applied_voltage();
            self.stall_detected =
                v.abs() > self.cfg.stall_volts && self.x[2].abs() < self.cfg.stall_speed;
            if self.stall_detected {
                self.stall_time += h;
                if self.stall_time >= self.cfg.stall_error_s {
                    self.stall_error = true;
                }
            } else {
                self.stall_time = 0.0;
            }
            self.t += h;
        }
    }

    fn abs_counts(&self) -> (i32, i32) {
        self.sign.counts_from_model(self.x[0], self.x[1])
    }

    /// What the device reports now, in raw units.
    pub fn sample(&self) -> RawSample {
        let (e0, e1) = self.abs_counts();
        let k = self.sign.rad_per_count();
        let v_model = self.sign.volts_to_model(self.applied_voltage());
        let p = &self.cfg.params;
        let i_model = (v_model - p.Km * self.x[2]) / p.Rm;
        RawSample {
            enc0: e0.wrapping_sub(self.zero[0]),
            enc1: e1.wrapping_sub(self.zero[1]),
            tach0_cps: Some(self.x[2] / (self.sign.theta_sign * k)),
            current_a: i_model * self.sign.current_sign,
            amp_fault: self.amp_fault,
            stall_detected: self.stall_detected,
            stall_error: self.stall_error,
            t_hw: Some(self.t),
        }
    }

    /// Zero the chosen encoder counters at the current position.
    pub fn zero_encoders(&mut self, arm: bool, pendulum: bool) {
        self.preset_encoders(arm.then_some(0), pendulum.then_some(0));
    }

    /// Preset the chosen encoder counters to the given values.
    pub fn preset_encoders(&mut self, enc0: Option<i32>, enc1: Option<i32>) {
        let (e0, e1) = self.abs_counts();
        if let Some(v) = enc0 {
            self.zero[0] = e0.wrapping_sub(v);
        }
        if let Some(v) = enc1 {
            self.zero[1] = e1.wrapping_sub(v);
        }
    }

    /// The true state in model units.
    pub fn state(&self) -> [f64; 4] {
        [self.x[0], self.x[1], self.x[2], self.x[3]]
    }

    /// Overwrite the true state (tests: disturbances, hand motion in `qube check`).
    pub fn set_state(&mut self, x: [f64; 4]) {
        self.x = State::from(x);
    }

    /// Simulated time \[s\].
    pub fn time(&self) -> f64 {
        self.t
    }

    /// The settings it was built with.
    pub fn config(&self) -> &EmuPlantConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positive_raw_volts_raise_enc0() {
        // R1 of the spec: +V_raw increases encoder-0 counts.
        let mut p = EmuPlant::new(EmuPlantConfig::default());
        p.set_enable(true);
        p.set_voltage(2.0);
        p.advance(0.2);
        let s = p.sample();
        assert!(s.enc0 > 20, "enc0 = {}", s.enc0);
        assert!(s.tach0_cps.unwrap() > 0.0);
        // and the model's theta decreases (theta = -enc0)
        assert!(p.state()[0] < 0.0);
    }

    #[test]
    fn disabled_amplifier_passes_nothing() {
        let mut p = EmuPlant::new(EmuPlantConfig::default());
        p.set_voltage(5.0);
        p.advance(0.2);
        assert_eq!(p.sample().enc0, 0);
        assert_eq!(p.applied_voltage(), 0.0);
    }

    #[test]
    fn stall_detect_then_error_then_cleared_by_disable() {
        let mut p = EmuPlant::new(EmuPlantConfig::default());
        p.set_enable(true);
        p.set_voltage(8.0);
        // Reaches the end stop well within 1 s, then stalls.
        p.advance(1.0);
        let s = p.sample();
        assert!(s.stall_detected && !s.stall_error);
        p.advance(3.1);
        let s = p.sample();
        assert!(s.stall_error);
        assert_eq!(p.applied_voltage(), 0.0, "the amplifier disables itself");
        p.set_enable(false);
        p.set_enable(true);
        assert!(!p.sample().stall_error);
    }

    #[test]
    fn zeroing_and_saturation() {
        let mut p = EmuPlant::new(EmuPlantConfig {
            x0: [0.3, 0.2, 0.0, 0.0],
            ..Default::default()
        });
        assert_ne!(p.sample().enc0, 0);
        p.zero_encoders(true, true);
        let s = p.sample();
        assert_eq!((s.enc0, s.enc1), (0, 0));
        p.set_voltage(40.0);
        assert_eq!(p.commanded_voltage(), 15.0);
        p.set_voltage(f64::NAN);
        assert_eq!(p.commanded_voltage(), 0.0);
    }
}
