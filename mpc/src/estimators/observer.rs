//! Linear observers in current (filter) form on the ZOH model about an equilibrium:
//! the Luenberger observer (8.2.2) and the steady-state Kalman filter (8.2.3).
//!
//! ```text
//! dx_pred = Ad dx_{k-1} + Bd u_applied
//! dx_k    = dx_pred + L_c (dy_k - C dx_pred)        x_k = x_eq + dx_k
//! ```
//! Current form uses the measurement of the same sample (no one-sample delay, which matters
//! for the fast upright pole at +14.8 rad/s). Deviation coordinates are about `x_eq`; on
//! [`Estimator::reset`] the equilibrium's alpha is moved by whole turns to the branch nearest
//! the initial state, so unwrapped encoder angles such as `alpha = -pi` or `3 pi` work.
//! A channel that is not valid ([`Estimator::correct`]) gets no innovation: the prediction
//! stands for it.

use super::Estimator;
use crate::kalman::DiscreteObserverGain;
use nalgebra::{Matrix2x4, Matrix4, Matrix4x2, Vector2, Vector4};
use qube_plant::lti::LinearPlant;
use qube_plant::State;

/// A discrete linear observer in current form (Luenberger or steady-state Kalman gain,
/// report sections 8.2.2-8.2.3): predict with the ZOH model, correct with the encoders.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearObserver {
    ad: Matrix4<f64>,
    bd: Vector4<f64>,
    c: Matrix2x4<f64>,
    lc: Matrix4x2<f64>,
    x_eq: State,
    dx: Vector4<f64>,
    x: State,
    name: &'static str,
}

impl LinearObserver {
    /// From a plant and a designed discrete gain (current form `L_c`), named `observer`
    /// (see [`LinearObserver::named`]).
    pub fn new(plant: &LinearPlant, gain: &DiscreteObserverGain) -> Self {
        Self {
            ad: plant.ad,
            bd: plant.bd,
            c: plant.c,
            lc: gain.l_current,
            x_eq: plant.x_eq,
            dx: Vector4::zeros(),
            x: plant.x_eq,
            name: "observer",
        }
    }

    /// The same observer under `name` (its [`Estimator::name`]).
    pub fn named(self, name: &'static str) -> Self {
        Self { name, ..self }
    }

    /// The current-form gain.
    pub fn gain(&self) -> &Matrix4x2<f64> {
        &self.lc
    }

    /// The equilibrium the deviations are taken about (after branch selection).
    pub fn equilibrium(&self) -> &State {
        &self.x_eq
    }
}

impl Estimator for LinearObserver {
    fn name(&self) -> &'static str {
        self.name
    }

    fn reset(&mut self, x0: &State) {
        // Keep the equilibrium's alpha modulo 2 pi, on the branch nearest x0.
        super::nearest_branch(&mut self.x_eq, x0);
        self.dx = x0 - self.x_eq;
        self.x = *x0;
    }

    fn predict(&mut self, u_applied: f64) {
        self.dx = self.ad * self.dx + self.bd * u_applied;
        self.x = self.x_eq + self.dx;
    }

    /// With a channel missing, its innovation is zeroed and the designed gain applied to the
    /// other (for the few samples of a ride-through; the steady-state gain is designed for
    /// both angles).
    fn correct(&mut self, y: &Vector2<f64>, valid: [bool; 2]) -> &State {
        let dy = Vector2::new(y[0] - self.x_eq[0], y[1] - self.x_eq[1]);
        let mut e = dy - self.c * self.dx;
        for j in 0..2 {
            if !valid[j] {
                e[j] = 0.0;
            }
        }
        self.dx += self.lc * e;
        self.x = self.x_eq + self.dx;
        &self.x
    }

    fn state(&self) -> &State {
        &self.x
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::kalman::{
        kalman_discrete, luenberger_discrete, mat4, report_luenberger_poles, REPORT_Q_KF, REPORT_R,
    };
    use qube_plant::Params;
    use std::f64::consts::PI;

    /// Noise-free linear data: the error must decay like the designed poles.
    fn converges(mut obs: LinearObserver, plant: &LinearPlant, steps: usize, tol: f64) {
        let mut x = plant.x_eq + Vector4::new(0.02, -0.03, 0.5, -0.8);
        obs.reset(&plant.x_eq);
        for k in 0..steps {
            let u = 0.5 * (k as f64 * 0.05).sin();
            x = plant.x_eq + plant.ad * (x - plant.x_eq) + plant.bd * u;
            obs.update(&Vector2::new(x[0], x[1]), u);
        }
        let e = (obs.state() - x).amax();
        assert!(e < tol, "error {e}");
    }

    /// The report's Luenberger observer (8.2.2) on `plant`.
    pub(crate) fn report_luenberger(plant: &LinearPlant) -> LinearObserver {
        LinearObserver::new(
            plant,
            &luenberger_discrete(plant, &report_luenberger_poles()).unwrap(),
        )
    }

    /// The report's steady-state Kalman filter (8.2.3) on `plant`.
    pub(crate) fn report_kalman(plant: &LinearPlant) -> LinearObserver {
        LinearObserver::new(
            plant,
            &kalman_discrete(plant, &mat4(&REPORT_Q_KF), &REPORT_R).unwrap(),
        )
    }

    #[test]
    fn observers_converge_on_the_linear_model() {
        let p = Params::default();
        let plant = LinearPlant::upright(&p).unwrap();
        // Luenberger poles at -100: e^{-100 t}, 0.2 s is 20 time constants.
        converges(report_luenberger(&plant), &plant, 100, 1e-6);
        // Kalman poles at ~-6.3: 3 s is ~19 time constants.
        converges(report_kalman(&plant), &plant, 1500, 1e-6);
    }

    #[test]
    fn reset_picks_the_nearest_upright_branch() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let mut obs = report_luenberger(&plant);
        obs.reset(&State::new(0.0, -PI + 0.01, 0.0, 0.0));
        assert!((obs.equilibrium()[1] + PI).abs() < 1e-12);
        let x = *obs.update(&Vector2::new(0.0, -PI + 0.01), 0.0);
        assert!((x[1] - (-PI + 0.01)).abs() < 1e-3, "{x}");
    }

    /// With no valid channel the observer is its model; with one, the other channel's
    /// innovation is zero (exactly the prediction's value for it before the gain).
    #[test]
    fn correction_uses_only_the_valid_channels() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let mut obs = report_kalman(&plant);
        let x0 = plant.x_eq + Vector4::new(0.01, -0.02, 0.3, -0.4);
        obs.reset(&x0);
        let mut dx = x0 - plant.x_eq;
        for _ in 0..7 {
            obs.predict(0.5);
            obs.correct(&Vector2::new(f64::NAN, f64::NAN), [false, false]);
            dx = plant.ad * dx + plant.bd * 0.5;
        }
        assert!((obs.state() - (plant.x_eq + dx)).amax() < 1e-15);
        obs.predict(0.2);
        let pred = *obs.state() - plant.x_eq;
        let y = Vector2::new(plant.x_eq[0] + 0.02, f64::NAN);
        let x = *obs.correct(&y, [true, false]) - plant.x_eq;
        let want = pred + obs.gain().column(0) * (0.02 - pred[0]);
        assert!((x - want).amax() < 1e-15, "{x} vs {want}");
    }
}
