//! The offset-free Kalman filter: the steady-state filter of 8.2.3 on the upright model
//! augmented with an input-disturbance state (see [`crate::kalman::kalman_input_disturbance`]),
//! current form, deviation coordinates about upright like [`super::LinearObserver`]:
//!
//! ```text
//! z_pred = Ad_z z_{k-1} + Bd_z u_applied        z = [dx; d]
//! z_k    = z_pred + L_c (dy_k - C_z z_pred)     x_k = x_eq + dx_k
//! ```
//! The disturbance estimate `d` [V] is what the arm's static friction, a motor offset or a
//! model error does at the amplifier input; [`Estimator::input_disturbance`] hands it to the
//! state feedback, which subtracts it from its command. Without that, the report's filter
//! (which has no model of stiction) lets the estimate drift while the arm sticks, and the
//! LQR walks the arm to its limit under Coulomb friction.

use super::Estimator;
use crate::kalman::DisturbanceObserverGain;
use nalgebra::{Matrix2x5, Matrix5, Matrix5x2, Vector2, Vector4, Vector5};
use qube_plant::lti::LinearPlant;
use qube_plant::State;

/// The offset-free Kalman filter: the pendulum states plus an input disturbance `d` \[V\]
/// (`V_effective = V + d`), predicted and corrected in current form each tick; the
/// disturbance estimate lets the controller cancel a constant input offset.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceObserver {
    ad: Matrix5<f64>,
    bd: Vector5<f64>,
    c: Matrix2x5<f64>,
    lc: Matrix5x2<f64>,
    x_eq: State,
    z: Vector5<f64>,
    x: State,
}

impl DisturbanceObserver {
    /// From a plant and a designed gain.
    pub fn new(plant: &LinearPlant, gain: &DisturbanceObserverGain) -> Self {
        Self {
            ad: gain.ad,
            bd: gain.bd,
            c: gain.c,
            lc: gain.l_current,
            x_eq: plant.x_eq,
            z: Vector5::zeros(),
            x: plant.x_eq,
        }
    }

    /// The current-form gain (5x2).
    pub fn gain(&self) -> &Matrix5x2<f64> {
        &self.lc
    }

    /// The equilibrium the deviations are taken about (after branch selection).
    pub fn equilibrium(&self) -> &State {
        &self.x_eq
    }
}

