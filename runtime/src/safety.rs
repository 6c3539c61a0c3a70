//! The safety layer beneath every controller: voltage clamp, arm-travel trip, NaN/inf guards,
//! host watchdog, device fault inputs. Faults latch: the motor stays off until
//! [`Safety::reset`] is called explicitly (`QUBE_HARDWARE.md` section 2). Bad samples (stale,
//! NaN, implausible, frozen) are the measurement validation's ([`crate::validate`]), which
//! rides through them for `ride_through_ticks` and then latches its fault here.

use crate::settings::require;
use crate::types::Fault;
use crate::validate::ValidationConfig;
use qube_plant::device::{EncoderTachCheck, RawSample};
use qube_plant::files::KeyError;
use serde::{Deserialize, Serialize};

/// Limits of the safety layer. Defaults follow `QUBE_HARDWARE.md` section 2.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Voltage clamp \[V\] (the report's and Quanser's recommended 10 V).
    pub vsat: f64,
    /// Trip angle of the arm from centre \[deg\].
    pub theta_trip_deg: f64,
    /// Ticks in a row an angle may be rejected by the measurement validation (stale, NaN,
    /// implausible, frozen count) while the estimators predict through it; one more latches
    /// the rejection's fault. Default 10 (20 ms at 500 Hz).
    pub ride_through_ticks: u32,
    /// Ticks without a successful write before the host watchdog stops the motor.
    pub watchdog_ticks: u32,
    /// Encoder/tachometer disagreement that latches a fault \[deg\] (0 = off; checked only when
    /// the device reports a tachometer): see [`EncoderTachCheck`].
    pub tach_check_deg: f64,
    /// Leak time constant of that check \[s\].
    pub tach_check_tau_s: f64,
    /// The measurement validation's thresholds (`[safety.validation]`).
    pub validation: ValidationConfig,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            vsat: 10.0,
            theta_trip_deg: 120.0,
            ride_through_ticks: 10,
            watchdog_ticks: 5,
            tach_check_deg: 30.0,
            tach_check_tau_s: 0.5,
            validation: ValidationConfig::default(),
        }
    }
}

impl SafetyConfig {
    /// Check the limits' ranges (the message names the key).
    pub fn validate(&self) -> Result<(), KeyError> {
        let (vsat, trip) = (self.vsat, self.theta_trip_deg);
        require(
            "vsat",
            vsat,
            vsat > 0.0 && vsat <= 15.0,
            "in (0, 15] V (the device maximum)",
        )?;
        require(
            "theta_trip_deg",
            trip,
            trip > 0.0 && trip <= 180.0,
            "in (0, 180]",
        )?;
        if self.ride_through_ticks > 500 {
            return Err(KeyError::new(
                "ride_through_ticks",
                format!(
                    "must be <= 500 (1 s at 500 Hz), got {}",
                    self.ride_through_ticks
                ),
            ));
        }
        if self.watchdog_ticks == 0 {
            return Err(KeyError::new("watchdog_ticks", "must be >= 1"));
        }
        let (tach, tau) = (self.tach_check_deg, self.tach_check_tau_s);
        require(
            "tach_check_deg",
            tach,
            (0.0..=180.0).contains(&tach),
            "in [0, 180] (0 = off)",
        )?;
        require(
            "tach_check_tau_s",
            tau,
            tau > 0.0 && tau <= 60.0,
            "in (0, 60] s",
        )?;
        self.validation.validate()
    }
}

/// What the safety layer decided this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyOutput {
    /// The voltage to apply (model sign), already clamped; 0 when faulted.
    pub v: f64,
    /// True if the request was clamped.
    pub clamped: bool,
    /// A fault latched on this tick.
    pub new_fault: Option<Fault>,
    /// True when the motor must be stopped (`safe_stop`) on this tick.
    pub stop_motor: bool,
}

/// The safety layer's state.
#[derive(Debug, Clone)]
pub struct Safety {
    cfg: SafetyConfig,
    theta_trip: f64,
    latched: Option<Fault>,
    since_write: u32,
    stall_warnings: u64,
    tach: EncoderTachCheck,
    tach_mismatch: bool,
    /// The limits the layer was built with: a live change may lower them, never raise them.
    ceiling: SafetyConfig,
}

impl Safety {
    /// The layer for a loop of sample period `ts` \[s\] (the tachometer check integrates over it).
    pub fn new(cfg: SafetyConfig, ts: f64) -> Self {
        Self {
            tach: EncoderTachCheck::new(cfg.tach_check_deg, cfg.tach_check_tau_s, ts),
            tach_mismatch: false,
            cfg,
            theta_trip: cfg.theta_trip_deg.to_radians(),
            latched: None,
            since_write: 0,
            stall_warnings: 0,
            ceiling: cfg,
        }
    }

    /// The limits as configured (the live ceiling).
    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// The limits the layer was built with (the scenario file's): the ceiling of
    /// [`Self::set_limits`].
    pub fn ceiling(&self) -> &SafetyConfig {
        &self.ceiling
    }

