//! Device I/O: the one trait the control loop talks to, whatever is behind it (the simulator,
//! the QUBE over Quanser's HIL library, the QUBE over SPI, an emulator).
//!
//! Backends speak the device's *raw* conventions (encoder counts, raw volts, fault bits);
//! [`SignMap`] is the single place where raw values become model units and back
//! (`../shared/hardware/QUBE_HARDWARE.md` section 3.2).

use crate::files::KeyError;
use serde::{Deserialize, Serialize};

/// One sample as the device reports it, in its own units and signs.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RawSample {
    /// Arm (motor) encoder, counts.
    pub enc0: i32,
    /// Pendulum encoder, counts.
    pub enc1: i32,
    /// Motor tachometer, counts/s, where the device has one.
    pub tach0_cps: Option<f64>,
    /// Motor current sense, amperes (raw sign).
    pub current_a: f64,
    /// Amplifier fault input (over-temperature shutdown).
    pub amp_fault: bool,
    /// Stall detected (stalled with more than 5 V applied).
    pub stall_detected: bool,
    /// Stall error (stall detected for about 3 s; the amplifier disables itself).
    pub stall_error: bool,
    /// Hardware timestamp of the sample in seconds, where the device has one.
    pub t_hw: Option<f64>,
}

/// Errors from a device backend. The message carries the backend's own error text.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// The backend could not be opened (library missing, board not found, already open).
    #[error("cannot open device: {0}")]
    Open(String),
    /// A read failed (the loop must treat this as a fault).
    #[error("device read failed: {0}")]
    Read(String),
    /// A write failed.
    #[error("device write failed: {0}")]
    Write(String),
    /// A start-up check failed (e.g. wrong SPI device ID, encoders not still).
    #[error("device check failed: {0}")]
    Check(String),
}

/// Whatever the loop talks to. Implementations must make `safe_stop` idempotent and infallible.
pub trait QubeIo: Send {
    /// Read one sample. A hardware-clocked backend blocks until the next sample (it then paces
    /// the loop; see [`QubeIo::paces_loop`]); the simulator advances its physics by one period.
    fn read(&mut self) -> Result<RawSample, DeviceError>;
    /// Command the motor with `v_raw` volts in the device's sign, optionally setting the LED.
    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError>;
    /// Enable or disable the motor amplifier.
    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError>;
    /// Zero the chosen encoders at their current position.
    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError>;
    /// 0 V, amplifier off, LED red. Never fails; safe to call repeatedly and from Drop.
    fn safe_stop(&mut self);
    /// True when `read` blocks on a hardware clock, so the loop must not sleep on its own.
    fn paces_loop(&self) -> bool {
        false
    }
    /// A short name for logs (`sim`, `hil`, `spi`).
    fn name(&self) -> &str;
    /// For the simulator only: the true plant state `[theta, alpha, theta_dot, alpha_dot]`
    /// in model units, for logging next to the estimate.
    fn true_state(&self) -> Option<[f64; 4]> {
        None
    }
    /// Samples the device read past so far to hand back the newest one (a hardware-clocked
    /// backend whose buffer filled while the loop stalled). Cumulative; 0 for devices that
    /// never queue samples.
    fn skipped_samples(&self) -> u64 {
        0
    }
}

/// A change to what a device reads, and to nothing else (fault injection, a test's slow
/// read): the hook gets the wrapped device and returns the sample the loop sees.
/// [`ReadFilter`] puts one in front of a device and passes every other call through.
pub trait ReadHook: Send {
    /// The sample the loop sees on this read, from `inner` (which the hook should read once:
    /// the simulator's physics advances on each read).
    fn read<D: QubeIo>(&mut self, inner: &mut D) -> Result<RawSample, DeviceError>;
}

/// A device whose reads go through a [`ReadHook`]; writes, enable, zeroing, stop and the
/// device's own reports (name, pacing, true state, skipped samples) are the wrapped device's.
pub struct ReadFilter<D, H> {
    inner: D,
    hook: H,
}

impl<D: QubeIo, H: ReadHook> ReadFilter<D, H> {
    /// `inner` read through `hook`.
    pub fn new(inner: D, hook: H) -> Self {
        Self { inner, hook }
    }

