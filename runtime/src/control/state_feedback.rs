//! Linear state feedback around the upright equilibrium, plain or integral-extended: the pole
//! placement and LQR balance controllers of report sections 8 and 9.
//!
//! `u = -K (x - x_ref) - k_z z - d_hat`, with `x_ref = [theta_ref, pi, 0, 0]`, the pendulum error
//! wrapped to `[-pi, pi)` (so the controller does not care how many turns alpha has made) and
//! `z = integral of (theta_ref - theta)` for the extended designs (the convention of
//! `qube_mpc::lqr`: `K5 = [K, k_z]`). The gains come from
//! `qube-mpc`'s design functions (see `crate::gains`); this type only applies them.
//!
//! `d_hat` is the estimator's input-disturbance estimate ([`ControlInput::u_dist`]: the
//! offset-free Kalman filter's, 0 for the other estimators); cancelling it makes the loop
//! offset-free against a constant input disturbance such as the arm's static friction.
//!
//! The integrator is conditionally frozen while the requested voltage saturates in the
//! direction the integrator would push it further (a standard anti-windup for state feedback).

use super::{ControlInput, Controller, Outcome};
use crate::types::alpha_up;
use qube_plant::State;

/// `u = -K (x - x_ref) - k_i z`.
#[derive(Debug, Clone)]
pub struct StateFeedback {
    name: &'static str,
    k: [f64; 4],
    ki: Option<f64>,
    z: f64,
    ts: f64,
}

impl StateFeedback {
    /// Plain state feedback with gain `K` (`u = -K dx`).
    pub fn new(name: &'static str, k: [f64; 4], ts: f64) -> Self {
        Self {
            name,
            k,
            ki: None,
            z: 0.0,
            ts,
        }
    }

    /// Integral-extended state feedback: `K` on the state and `k_z` on the integral of the
    /// arm error `z_dot = theta_ref - theta`.
    pub fn with_integral(name: &'static str, k: [f64; 4], ki: f64, ts: f64) -> Self {
        Self {
            name,
            k,
            ki: Some(ki),
            z: 0.0,
            ts,
        }
    }

    /// The state gain.
    pub fn gain(&self) -> [f64; 4] {
        self.k
    }

    /// The integral gain, if extended.
    pub fn integral_gain(&self) -> Option<f64> {
        self.ki
    }

    /// The control law without the integrator update (for tests and combined controllers).
    #[inline]
    pub fn law(&self, input: &ControlInput) -> f64 {
        let x = &input.x;
        let dx = [
            x[0] - input.theta_ref,
            alpha_up(x[1]),
            x[2] - input.theta_ref_dot,
            x[3],
        ];
        let mut u = 0.0;
        for i in 0..4 {
            u -= self.k[i] * dx[i];
        }
        if let Some(ki) = self.ki {
            u -= ki * self.z;
        }
        u - input.u_dist
    }
}

impl Controller for StateFeedback {
    fn name(&self) -> &'static str {
        self.name
    }

    fn engage(&mut self, _x: &State, _t: f64) {
        self.z = 0.0;
    }

    fn update(&mut self, input: &ControlInput) -> Outcome {
        let u = self.law(input);
        if !u.is_finite() {
            return Outcome::Failed("non-finite state-feedback output");
        }
        if let Some(ki) = self.ki {
            let e = input.theta_ref - input.x[0];
            // The integrator's contribution to u is -k_z z; integrating e changes u by -k_z e ts.
            // Freeze it when u is saturated and the change would push further into saturation.
            let pushes_out =
                (u >= input.vsat && -ki * e > 0.0) || (u <= -input.vsat && -ki * e < 0.0);
            if !pushes_out {
                self.z += e * self.ts;
            }
        }
        Outcome::Command(u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;
    use std::f64::consts::PI;

    fn input(x: State) -> ControlInput {
        ControlInput {
            t: 0.0,
            k: 0,
            x,
            theta_meas: x[0],
            alpha_meas: x[1],
            theta_ref: 0.1,
            theta_ref_dot: 0.0,
            u_prev: 0.0,
            vsat: 10.0,
            u_dist: 0.0,
        }
    }

    #[test]
    fn law_is_minus_k_dx_with_wrapped_alpha() {
        let k = [-1.0, 20.0, -0.3, 1.4];
        let c = StateFeedback::new("lqr", k, 0.002);
        // Same physical pendulum position two turns apart gives the same command.
        let x1 = Vector4::new(0.3, PI + 0.05, 0.2, -0.4);
        let x2 = Vector4::new(0.3, PI + 0.05 + 4.0 * PI, 0.2, -0.4);
        let want = -(k[0] * 0.2 + k[1] * 0.05 + k[2] * 0.2 + k[3] * -0.4);
        assert!((c.law(&input(x1)) - want).abs() < 1e-12);
        assert!((c.law(&input(x2)) - want).abs() < 1e-9);
    }

    #[test]
    fn input_disturbance_estimate_is_cancelled() {
        let k = [-1.0, 20.0, -0.3, 1.4];
        let c = StateFeedback::new("lqr", k, 0.002);
        let x = Vector4::new(0.3, PI + 0.05, 0.2, -0.4);
        let mut i = input(x);
        let u0 = c.law(&i);
        i.u_dist = 0.25;
        assert!((c.law(&i) - (u0 - 0.25)).abs() < 1e-12);
    }

    #[test]
    fn integrator_accumulates_and_freezes_in_saturation() {
        let mut c = StateFeedback::with_integral("lqr_i", [0.0; 4], 5.0, 0.01);
        let x = Vector4::new(0.2, PI, 0.0, 0.0); // theta_ref - theta = -0.1
        for _ in 0..10 {
            c.update(&input(x));
        }
        assert!((c.z + 0.01).abs() < 1e-12);
        // A huge integral gain saturates immediately: the integrator must stop.
        let mut c = StateFeedback::with_integral("lqr_i", [0.0; 4], 1e5, 0.01);
        c.z = -1.0;
        let z0 = c.z;
        c.update(&input(x));
        assert_eq!(c.z, z0);
    }
}