impl Estimator for DisturbanceObserver {
    fn name(&self) -> &'static str {
        "kalman"
    }

    /// The state as given, the disturbance estimate back to zero.
    fn reset(&mut self, x0: &State) {
        super::nearest_branch(&mut self.x_eq, x0);
        let dx = x0 - self.x_eq;
        self.z = Vector5::new(dx[0], dx[1], dx[2], dx[3], 0.0);
        self.x = *x0;
    }

    fn predict(&mut self, u_applied: f64) {
        self.z = self.ad * self.z + self.bd * u_applied;
        self.x = self.x_eq + Vector4::new(self.z[0], self.z[1], self.z[2], self.z[3]);
    }

    /// A channel that is not valid gets no innovation (as in [`super::LinearObserver`]): the
    /// prediction, disturbance included, stands for it.
    fn correct(&mut self, y: &Vector2<f64>, valid: [bool; 2]) -> &State {
        let dy = Vector2::new(y[0] - self.x_eq[0], y[1] - self.x_eq[1]);
        let mut e = dy - self.c * self.z;
        for j in 0..2 {
            if !valid[j] {
                e[j] = 0.0;
            }
        }
        self.z += self.lc * e;
        self.x = self.x_eq + Vector4::new(self.z[0], self.z[1], self.z[2], self.z[3]);
        &self.x
    }

    fn state(&self) -> &State {
        &self.x
    }

    fn input_disturbance(&self) -> f64 {
        self.z[4]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kalman::{
        input_disturbance_observable, mat4, DEFAULT_Q_DISTURBANCE, REPORT_Q_KF, REPORT_R,
    };
    use crate::lqr::{lqr, REPORT_LQR_Q, REPORT_LQR_R};
    use nalgebra::{DMatrix, DVector, Matrix4, RowVector4};
    use qube_plant::Params;
    use std::f64::consts::PI;

    /// The offset-free filter of the report's Kalman design with the default disturbance
    /// noise, reset to `x0`.
    fn offset_free(plant: &LinearPlant, x0: &State) -> DisturbanceObserver {
        let g = crate::kalman::kalman_input_disturbance(
            plant,
            &mat4(&REPORT_Q_KF),
            &REPORT_R,
            DEFAULT_Q_DISTURBANCE,
        )
        .unwrap();
        let mut of = DisturbanceObserver::new(plant, &g);
        of.reset(x0);
        of
    }

    fn setup() -> (LinearPlant, RowVector4<f64>) {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let k = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap().k;
        (plant, RowVector4::new(k[0], k[1], k[2], k[3]))
    }

    #[test]
    fn disturbance_is_observable_and_the_filter_is_stable() {
        let (plant, _) = setup();
        assert!(input_disturbance_observable(&plant));
        let g = crate::kalman::kalman_input_disturbance(
            &plant,
            &mat4(&REPORT_Q_KF),
            &REPORT_R,
            DEFAULT_Q_DISTURBANCE,
        )
        .unwrap();
        assert_eq!(g.poles.len(), 5);
        assert!(g.poles.iter().all(|z| z.norm() < 1.0), "{:?}", g.poles);
        // The error dynamics of the current form, (I - L_c C) Ad, has the same eigenvalues.
        let e = (Matrix5::identity() - g.l_current * g.c) * g.ad;
        let ev = qube_plant::lti::eig_by_real_part(&crate::lqr::dm(&e)).unwrap();
        assert!(
            qube_plant::lti::pole_mismatch(&ev, &g.poles) < 1e-8,
            "{ev:?}"
        );
        // Without a disturbance-noise density the design is refused with the key's name.
        let e =
            crate::kalman::kalman_input_disturbance(&plant, &mat4(&REPORT_Q_KF), &REPORT_R, 0.0)
                .unwrap_err()
                .to_string();
        assert!(e.contains("q_disturbance"), "{e}");
    }

    /// LQR on the linear discrete model with a constant input disturbance `d0`: the report's
    /// filter settles where the closed form of the loop's fixed point says (an arm offset of
    /// tens of degrees per volt), the offset-free filter (with `u = -K x_hat - d_hat`) at
    /// `x = 0`, `d_hat = d0`, whose closed form is that fixed point.
    #[test]
    fn constant_input_disturbance_leaves_no_offset() {
        let (plant, k) = setup();
        let (ad, bd, c) = (plant.ad, plant.bd, plant.c);
        let d0 = 0.2;
        // The linear loop with u = -K x_hat (- d_hat when `cancel`) for 40 s: (x, u) at the end.
        let simulate = |est: &mut dyn Estimator, cancel: bool| {
            let mut x = Vector4::zeros();
            let mut u = 0.0;
            for _ in 0..20_000 {
                x = ad * x + bd * (u + d0);
                let y = c * x;
                let xh = est.update(&Vector2::new(y[0], y[1] + PI), u) - plant.x_eq;
                let d = if cancel { est.input_disturbance() } else { 0.0 };
                u = -(k * xh)[0] - d;
            }
            (x, u)
        };
        // The report's filter.
        let mut plain = crate::estimators::observer::tests::report_kalman(&plant);
        plain.reset(&plant.x_eq);
        let (x, _) = simulate(&mut plain, false);
        // Fixed point of [x; xh]: x = Ad x + Bd (u + d0), xh = (I - Lc C)(Ad xh + Bd u) + Lc C x,
        // u = -K xh.
        let lc = *plain.gain();
        let ilc = Matrix4::identity() - lc * c;
        let mut m = DMatrix::<f64>::zeros(8, 8);
        let mut rhs = DVector::<f64>::zeros(8);
        let bk = bd * k;
        m.view_mut((0, 0), (4, 4))
            .copy_from(&(Matrix4::identity() - ad));
        m.view_mut((0, 4), (4, 4)).copy_from(&bk);
        rhs.rows_mut(0, 4).copy_from(&(bd * d0));
        m.view_mut((4, 0), (4, 4)).copy_from(&(-(lc * c)));
        m.view_mut((4, 4), (4, 4))
            .copy_from(&(Matrix4::identity() - ilc * (ad - bk)));
        let fixed = m.lu().solve(&rhs).unwrap();
        for i in 0..4 {
            assert!(
                (x[i] - fixed[i]).abs() < 1e-9 * fixed.amax().max(1.0),
                "state {i}: {} vs closed form {}",
                x[i],
                fixed[i]
            );
        }
        assert!(x[0].abs() > 0.1, "the plain filter's arm offset {}", x[0]);
        // The offset-free filter.
        let mut of = offset_free(&plant, &plant.x_eq);
        let (x, u) = simulate(&mut of, true);
        assert!(x.amax() < 1e-9, "offset {x}");
        assert!((of.input_disturbance() - d0).abs() < 1e-9);
        assert!((u + d0).abs() < 1e-9);
    }

    #[test]
    fn reset_starts_without_disturbance_on_the_nearest_branch() {
        let (plant, _) = setup();
        let of = offset_free(&plant, &State::new(0.1, -PI + 0.02, 0.5, 0.0));
        assert!((of.equilibrium()[1] + PI).abs() < 1e-12);
        assert_eq!(of.input_disturbance(), 0.0);
        assert_eq!(of.state()[2], 0.5);
    }
}
