//! Observer design: Luenberger (pole placement on the dual pair), steady-state Kalman filters
//! (continuous and the discrete 2 ms one the runtime uses) and the report's "generative"
//! process-noise estimate (8.2.3 linear, 11 nonlinear) from logged data.
//!
//! Outputs are the two encoder angles, `C = [[1, 0, 0, 0], [0, 1, 0, 0]]`.

use crate::lqr::{dm, DesignError};
use crate::place::place_observer;
use crate::riccati::{care, dare};
use nalgebra::{
    DMatrix, Matrix2, Matrix2x5, Matrix4, Matrix4x2, Matrix5, Matrix5x2, Vector4, Vector5,
};
use qube_plant::integrate::{steps, Method};
use qube_plant::lti::LinearPlant;
use qube_plant::lti::C64;
use qube_plant::{Model, State};

/// The report's measurement-noise covariance (8.2.3): the encoder quantisation variance
/// `(res / (2 sqrt 3))^2` with `res = 2 pi / 2048`, printed as `7.84e-7` per angle.
pub const REPORT_R: [f64; 2] = [7.84e-7, 7.84e-7];

/// The quantisation variance of an encoder with `counts` counts per revolution,
/// `(2 pi / counts)^2 / 12`.
pub fn quantisation_variance(counts: f64) -> f64 {
    let res = 2.0 * std::f64::consts::PI / counts;
    res * res / 12.0
}

/// The report's process-noise covariance of 8.2.3 (generative estimate from a chirp run),
/// row-major. It is symmetric and positive definite as printed.
pub const REPORT_Q_KF: [[f64; 4]; 4] = [
    [1.83e-6, -3.86e-7, 4.00e-5, -7.38e-5],
    [-3.86e-7, 2.40e-6, 1.39e-6, 1.86e-4],
    [4.00e-5, 1.39e-6, 4.28e-3, 7.32e-4],
    [-7.38e-5, 1.86e-4, 7.32e-4, 3.31e-2],
];

/// The report's EKF process-noise covariance of section 11, **symmetrised**.
///
/// As printed the matrix is not symmetric: element (2,4) reads `2.44e-4` and (4,2) reads
/// `2.44e-5`. Only `2.44e-5` is admissible: with `2.44e-4` the (alpha, alpha_dot) minor is
/// `5.89e-6 * 6.60e-3 - (2.44e-4)^2 = -2.07e-8 < 0`, so the matrix would not be a covariance.
/// Both entries are therefore `2.44e-5` (checked in the tests).
pub const REPORT_Q_EKF: [[f64; 4]; 4] = [
    [2.90e-6, -2.21e-6, 5.21e-5, 5.17e-6],
    [-2.21e-6, 5.89e-6, -2.20e-5, 2.44e-5],
    [5.21e-5, -2.20e-5, 5.20e-3, -1.70e-3],
    [5.17e-6, 2.44e-5, -1.70e-3, 6.60e-3],
];

/// A row-major 4x4 array as a matrix.
pub fn mat4(rows: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| rows[i][j])
}

/// An observer gain with its error-dynamics poles.
#[derive(Debug, Clone, PartialEq)]
pub struct ObserverGain {
    /// `L` (4x2).
    pub l: Matrix4x2<f64>,
    /// Eigenvalues of `A - L C` (continuous) or `Ad - L_p C` (discrete, z-plane), sorted.
    pub poles: Vec<C64>,
}

fn to_l(m: &DMatrix<f64>) -> Matrix4x2<f64> {
    Matrix4x2::from_fn(|i, j| m[(i, j)])
}

/// Continuous Luenberger gain: `eig(A - L C)` at `poles` (the report uses
/// `[-200, -200, -100, -100]`). Two outputs and double poles: the placement gives each double
/// pole two independent eigenvectors (no Jordan block), see [`crate::place`].
pub fn luenberger(plant: &LinearPlant, poles: &[C64; 4]) -> Result<ObserverGain, DesignError> {
    let p = place_observer(&dm(&plant.a), &dm(&plant.c), poles)?;
    Ok(ObserverGain {
        l: to_l(&p.k),
        poles: p.poles,
    })
}

/// The report's Luenberger poles `[-200, -200, -100, -100]` (8.2.2).
pub fn report_luenberger_poles() -> [C64; 4] {
    [
        C64::new(-200.0, 0.0),
        C64::new(-200.0, 0.0),
        C64::new(-100.0, 0.0),
        C64::new(-100.0, 0.0),
    ]
}

