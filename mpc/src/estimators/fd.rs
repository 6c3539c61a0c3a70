//! Filtered derivative (report 8.2.1): each angle through `wc s / (s + wc)`, `wc = 2 pi 100`
//! rad/s by default, angles passed through unfiltered.
//!
//! Discretised with the bilinear (Tustin) transform, the same as Quanser's PAL `ddt_filter`
//! (`QUBE_HARDWARE.md` 4.6), so our derivatives match the vendor software's:
//! `v_k = ((2 - wc Ts) v_{k-1} + 2 wc (y_k - y_{k-1})) / (2 + wc Ts)`. At `Ts = 2 ms` and
//! 100 Hz the discrete pole is at `z = 0.228`; the DC gain of the derivative is exact, so a
//! ramp is differentiated without steady-state error.
//!
//! Through a rejected sample the filter extrapolates: the angle moves on at the filtered
//! rate, which the filter holds (feeding it the extrapolated angle `y_{k-1} + v_{k-1} Ts`
//! leaves `v` unchanged, since `c_fb + c_in Ts = 1`), and the next valid sample is
//! differenced against the extrapolated angle.

use super::Estimator;
use nalgebra::Vector2;
use qube_plant::State;

/// Angles passed through, rates by a Tustin-discretised filtered derivative
/// `wc s / (s + wc)` of each angle (report section 8.2.1): the simplest estimator, no model.
#[derive(Debug, Clone, PartialEq)]
pub struct FilteredDerivative {
    /// `2 wc / (2 + wc Ts)`.
    c_in: f64,
    /// `(2 - wc Ts) / (2 + wc Ts)`.
    c_fb: f64,
    ts: f64,
    /// The last angles: measured, or extrapolated through rejected samples.
    prev: Vector2<f64>,
    /// Per channel: `prev` holds a measurement (the first one starts the filter at rest).
    primed: [bool; 2],
    /// Predictions since the last correction.
    pending: u32,
    x: State,
}

impl FilteredDerivative {
    /// The report's default cut-off, 100 Hz.
    pub const REPORT_CUTOFF_HZ: f64 = 100.0;

    /// `cutoff_hz` the low-pass corner, `ts` the sample time. Panics only on non-positive or
    /// non-finite inputs (a programming error: settings are validated before).
    pub fn new(cutoff_hz: f64, ts: f64) -> Self {
        assert!(cutoff_hz > 0.0 && cutoff_hz.is_finite() && ts > 0.0 && ts.is_finite());
        let wc = 2.0 * std::f64::consts::PI * cutoff_hz;
        Self {
            c_in: 2.0 * wc / (2.0 + wc * ts),
            c_fb: (2.0 - wc * ts) / (2.0 + wc * ts),
            ts,
            prev: Vector2::zeros(),
            primed: [false; 2],
            pending: 0,
            x: State::zeros(),
        }
    }

    /// The discrete pole of the filter.
    pub fn pole(&self) -> f64 {
        self.c_fb
    }
}