    /// The wrapped device.
    pub fn inner(&self) -> &D {
        &self.inner
    }

    /// The wrapped device, mutable.
    pub fn inner_mut(&mut self) -> &mut D {
        &mut self.inner
    }

    /// The hook.
    pub fn hook(&self) -> &H {
        &self.hook
    }
}

impl<D: QubeIo, H: ReadHook> QubeIo for ReadFilter<D, H> {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        self.hook.read(&mut self.inner)
    }
    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        self.inner.write(v_raw, led)
    }
    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        self.inner.set_enable(on)
    }
    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        self.inner.zero_encoders(arm, pendulum)
    }
    fn safe_stop(&mut self) {
        self.inner.safe_stop()
    }
    fn paces_loop(&self) -> bool {
        self.inner.paces_loop()
    }
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn true_state(&self) -> Option<[f64; 4]> {
        self.inner.true_state()
    }
    fn skipped_samples(&self) -> u64 {
        self.inner.skipped_samples()
    }
}

/// A measurement in model units.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Measurement {
    /// Arm angle \[rad\], CCW from above positive.
    pub theta: f64,
    /// Pendulum angle \[rad\], unwrapped, 0 hanging down.
    pub alpha: f64,
    /// Arm velocity from the tachometer [rad/s], where there is one.
    pub theta_dot_tach: Option<f64>,
    /// Motor current in the model's sign \[A\].
    pub current: f64,
}

/// Encoder/tachometer plausibility: the arm angle integrated from the tachometer against the
/// encoder's, as a leaky sum of the per-tick difference of increments (the tachometer by the
/// trapezoid rule). Summing increments telescopes the encoder's quantisation, so it never
/// accumulates; the leak (time constant `tau_s`) forgets slow tachometer scale and bias
/// errors. A frozen count under an arm moving at `omega` settles at `omega * tau_s`, so any
/// sustained speed above `limit / tau_s` is caught, and a fast one within `limit / omega`.
///
/// Why: the arm-travel trip reads the encoder, so a frozen or miscounting arm encoder defeats
/// it. The QUBE-Servo 2's tachometer is derived from the same encoder's pulses, so this
/// catches a stale or wrong *count* (driver, zeroing, overflow, transport), not a dead encoder
/// disc, which stops both. Used by both safety layers (the runtime's and the driver's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderTachCheck {
    limit: f64,
    decay: f64,
    period: f64,
    prev: Option<(f64, f64)>,
    err: f64,
}

impl EncoderTachCheck {
    /// `limit_deg` of disagreement trips (0 = off), leak `tau_s`, sample period `period_s`.
    pub fn new(limit_deg: f64, tau_s: f64, period_s: f64) -> Self {
        Self {
            limit: limit_deg.to_radians(),
            decay: (-period_s / tau_s).exp(),
            period: period_s,
            prev: None,
            err: 0.0,
        }
    }

    /// Feed one sample: `theta` \[rad\] from the encoder, `omega` [rad/s] from the tachometer.
    /// Returns the disagreement \[rad\] when it exceeds the limit.
    pub fn update(&mut self, theta: f64, omega: f64) -> Option<f64> {
        if let Some((theta0, omega0)) = self.prev {
            let d_tach = 0.5 * (omega + omega0) * self.period;
            self.err = self.err * self.decay + (d_tach - (theta - theta0));
        }
        self.prev = Some((theta, omega));
        (self.limit > 0.0 && self.err.abs() > self.limit).then_some(self.err)
    }

    /// The current disagreement \[rad\].
    pub fn disagreement(&self) -> f64 {
        self.err
    }

    /// Forget the history (the motor was off, or the tachometer is missing).
    pub fn reset(&mut self) {
        self.prev = None;
        self.err = 0.0;
    }
}