/// A discrete observer in *current* (filter) form for the runtime:
/// `x_pred = Ad x_{k-1} + Bd u_{k-1}`, `x_k = x_pred + L_c (y_k - C x_pred)`.
/// The error of `x_k` evolves with `(I - L_c C) Ad`, whose eigenvalues equal those of
/// `Ad - L_p C` with the predictor gain `L_p = Ad L_c`.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscreteObserverGain {
    /// Current-form gain `L_c` (used by the runtime).
    pub l_current: Matrix4x2<f64>,
    /// Predictor-form gain `L_p = Ad L_c`.
    pub l_predictor: Matrix4x2<f64>,
    /// z-plane error poles, sorted.
    pub poles: Vec<C64>,
}

/// Discrete Luenberger observer at `plant.ts`: continuous poles `s_i` are mapped to
/// `z_i = exp(s_i Ts)` and placed for `Ad - L_p C`, then `L_c = Ad^-1 L_p`.
pub fn luenberger_discrete(
    plant: &LinearPlant,
    poles: &[C64; 4],
) -> Result<DiscreteObserverGain, DesignError> {
    let z: Vec<C64> = poles.iter().map(|s| (s * plant.ts).exp()).collect();
    let p = place_observer(&dm(&plant.ad), &dm(&plant.c), &z)?;
    let lp = to_l(&p.k);
    let adi = plant
        .ad
        .try_inverse()
        .ok_or_else(|| DesignError::Invalid("Ad is singular".into()))?;
    Ok(DiscreteObserverGain {
        l_current: adi * lp,
        l_predictor: lp,
        poles: p.poles,
    })
}

/// Check a covariance: finite, symmetric, positive semidefinite.
pub fn check_covariance(q: &Matrix4<f64>, what: &str) -> Result<(), DesignError> {
    if q.iter().any(|v| !v.is_finite()) {
        return Err(DesignError::Invalid(format!("{what}: non-finite entry")));
    }
    if (q - q.transpose()).amax() > 1e-12 * q.amax().max(1e-300) {
        return Err(DesignError::Invalid(format!("{what}: not symmetric")));
    }
    let ev = qube_plant::lti::eig::symmetric_eigenvalues(q)
        .map_err(|e| DesignError::Invalid(format!("{what}: {e}")))?;
    if ev.iter().any(|v| *v < -1e-12 * q.amax()) {
        return Err(DesignError::Invalid(format!(
            "{what}: not positive semidefinite (smallest eigenvalue {:.3e})",
            ev.min()
        )));
    }
    Ok(())
}

/// Continuous steady-state Kalman filter (8.2.3): `P` solves
/// `A P + P A^T - P C^T R^-1 C P + Q = 0` (the CARE of the dual pair), `L = P C^T R^-1`.
pub fn kalman_continuous(
    plant: &LinearPlant,
    q: &Matrix4<f64>,
    r: &[f64; 2],
) -> Result<ObserverGain, DesignError> {
    check_covariance(q, "Q")?;
    let rm = DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(r));
    let s = care(
        &dm(&plant.a.transpose()),
        &dm(&plant.c.transpose()),
        &dm(q),
        &rm,
    )?;
    Ok(ObserverGain {
        l: to_l(&s.k.transpose()),
        poles: s.poles,
    })
}

/// Van Loan: `Qd = int_0^Ts exp(A t) Q exp(A^T t) dt`.
pub fn van_loan_qd(a: &Matrix4<f64>, q: &Matrix4<f64>, ts: f64) -> Matrix4<f64> {
    let qd = van_loan_qd_dyn(&dm(a), &dm(q), ts);
    Matrix4::from_fn(|i, j| qd[(i, j)])
}

/// [`van_loan_qd`] for any state dimension.
pub fn van_loan_qd_dyn(a: &DMatrix<f64>, q: &DMatrix<f64>, ts: f64) -> DMatrix<f64> {
    let n = a.nrows();
    let mut m = DMatrix::<f64>::zeros(2 * n, 2 * n);
    m.view_mut((0, 0), (n, n)).copy_from(&(-a * ts));
    m.view_mut((0, n), (n, n)).copy_from(&(q * ts));
    m.view_mut((n, n), (n, n)).copy_from(&(a.transpose() * ts));
    let e = m.exp();
    let m12 = e.view((0, n), (n, n)).into_owned();
    let m22 = e.view((n, n), (n, n)).into_owned();
    let qd = m22.transpose() * m12;
    (&qd + qd.transpose()) * 0.5
}