impl Estimator for FilteredDerivative {
    fn name(&self) -> &'static str {
        "fd"
    }

    fn reset(&mut self, x0: &State) {
        self.x = *x0;
        self.prev = Vector2::new(x0[0], x0[1]);
        self.primed = [true; 2];
        self.pending = 0;
    }

    fn predict(&mut self, _u_applied: f64) {
        self.pending = self.pending.saturating_add(1);
        let h = self.ts * self.pending as f64;
        self.x[0] = self.prev[0] + self.x[2] * h;
        self.x[1] = self.prev[1] + self.x[3] * h;
    }

    fn correct(&mut self, y: &Vector2<f64>, valid: [bool; 2]) -> &State {
        // Samples predicted through before this one (0 on a normal tick).
        let gap = self.pending.max(1) - 1;
        for j in 0..2 {
            let v = self.x[2 + j];
            if !valid[j] {
                // Extrapolate: the angle moves on at the held rate.
                if self.primed[j] {
                    self.prev[j] += v * self.ts * self.pending.max(1) as f64;
                }
                self.x[j] = self.prev[j];
                continue;
            }
            if !self.primed[j] {
                // First sample without a reset: start from rest at the measurement.
                self.prev[j] = y[j];
                self.primed[j] = true;
            } else if gap > 0 {
                self.prev[j] += v * self.ts * gap as f64;
            }
            let dy = y[j] - self.prev[j];
            self.x[2 + j] = v * self.c_fb + dy * self.c_in;
            self.prev[j] = y[j];
            self.x[j] = y[j];
        }
        self.pending = 0;
        &self.x
    }

    fn state(&self) -> &State {
        &self.x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_is_differentiated_exactly_in_steady_state() {
        let mut fd = FilteredDerivative::new(100.0, 2e-3);
        fd.reset(&State::zeros());
        let mut x = State::zeros();
        for k in 1..200 {
            let t = k as f64 * 2e-3;
            x = *fd.update(&Vector2::new(3.0 * t, -1.5 * t), 0.0);
        }
        assert!(
            (x[2] - 3.0).abs() < 1e-12 && (x[3] + 1.5).abs() < 1e-12,
            "{x}"
        );
    }

    #[test]
    fn sine_gain_and_phase_follow_the_continuous_filter() {
        // At 5 Hz the continuous filter has gain w / sqrt(1 + (w/wc)^2) and the Tustin one is
        // within a fraction of a percent.
        let (ts, f) = (2e-3, 5.0);
        let w = 2.0 * std::f64::consts::PI * f;
        let mut fd = FilteredDerivative::new(100.0, ts);
        fd.reset(&State::zeros());
        let mut peak: f64 = 0.0;
        for k in 1..2000 {
            let t = k as f64 * ts;
            let x = fd.update(&Vector2::new((w * t).sin(), 0.0), 0.0);
            if t > 1.0 {
                peak = peak.max(x[2].abs());
            }
        }
        let wc = 2.0 * std::f64::consts::PI * 100.0;
        let want = w / (1.0 + (w / wc).powi(2)).sqrt();
        assert!((peak - want).abs() < 5e-3 * want, "{peak} vs {want}");
        assert!((fd.pole() - 0.2283).abs() < 1e-3);
    }

    /// Through rejected samples the filter extrapolates a ramp exactly and holds its rate; a
    /// channel rejected alone leaves the other filtering as usual.
    #[test]
    fn rejected_samples_are_extrapolated_at_the_held_rate() {
        let ts = 2e-3;
        let mut fd = FilteredDerivative::new(100.0, ts);
        fd.reset(&State::new(0.0, 0.0, 3.0, -1.5));
        let y = |k: usize| Vector2::new(3.0 * k as f64 * ts, -1.5 * k as f64 * ts);
        for k in 1..50 {
            fd.update(&y(k), 0.0);
        }
        // Three samples of both angles lost, then one of alpha only.
        for k in 50..53 {
            fd.predict(0.0);
            let x = *fd.correct(&Vector2::new(f64::NAN, f64::NAN), [false, false]);
            assert!((x[0] - y(k)[0]).abs() < 1e-12 && (x[1] - y(k)[1]).abs() < 1e-12);
            assert!((x[2] - 3.0).abs() < 1e-9 && (x[3] + 1.5).abs() < 1e-9);
        }
        fd.predict(0.0);
        let x = *fd.correct(&Vector2::new(y(53)[0], f64::NAN), [true, false]);
        assert!((x[1] - y(53)[1]).abs() < 1e-12, "{x}");
        for k in 54..60 {
            let x = *fd.update(&y(k), 0.0);
            assert!(
                (x[2] - 3.0).abs() < 1e-9 && (x[3] + 1.5).abs() < 1e-9,
                "{x}"
            );
        }
        // Several predictions then one correction (samples skipped by the device): the same.
        for _ in 0..3 {
            fd.predict(0.0);
        }
        let x = *fd.correct(&y(62), [true, true]);
        assert!(
            (x[2] - 3.0).abs() < 1e-9 && (x[3] + 1.5).abs() < 1e-9,
            "{x}"
        );
    }
}
