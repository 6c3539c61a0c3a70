//! Filtered derivative (report 8.2.1): each angle through `wc s / (s + wc)`, `wc = 2 pi 100`
//! rad/s by default, angles passed through unfiltered.
//!
//! Discretised with the bilinear (Tustin) transform, the same as Quanser's PAL `ddt_filter`
//! (`QUBE_HARDWARE.md` 4.6), so our derivatives match the vendor software's:
//! `v_k = ((2 - wc Ts) v_{k-1} + 2 wc (y_k - y_{k-1})) / (2 + wc Ts)`. At `Ts = 2 ms` and
//! 100 Hz the discrete pole is at `z = 0.228`; the DC gain of the derivative is exact, so a
//! ramp is differentiated without steady-state error.

use super::Estimator;
use nalgebra::Vector2;
use qube_plant::State;

#[derive(Debug, Clone, PartialEq)]
pub struct FilteredDerivative {
    /// `2 wc / (2 + wc Ts)`.
    c_in: f64,
    /// `(2 - wc Ts) / (2 + wc Ts)`.
    c_fb: f64,
    prev: Vector2<f64>,
    primed: bool,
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
            prev: Vector2::zeros(),
            primed: false,
            x: State::zeros(),
        }
    }

    /// The discrete pole of the filter.
    pub fn pole(&self) -> f64 {
        self.c_fb
    }
}

impl Estimator for FilteredDerivative {
    fn reset(&mut self, x0: &State) {
        self.x = *x0;
        self.prev = Vector2::new(x0[0], x0[1]);
        self.primed = true;
    }

    fn update(&mut self, y: &Vector2<f64>, _u_applied: f64) -> &State {
        if !self.primed {
            // First sample without a reset: start from rest at the measurement.
            self.prev = *y;
            self.primed = true;
        }
        let dy = y - self.prev;
        let v = Vector2::new(self.x[2], self.x[3]) * self.c_fb + dy * self.c_in;
        self.prev = *y;
        self.x = State::new(y[0], y[1], v[0], v[1]);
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
}