/// Raw-to-model sign and unit mapping, configurable per device. The default is the spec's
/// (`QUBE_HARDWARE.md` 3.2): `theta = -2 pi enc0/2048`, `alpha = +2 pi enc1/2048`,
/// `V_raw = -V_model`, `I_model = -I_raw`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SignMap {
    /// Encoder counts per revolution (2048 for 512-line quadrature encoders).
    pub counts_per_rev: f64,
    /// `theta = theta_sign * 2 pi enc0 / counts_per_rev - theta_offset`.
    pub theta_sign: f64,
    /// `alpha = alpha_sign * 2 pi enc1 / counts_per_rev`.
    pub alpha_sign: f64,
    /// `V_raw = volt_sign * V_model`.
    pub volt_sign: f64,
    /// `I_model = current_sign * I_raw`.
    pub current_sign: f64,
    /// Arm centre offset \[rad\] from calibration.
    pub theta_offset: f64,
}

impl Default for SignMap {
    fn default() -> Self {
        Self {
            counts_per_rev: 2048.0,
            theta_sign: -1.0,
            alpha_sign: 1.0,
            volt_sign: -1.0,
            current_sign: -1.0,
            theta_offset: 0.0,
        }
    }
}

impl SignMap {
    /// Radians per encoder count.
    pub fn rad_per_count(&self) -> f64 {
        std::f64::consts::TAU / self.counts_per_rev
    }

    /// Convert a raw sample to model units.
    pub fn to_model(&self, s: &RawSample) -> Measurement {
        let k = self.rad_per_count();
        Measurement {
            theta: self.theta_sign * k * s.enc0 as f64 - self.theta_offset,
            alpha: self.alpha_sign * k * s.enc1 as f64,
            theta_dot_tach: s.tach0_cps.map(|c| self.theta_sign * k * c),
            current: self.current_sign * s.current_a,
        }
    }

    /// Model volts to device volts.
    pub fn volts_to_raw(&self, v_model: f64) -> f64 {
        self.volt_sign * v_model
    }

    /// Device volts to model volts.
    pub fn volts_to_model(&self, v_raw: f64) -> f64 {
        self.volt_sign * v_raw
    }

    /// Model angles to the nearest raw counts (what an ideal encoder would report).
    pub fn counts_from_model(&self, theta: f64, alpha: f64) -> (i32, i32) {
        let k = self.rad_per_count();
        (
            (((theta + self.theta_offset) / (self.theta_sign * k)).floor()) as i32,
            ((alpha / (self.alpha_sign * k)).floor()) as i32,
        )
    }

    /// Check the map is usable: signs are +-1, counts positive, offset finite.
    pub fn validate(&self) -> Result<(), KeyError> {
        for (k, v) in [
            ("theta_sign", self.theta_sign),
            ("alpha_sign", self.alpha_sign),
            ("volt_sign", self.volt_sign),
            ("current_sign", self.current_sign),
        ] {
            if v != 1.0 && v != -1.0 {
                return Err(KeyError::new(k, format!("must be 1 or -1, got {v}")));
            }
        }
        if !(self.counts_per_rev > 0.0 && self.counts_per_rev.is_finite()) {
            return Err(KeyError::new(
                "counts_per_rev",
                format!("must be > 0, got {}", self.counts_per_rev),
            ));
        }
        if !self.theta_offset.is_finite() {
            return Err(KeyError::new("theta_offset", "must be finite"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_default_signs() {
        let m = SignMap::default();
        let s = RawSample {
            enc0: 512,
            enc1: 1024,
            tach0_cps: Some(2048.0),
            current_a: 0.5,
            ..Default::default()
        };
        let y = m.to_model(&s);
        assert!((y.theta + std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert!((y.alpha - std::f64::consts::PI).abs() < 1e-15);
        assert!((y.theta_dot_tach.unwrap() + std::f64::consts::TAU).abs() < 1e-12);
        assert_eq!(m.volts_to_raw(2.0), -2.0);
        assert_eq!(y.current, -0.5);
    }

    #[test]
    fn counts_round_trip() {
        let m = SignMap::default();
        for c in [-3000, -1, 0, 1, 777, 40000] {
            let y = m.to_model(&RawSample {
                enc0: c,
                enc1: c,
                ..Default::default()
            });
            // Nudge inside the count's quantisation cell before converting back.
            let k = m.rad_per_count();
            let (e0, e1) = m.counts_from_model(y.theta + 0.5 * k * m.theta_sign, y.alpha + 0.5 * k);
            assert_eq!((e0, e1), (c, c));
        }
    }
}