    /// Change the voltage clamp \[V\] and the arm trip angle \[deg\] while running (live
    /// steering), each within `(0, the value the layer was built with]`: a limit can be
    /// lowered and restored, never raised above the file's. A trip angle below the arm's
    /// present angle trips on the next tick. Between ticks; allocation-free.
    pub fn set_limits(&mut self, vsat: f64, theta_trip_deg: f64) -> Result<(), &'static str> {
        if !(vsat > 0.0 && vsat <= self.ceiling.vsat) {
            return Err("vsat must be in (0, the file's vsat]");
        }
        if !(theta_trip_deg > 0.0 && theta_trip_deg <= self.ceiling.theta_trip_deg) {
            return Err("theta_trip_deg must be in (0, the file's theta_trip_deg]");
        }
        self.cfg.vsat = vsat;
        self.cfg.theta_trip_deg = theta_trip_deg;
        self.theta_trip = theta_trip_deg.to_radians();
        Ok(())
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<Fault> {
        self.latched
    }

    /// Ticks on which the QUBE reported "stall detected" (command cut for that tick).
    pub fn stall_warnings(&self) -> u64 {
        self.stall_warnings
    }

    /// Clear a latched fault (an explicit operator action).
    pub fn reset(&mut self) {
        self.tach.reset();
        self.tach_mismatch = false;
        self.latched = None;
        self.since_write = 0;
    }

    /// Latch a fault from outside (e.g. a stop request or a failed stabiliser).
    pub fn trip(&mut self, f: Fault) -> bool {
        if self.latched.is_none() {
            self.latched = Some(f);
            true
        } else {
            false
        }
    }

    /// Compare the measured arm angle with the tachometer's `theta_dot` (model units; `None`
    /// when the device has none): a disagreement beyond `tach_check_deg` latches
    /// [`Fault::EncoderTachMismatch`] on the next [`Safety::apply`].
    pub fn observe_tach(&mut self, theta: f64, theta_dot_tach: Option<f64>) {
        match theta_dot_tach {
            Some(w) if theta.is_finite() && w.is_finite() && self.latched.is_none() => {
                self.tach_mismatch |= self.tach.update(theta, w).is_some();
            }
            _ => self.tach.reset(),
        }
    }

    /// Record the result of the previous write for the host watchdog.
    pub fn observe_write(&mut self, ok: bool) {
        if ok {
            self.since_write = 0;
        } else {
            self.since_write = self.since_write.saturating_add(1);
        }
    }