/// Discrete steady-state Kalman filter for general `Qd`, `Rd` on `(Ad, C)`: `P` (a priori)
/// solves the filter DARE; `L_c = P C^T (C P C^T + Rd)^-1`, `L_p = Ad L_c`.
pub fn kalman_discrete_with(
    plant: &LinearPlant,
    qd: &Matrix4<f64>,
    rd: &Matrix2<f64>,
) -> Result<DiscreteObserverGain, DesignError> {
    check_covariance(qd, "Qd")?;
    let s = dare(
        &dm(&plant.ad.transpose()),
        &dm(&plant.c.transpose()),
        &dm(qd),
        &dm(rd),
    )?;
    let p = Matrix4::from_fn(|i, j| s.x[(i, j)]);
    let c = plant.c;
    let sinv = (c * p * c.transpose() + rd)
        .try_inverse()
        .ok_or_else(|| DesignError::Invalid("innovation covariance singular".into()))?;
    let lc = p * c.transpose() * sinv;
    let lp = plant.ad * lc;
    Ok(DiscreteObserverGain {
        l_current: lc,
        l_predictor: lp,
        poles: s.poles,
    })
}

/// The discrete 2 ms Kalman filter the runtime uses: the discrete equivalent of the report's
/// continuous design, `Qd` by Van Loan from `Q` and `Rd = R / Ts` (the continuous design
/// treats `R` as a spectral density). Its error poles are `exp(s_i Ts)` of the continuous
/// filter's to first order in `Ts`, so it behaves like the report's filter. (Treating `R` as
/// the per-sample variance instead gives a much faster filter: use [`kalman_discrete_with`].)
pub fn kalman_discrete(
    plant: &LinearPlant,
    q: &Matrix4<f64>,
    r: &[f64; 2],
) -> Result<DiscreteObserverGain, DesignError> {
    let qd = van_loan_qd(&plant.a, q, plant.ts);
    let rd = Matrix2::new(r[0], 0.0, 0.0, r[1]) / plant.ts;
    kalman_discrete_with(plant, &qd, &rd)
}

/// The default process-noise density of the input-disturbance state [V^2/s]: the disturbance
/// is a random walk fast enough to follow what the state feedback meets in the lab, not only a
/// constant. Its scale is the arm's static friction, `tau_s Rm / Km ~ 0.19 V` at the amplifier
/// input, which flips by twice that when the arm reverses: `(2 * 0.19 V)^2 / 0.1 s ~ 1.5 V^2/s`
/// follows the flips in about 0.1 s and already balances the `balance_kalman_lqr` campaign
/// (every fault-free run, either friction model). While catching a swinging pendulum on a
/// +-10 % plant the state also absorbs the model error, which takes a faster estimate: with the
/// `swingup_energy` campaign's 1532 fault-free runs (2000 as shipped) the theta trips after a
/// catch fall from 28 (0.5) to 14 (1.5), 10 (5), 7 (20) and 6 (60), while the fault-free
/// balance runs stay 305/305 at 20. The default is 20 (the disturbance follows a friction
/// flip in ~7 ms); the report's `Q` of 8.2.3 is kept for the plant states.
pub const DEFAULT_Q_DISTURBANCE: f64 = 20.0;

/// A discrete steady-state Kalman filter on the plant augmented with a constant (random-walk)
/// input disturbance `d` in volts, in current form: the offset-free filter.
///
/// ```text
/// z = [dx; d]     z+ = Ad_z z + Bd_z u + w,   Ad_z = [[Ad, Bd], [0, 1]],  Bd_z = [Bd; 0]
/// y = C_z z = [theta, alpha]
/// ```
/// `Ad_z` is the exact ZOH of `A_z = [[A, B], [0, 0]]` (the disturbance is held over the sample
/// like the input). A controller that applies `u = u_fb - d_hat` makes the plant see `u_fb`
/// plus an estimation error that vanishes in steady state, so a constant input disturbance
/// (friction holding the arm, a motor offset, a model error acting through the input) leaves
/// no steady-state offset.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceObserverGain {
    /// `Ad_z` (5x5).
    pub ad: Matrix5<f64>,
    /// `Bd_z` (5).
    pub bd: Vector5<f64>,
    /// `C_z` (2x5).
    pub c: Matrix2x5<f64>,
    /// Current-form gain `L_c` (5x2): `z = z_pred + L_c (y - C_z z_pred)`.
    pub l_current: Matrix5x2<f64>,
    /// z-plane error poles (eigenvalues of `Ad_z - Ad_z L_c C_z`), sorted.
    pub poles: Vec<C64>,
}

