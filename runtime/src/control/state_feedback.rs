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
//!
//! With the design model of the plant ([`StateFeedback::with_model`]) the controller predicts
//! the arm's excursion if it were engaged now ([`Controller::predicted_excursion`]): the
//! nonlinear model under this saturated law, run forward over [`PREDICTION_S`] (RK2 at the
//! loop's period). A swing that arrives at the top with the arm far out and still moving
//! outward, or so fast that turning the pendulum takes the full voltage, cannot be caught
//! inside the arm's travel by this gain (the catching LQR of the energy stack tripped the
//! 120 deg limit within 0.1-0.6 s of such catches); the supervisor leaves those passes to the
//! swing-up. The prediction is nonlinear because the hard catches are the ones that lean the
//! pendulum 20-30 deg, where the linearisation is optimistic.

use super::{ControlInput, Controller, Outcome};
use crate::types::alpha_up;
use qube_plant::integrate::{self, Method};
use qube_plant::{Model, State};
use std::f64::consts::FRAC_PI_2;

/// Horizon of the excursion prediction \[s\]: past the peak of the arm's swing-out and return
/// under the catching designs (slowest poles ~ -1 +- 2.7j rad/s).
pub const PREDICTION_S: f64 = 1.0;

/// The model the excursion prediction runs on.
#[derive(Debug, Clone, Copy)]
struct Prediction {
    model: Model,
    steps: usize,
}

/// `u = -K (x - x_ref) - k_i z`.
#[derive(Debug, Clone)]
pub struct StateFeedback {
    name: &'static str,
    k: [f64; 4],
    ki: Option<f64>,
    z: f64,
    ts: f64,
    model: Option<Prediction>,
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
            model: None,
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
            model: None,
        }
    }

    /// Give the controller the model of the plant it stabilises (the design model), for
    /// [`Controller::predicted_excursion`].
    pub fn with_model(mut self, model: Model) -> Self {
        let steps = (PREDICTION_S / self.ts).ceil() as usize;
        self.model = Some(Prediction { model, steps });
        self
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

    /// The largest `|theta|` of the model under this law from `input`'s state (module docs);
    /// infinite when the prediction loses the pendulum (beyond 90 deg from upright). The
    /// integrator starts at zero on engagement and is left out.
    fn predicted_excursion(&self, input: &ControlInput) -> Option<f64> {
        let m = self.model.as_ref()?;
        let mut x = input.x;
        if !x.iter().all(|v| v.is_finite()) {
            return Some(f64::INFINITY);
        }
        let mut peak = x[0].abs();
        for _ in 0..m.steps {
            let dx = [
                x[0] - input.theta_ref,
                alpha_up(x[1]),
                x[2] - input.theta_ref_dot,
                x[3],
            ];
            if !(dx[1].abs() < FRAC_PI_2) {
                return Some(f64::INFINITY);
            }
            let u = -(0..4).map(|i| self.k[i] * dx[i]).sum::<f64>();
            x = integrate::step(
                &m.model,
                Method::Rk2,
                &x,
                u.clamp(-input.vsat, input.vsat),
                self.ts,
            );
            peak = peak.max(x[0].abs());
        }
        Some(if peak.is_finite() {
            peak
        } else {
            f64::INFINITY
        })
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

    /// The catching LQR of the energy stack on the design model: a pendulum near upright
    /// with the arm centred is predicted to stay well inside the travel; the same pendulum
    /// with the arm at 57 deg moving outward at 5 rad/s (the state at the catches that
    /// tripped the 120 deg limit in the energy campaign) is predicted beyond 90 deg; a state
    /// the law cannot hold is lost (infinite); no model, no prediction.
    #[test]
    fn predicted_excursion_sees_the_arm_run_out_of_travel() {
        let p = qube_plant::Params::default();
        let plant = qube_plant::lti::LinearPlant::upright(&p).unwrap();
        let g = qube_mpc::lqr::lqr(&plant, &[2.0, 1.0, 0.2, 0.3], 1.0).unwrap();
        let k = [g.k[0], g.k[1], g.k[2], g.k[3]];
        let plain = StateFeedback::new("lqr", k, p.Ts);
        let c = plain.clone().with_model(Model::new(&p));
        let mut i = input(Vector4::new(0.0, PI - 0.1, 0.0, 1.0));
        i.theta_ref = 0.0;
        assert_eq!(plain.predicted_excursion(&i), None);
        let near = c.predicted_excursion(&i).unwrap();
        assert!(near < 45f64.to_radians(), "{}", near.to_degrees());
        i.x = Vector4::new(1.0, PI - 0.17, 5.0, 1.0);
        let out = c.predicted_excursion(&i).unwrap();
        assert!(out > 90f64.to_radians(), "{}", out.to_degrees());
        i.x = Vector4::new(0.0, PI - 1.2, 0.0, -8.0);
        assert_eq!(c.predicted_excursion(&i), Some(f64::INFINITY));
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