    /// Decide the applied voltage from the request `v_req`, the measured angles and the raw
    /// fault inputs.
    pub fn apply(
        &mut self,
        v_req: f64,
        theta: f64,
        alpha: f64,
        raw: Option<&RawSample>,
    ) -> SafetyOutput {
        let was = self.latched;
        let mut cut = false;
        if self.latched.is_none() {
            let fault = if !theta.is_finite() || !alpha.is_finite() {
                Some(Fault::NonFiniteMeasurement)
            } else if self.since_write >= self.cfg.watchdog_ticks {
                Some(Fault::Watchdog)
            } else if theta.abs() > self.theta_trip {
                Some(Fault::ThetaLimit)
            } else if self.tach_mismatch {
                Some(Fault::EncoderTachMismatch)
            } else if raw.is_some_and(|r| r.amp_fault) {
                Some(Fault::AmplifierFault)
            } else if raw.is_some_and(|r| r.stall_error) {
                Some(Fault::StallError)
            } else if !v_req.is_finite() {
                Some(Fault::NonFiniteCommand)
            } else {
                None
            };
            if let Some(f) = fault {
                self.latched = Some(f);
            } else if raw.is_some_and(|r| r.stall_detected) {
                // Spec: on stall detected, warn and cut the command (not a latched fault).
                self.stall_warnings += 1;
                cut = true;
            }
        }
        let new_fault = if was.is_none() { self.latched } else { None };
        if self.latched.is_some() {
            return SafetyOutput {
                v: 0.0,
                clamped: false,
                new_fault,
                stop_motor: true,
            };
        }
        if cut {
            return SafetyOutput {
                v: 0.0,
                clamped: true,
                new_fault: None,
                stop_motor: false,
            };
        }
        let v = v_req.clamp(-self.cfg.vsat, self.cfg.vsat);
        SafetyOutput {
            v,
            clamped: v != v_req,
            new_fault: None,
            stop_motor: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw() -> RawSample {
        RawSample::default()
    }

    #[test]
    fn clamps_and_trips_and_latches() {
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        let o = s.apply(12.0, 0.0, 0.0, Some(&raw()));
        assert_eq!((o.v, o.clamped, o.new_fault), (10.0, true, None));
        let o = s.apply(-3.0, 0.0, 0.0, Some(&raw()));
        assert_eq!((o.v, o.clamped), (-3.0, false));
        let o = s.apply(1.0, 121f64.to_radians(), 0.0, Some(&raw()));
        assert_eq!(
            (o.v, o.new_fault, o.stop_motor),
            (0.0, Some(Fault::ThetaLimit), true)
        );
        // Latched: back inside the limits, still off, and no second "new" fault.
        let o = s.apply(1.0, 0.0, 0.0, Some(&raw()));
        assert_eq!((o.v, o.new_fault), (0.0, None));
        assert_eq!(s.fault(), Some(Fault::ThetaLimit));
        s.reset();
        assert_eq!(s.apply(1.0, 0.0, 0.0, Some(&raw())).v, 1.0);
    }

    #[test]
    fn nan_command_and_measurement_trip() {
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        assert_eq!(
            s.apply(f64::NAN, 0.0, 0.0, None).new_fault,
            Some(Fault::NonFiniteCommand)
        );
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        assert_eq!(
            s.apply(0.0, 0.0, f64::INFINITY, None).new_fault,
            Some(Fault::NonFiniteMeasurement)
        );
    }

    #[test]
    fn watchdog() {
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        for _ in 0..4 {
            s.observe_write(false);
        }
        assert_eq!(s.apply(1.0, 0.0, 0.0, None).v, 1.0);
        s.observe_write(false);
        assert_eq!(
            s.apply(1.0, 0.0, 0.0, None).new_fault,
            Some(Fault::Watchdog)
        );
        let bad = SafetyConfig {
            ride_through_ticks: 1000,
            ..SafetyConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "ride_through_ticks");
    }

    #[test]
    fn device_fault_inputs() {
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        let with = |s: &mut Safety, set: fn(&mut RawSample)| {
            let mut r = raw();
            set(&mut r);
            s.apply(6.0, 0.0, 0.0, Some(&r))
        };
        let o = with(&mut s, |r| r.stall_detected = true);
        assert_eq!((o.v, o.new_fault), (0.0, None));
        assert_eq!(s.stall_warnings(), 1);
        let o = with(&mut s, |r| r.stall_error = true);
        assert_eq!(o.new_fault, Some(Fault::StallError));
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        let o = with(&mut s, |r| r.amp_fault = true);
        assert_eq!(o.new_fault, Some(Fault::AmplifierFault));
    }

    #[test]
    fn frozen_arm_encoder_trips_on_the_tachometer() {
        let mut s = Safety::new(SafetyConfig::default(), 0.002);
        // The arm turns at 5 rad/s by the tachometer, the encoder stays at 0.1 rad.
        let mut tripped_at = None;
        for k in 0..200 {
            s.observe_tach(0.1, Some(5.0));
            let o = s.apply(2.0, 0.1, 3.0, Some(&raw()));
            if o.new_fault.is_some() {
                assert_eq!(o.new_fault, Some(Fault::EncoderTachMismatch));
                assert!(o.stop_motor && o.v == 0.0);
                tripped_at = Some(k);
                break;
            }
        }
        // 30 deg at 5 rad/s: 0.105 s = 53 ticks (the 0.5 s leak adds a few).
        let k = tripped_at.expect("never tripped");
        assert!((50..=60).contains(&k), "tripped at tick {k}");
        // Latched; a reset clears it and the history.
        s.reset();
        s.observe_tach(0.1, Some(0.0));
        assert_eq!(s.apply(1.0, 0.1, 3.0, Some(&raw())).new_fault, None);
    }

    #[test]
    fn consistent_encoder_and_tachometer_or_none_never_trip() {
        let cfg = SafetyConfig::default();
        let mut s = Safety::new(cfg, 0.002);
        let k = std::f64::consts::TAU / 2048.0;
        let (amp, w) = (1.9, 1.5 * std::f64::consts::TAU);
        for i in 0..2000 {
            let t = i as f64 * 0.002;
            // Quantised encoder, exact tachometer, a 109 deg swing at 1.5 Hz.
            let theta = ((amp * (w * t).sin()) / k).round() * k;
            s.observe_tach(theta, Some(amp * w * (w * t).cos()));
            assert_eq!(
                s.apply(1.0, theta, 3.0, Some(&raw())).new_fault,
                None,
                "tick {i}"
            );
        }
        // Without a tachometer nothing is checked; with the check off neither.
        let mut s = Safety::new(cfg, 0.002);
        let mut off = Safety::new(
            SafetyConfig {
                tach_check_deg: 0.0,
                ..cfg
            },
            0.002,
        );
        for _ in 0..500 {
            s.observe_tach(0.1, None);
            off.observe_tach(0.1, Some(5.0));
            assert_eq!(s.apply(1.0, 0.1, 3.0, Some(&raw())).new_fault, None);
            assert_eq!(off.apply(1.0, 0.1, 3.0, Some(&raw())).new_fault, None);
        }
        let bad = SafetyConfig {
            tach_check_deg: -1.0,
            ..cfg
        };
        assert_eq!(bad.validate().unwrap_err().key, "tach_check_deg");
    }
}