/// The input-disturbance model of `plant` (`Ad_z`, `Bd_z`, `C_z`, and the continuous `A_z`).
pub fn input_disturbance_model(
    plant: &LinearPlant,
) -> (Matrix5<f64>, Vector5<f64>, Matrix2x5<f64>, Matrix5<f64>) {
    let mut ad = Matrix5::zeros();
    ad.fixed_view_mut::<4, 4>(0, 0).copy_from(&plant.ad);
    ad.fixed_view_mut::<4, 1>(0, 4).copy_from(&plant.bd);
    ad[(4, 4)] = 1.0;
    let mut a = Matrix5::zeros();
    a.fixed_view_mut::<4, 4>(0, 0).copy_from(&plant.a);
    a.fixed_view_mut::<4, 1>(0, 4).copy_from(&plant.b);
    let mut bd = Vector5::zeros();
    bd.fixed_rows_mut::<4>(0).copy_from(&plant.bd);
    let mut c = Matrix2x5::zeros();
    c.fixed_view_mut::<2, 4>(0, 0).copy_from(&plant.c);
    (ad, bd, c, a)
}

/// Whether the disturbance state is observable: the Hautus test of the augmented pair at its
/// only new mode `z = 1`, `rank [[Ad - I, Bd], [C, 0]] = 5`, i.e. the plant has no
/// transmission zero at `z = 1` from the input to the two angles (a constant input must move
/// the angles). The plant's own modes are observable from the two encoders.
pub fn input_disturbance_observable(plant: &LinearPlant) -> bool {
    let (ad, _, c, _) = input_disturbance_model(plant);
    let mut h = DMatrix::<f64>::zeros(7, 5);
    h.view_mut((0, 0), (5, 5))
        .copy_from(&(ad - Matrix5::identity()));
    h.view_mut((5, 0), (2, 5)).copy_from(&c);
    qube_plant::lti::eig::singular_values(&h).is_ok_and(|sv| sv.min() > 1e-9 * sv.max())
}

/// The offset-free filter: the discrete equivalent of the continuous design on the augmented
/// model with the report's `Q` (4x4) on the plant states, `q_d` on the disturbance, and `R`,
/// discretised like [`kalman_discrete`] (`Qd` by Van Loan on `A_z`, `Rd = R / Ts`).
pub fn kalman_input_disturbance(
    plant: &LinearPlant,
    q: &Matrix4<f64>,
    r: &[f64; 2],
    q_d: f64,
) -> Result<DisturbanceObserverGain, DesignError> {
    check_covariance(q, "Q")?;
    if !(q_d.is_finite() && q_d > 0.0) {
        return Err(DesignError::Invalid(format!(
            "q_disturbance: must be finite and > 0, got {q_d}"
        )));
    }
    if !input_disturbance_observable(plant) {
        return Err(DesignError::Invalid(
            "the input disturbance is not observable from the two angles (zero at z = 1)".into(),
        ));
    }
    let (ad, bd, c, a) = input_disturbance_model(plant);
    let mut qz = DMatrix::<f64>::zeros(5, 5);
    qz.view_mut((0, 0), (4, 4)).copy_from(q);
    qz[(4, 4)] = q_d;
    let qd = van_loan_qd_dyn(&dm(&a), &qz, plant.ts);
    let rd = Matrix2::new(r[0], 0.0, 0.0, r[1]) / plant.ts;
    let s = dare(&dm(&ad.transpose()), &dm(&c.transpose()), &qd, &dm(&rd))?;
    let p = Matrix5::from_fn(|i, j| s.x[(i, j)]);
    let sinv = (c * p * c.transpose() + rd)
        .try_inverse()
        .ok_or_else(|| DesignError::Invalid("innovation covariance singular".into()))?;
    Ok(DisturbanceObserverGain {
        ad,
        bd,
        c,
        l_current: p * c.transpose() * sinv,
        poles: s.poles,
    })
}

/// Errors of the generative estimate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GenerativeError {
    /// Too few samples, or inputs and transitions do not match.
    #[error("need at least 2 samples of x and as many inputs as transitions (x: {nx}, u: {nu})")]
    Length {
        /// State samples given.
        nx: usize,
        /// Inputs given.
        nu: usize,
    },
    /// The data has a NaN or infinite value at this sample.
    #[error("non-finite data at sample {0}")]
    NonFinite(usize),
}

