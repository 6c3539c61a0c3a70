//! State estimation as the loop sees it: one trait, so the filtered derivative, the
//! Luenberger observer, the Kalman filter and the EKF (the last three from `qube-mpc`) are
//! interchangeable.
//!
//! Linear observers designed around the upright equilibrium work in deviation coordinates;
//! the adapters here feed them `alpha_up = wrap(alpha - pi)` and add `pi` back, so every
//! estimator returns the full state `[theta, alpha, theta_dot, alpha_dot]` with alpha near the
//! measured (unwrapped) value.

use qube_plant::State;

/// An estimator of the full state from the two encoder angles.
pub trait Estimator: Send {
    fn name(&self) -> &'static str;
    /// Restart from a known state (e.g. at hand-over to the stabiliser).
    fn reset(&mut self, x0: &State);
    /// One sample: the measured angles `y = (theta, alpha)` and the input applied over the
    /// previous period. Returns the estimate at this sample.
    fn update(&mut self, theta: f64, alpha: f64, u_prev: f64) -> State;
}

/// Filtered derivative (report 8.2.1): each angle passes through `A s / (s + A)` discretised
/// with Tustin, `y[k] = (2A (u[k] - u[k-1]) - (A Ts - 2) y[k-1]) / (A Ts + 2)` (the PAL
/// `ddt_filter` of `QUBE_HARDWARE.md` 4.6). Works at any pendulum angle, so it is the default
/// estimator for swing-up.
#[derive(Debug, Clone)]
pub struct FilteredDerivative {
    c_in: [f64; 2],
    c_fb: [f64; 2],
    prev: [f64; 2],
    vel: [f64; 2],
    primed: bool,
}

impl FilteredDerivative {
    /// Cut-off frequencies in rad/s for theta and alpha, sample time `ts`.
    pub fn new(cutoff_theta: f64, cutoff_alpha: f64, ts: f64) -> Self {
        let co = |a: f64| (2.0 * a / (a * ts + 2.0), (a * ts - 2.0) / (a * ts + 2.0));
        let (i0, f0) = co(cutoff_theta);
        let (i1, f1) = co(cutoff_alpha);
        Self {
            c_in: [i0, i1],
            c_fb: [f0, f1],
            prev: [0.0; 2],
            vel: [0.0; 2],
            primed: false,
        }
    }
}

impl Estimator for FilteredDerivative {
    fn name(&self) -> &'static str {
        "fd"
    }
    fn reset(&mut self, x0: &State) {
        self.prev = [x0[0], x0[1]];
        self.vel = [x0[2], x0[3]];
        self.primed = true;
    }
    fn update(&mut self, theta: f64, alpha: f64, _u_prev: f64) -> State {
        let y = [theta, alpha];
        if !self.primed {
            self.prev = y;
            self.primed = true;
        }
        for i in 0..2 {
            self.vel[i] = self.c_in[i] * (y[i] - self.prev[i]) - self.c_fb[i] * self.vel[i];
            self.prev[i] = y[i];
        }
        State::new(theta, alpha, self.vel[0], self.vel[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a ramp the filtered derivative converges to the slope (unit DC gain of A s/(s+A)).
    #[test]
    fn fd_tracks_a_ramp() {
        let ts = 0.002;
        let mut fd = FilteredDerivative::new(50.0, 100.0, ts);
        let mut x = State::zeros();
        for k in 0..2000 {
            let t = k as f64 * ts;
            x = fd.update(0.5 * t, -2.0 * t + 1.0, 0.0);
        }
        assert!(
            (x[2] - 0.5).abs() < 1e-9 && (x[3] + 2.0).abs() < 1e-9,
            "{x}"
        );
    }

    /// At a sine of frequency w the magnitude is A w / sqrt(A^2 + w^2) (Tustin warps little at
    /// w << 2/Ts).
    #[test]
    fn fd_magnitude_matches_first_order_filter() {
        let ts = 0.002;
        let a = 50.0;
        let w = 20.0;
        let mut fd = FilteredDerivative::new(a, a, ts);
        let mut peak: f64 = 0.0;
        for k in 0..20000 {
            let t = k as f64 * ts;
            let x = fd.update((w * t).sin(), 0.0, 0.0);
            if k > 10000 {
                peak = peak.max(x[2].abs());
            }
        }
        let want = a * w / (a * a + w * w).sqrt();
        assert!((peak - want).abs() < 0.01 * want, "{peak} vs {want}");
    }
}