fn check_data(x: &[State], u: &[f64]) -> Result<(), GenerativeError> {
    if x.len() < 2 || u.len() + 1 < x.len() {
        return Err(GenerativeError::Length {
            nx: x.len(),
            nu: u.len(),
        });
    }
    for (i, xi) in x.iter().enumerate() {
        if xi.iter().any(|v| !v.is_finite()) || (i + 1 < x.len() && !u[i].is_finite()) {
            return Err(GenerativeError::NonFinite(i));
        }
    }
    Ok(())
}

fn second_moment(res: impl Iterator<Item = Vector4<f64>>) -> Matrix4<f64> {
    let mut acc = Matrix4::zeros();
    let mut n = 0usize;
    for r in res {
        acc += r * r.transpose();
        n += 1;
    }
    acc / n as f64
}

/// The generative process-noise estimate of 8.2.3 with the linear discrete model:
/// `Q = 1/N sum (x_i - F x_{i-1} - G u_{i-1})(...)^T` over the `N = x.len() - 1` transitions,
/// in deviation coordinates about `x_eq` (the linearisation point of `F`, `G`). `x` are the
/// measured states (angles from the encoders, velocities e.g. from the filtered derivative),
/// `u[i]` the input applied from sample `i` to `i + 1`. Like the report, this is the second
/// moment of the residual (no mean removed).
pub fn generative_q_linear(
    f: &Matrix4<f64>,
    g: &Vector4<f64>,
    x_eq: &State,
    x: &[State],
    u: &[f64],
) -> Result<Matrix4<f64>, GenerativeError> {
    check_data(x, u)?;
    Ok(second_moment((1..x.len()).map(|i| {
        (x[i] - x_eq) - f * (x[i - 1] - x_eq) - g * u[i - 1]
    })))
}

/// The same estimate with the nonlinear one-step map of section 11: `substeps` RK4 steps over
/// `ts` with the input held.
pub fn generative_q_nonlinear(
    model: &Model,
    ts: f64,
    substeps: usize,
    x: &[State],
    u: &[f64],
) -> Result<Matrix4<f64>, GenerativeError> {
    check_data(x, u)?;
    let n = substeps.max(1);
    let h = ts / n as f64;
    Ok(second_moment((1..x.len()).map(|i| {
        x[i] - steps(model, Method::Rk4, &x[i - 1], u[i - 1], h, n)
    })))
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_plant::lti::pole_mismatch;
    use qube_plant::Params;
    use rand::{Rng, SeedableRng};

    fn c(re: f64, im: f64) -> C64 {
        C64::new(re, im)
    }

    #[test]
    fn report_covariances_are_admissible_and_the_ekf_typo_is_not() {
        check_covariance(&mat4(&REPORT_Q_KF), "8.2.3").unwrap();
        check_covariance(&mat4(&REPORT_Q_EKF), "11").unwrap();
        let mut printed = mat4(&REPORT_Q_EKF);
        printed[(1, 3)] = 2.44e-4;
        printed[(3, 1)] = 2.44e-4;
        assert!(check_covariance(&printed, "11 with 2.44e-4").is_err());
        assert!((quantisation_variance(2048.0) - 7.84e-7).abs() < 1e-9);
    }

    #[test]
    fn luenberger_places_report_poles() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let want = report_luenberger_poles();
        let g = luenberger(&plant, &want).unwrap();
        let acl = plant.a - g.l * plant.c;
        let ev = qube_plant::lti::eig_by_real_part(&dm(&acl)).unwrap();
        assert!(pole_mismatch(&ev, &want) < 1e-6, "{ev:?}");
        let d = luenberger_discrete(&plant, &want).unwrap();
        let z: Vec<C64> = want.iter().map(|s| (s * plant.ts).exp()).collect();
        let ev =
            qube_plant::lti::eig_by_real_part(&dm(&(plant.ad - plant.ad * d.l_current * plant.c)))
                .unwrap();
        assert!(pole_mismatch(&ev, &z) < 1e-6, "{ev:?}");
    }

    #[test]
    fn continuous_kalman_reproduces_report_poles() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let g = kalman_continuous(&plant, &mat4(&REPORT_Q_KF), &REPORT_R).unwrap();
        let want = [
            c(-6.2600, 7.4266),
            c(-6.2600, -7.4266),
            c(-16.8315, 6.1728),
            c(-16.8315, -6.1728),
        ];
        // Q is printed to three significant digits: the poles follow to ~3e-4 relative
        // (-6.2621 +- 7.4287i, -16.8331 +- 6.1768i).
        assert!(pole_mismatch(&g.poles, &want) < 5e-4, "{:?}", g.poles);
    }

    #[test]
    fn discrete_kalman_is_the_sampled_continuous_design() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let q = mat4(&REPORT_Q_KF);
        let gc = kalman_continuous(&plant, &q, &REPORT_R).unwrap();
        let gd = kalman_discrete(&plant, &q, &REPORT_R).unwrap();
        let back: Vec<C64> = gd.poles.iter().map(|z| z.ln() / plant.ts).collect();
        assert!(
            pole_mismatch(&back, &gc.poles) < 2e-2,
            "{back:?} vs {:?}",
            gc.poles
        );
        assert!((gd.l_predictor - plant.ad * gd.l_current).amax() < 1e-12);
        // Current-form L_c ~ L Ts for small Ts.
        assert!((gd.l_current / plant.ts - gc.l).amax() < 0.05 * gc.l.amax());
    }

    #[test]
    fn van_loan_matches_quadrature() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let q = mat4(&REPORT_Q_KF);
        let ts = 0.01;
        let qd = van_loan_qd(&plant.a, &q, ts);
        // Simpson's rule on exp(A t) Q exp(A t)^T.
        let n = 200;
        let mut acc = Matrix4::zeros();
        for i in 0..=n {
            let t = ts * i as f64 / n as f64;
            let e = dm(&(plant.a * t)).exp();
            let e = Matrix4::from_fn(|r, cc| e[(r, cc)]);
            let w = if i == 0 || i == n {
                1.0
            } else if i % 2 == 1 {
                4.0
            } else {
                2.0
            };
            acc += e * q * e.transpose() * w;
        }
        acc *= ts / n as f64 / 3.0;
        assert!((qd - acc).amax() < 1e-9 * qd.amax(), "{qd} vs {acc}");
    }

    fn gaussian(rng: &mut impl Rng) -> f64 {
        // Box-Muller.
        let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    #[test]
    fn generative_estimates_recover_the_injected_noise() {
        let p = Params::default();
        let plant = LinearPlant::upright(&p).unwrap();
        let model = Model::new(&p);
        let q_true = mat4(&REPORT_Q_EKF) * 1e-2;
        let l = q_true.cholesky().unwrap().l();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let n = 20_000;
        // Linear data about upright, stabilised by the LQR so it stays near the equilibrium.
        let k = crate::lqr::lqr(&plant, &crate::lqr::REPORT_LQR_Q, 1.0)
            .unwrap()
            .k;
        let mut xs = vec![plant.x_eq];
        let mut us = Vec::new();
        let mut xn = vec![Vector4::new(0.0, 0.3, 0.0, 0.0)];
        let mut un = Vec::new();
        for i in 0..n {
            let w = l * Vector4::from_fn(|_, _| gaussian(&mut rng));
            let u = -(k * (xs[i] - plant.x_eq))[0] + gaussian(&mut rng);
            xs.push(plant.x_eq + plant.ad * (xs[i] - plant.x_eq) + plant.bd * u + w);
            us.push(u);
            // Nonlinear data around the hanging position with a sine input.
            let un_i = 2.0 * (i as f64 * 0.01).sin();
            let w2 = l * Vector4::from_fn(|_, _| gaussian(&mut rng));
            xn.push(steps(&model, Method::Rk4, &xn[i], un_i, p.Ts / 2.0, 2) + w2);
            un.push(un_i);
        }
        let tol = |est: &Matrix4<f64>| {
            // Sampling error of a second moment is ~ sqrt(2/N) of the diagonal scale.
            for i in 0..4 {
                for j in 0..4 {
                    let s = (q_true[(i, i)] * q_true[(j, j)]).sqrt();
                    assert!(
                        (est[(i, j)] - q_true[(i, j)]).abs() < 0.05 * s,
                        "({i},{j}) {est} vs {q_true}"
                    );
                }
            }
        };
        tol(&generative_q_linear(&plant.ad, &plant.bd, &plant.x_eq, &xs, &us).unwrap());
        tol(&generative_q_nonlinear(&model, p.Ts, 2, &xn, &un).unwrap());
        assert!(generative_q_linear(&plant.ad, &plant.bd, &plant.x_eq, &xs[..1], &us).is_err());
    }
}
