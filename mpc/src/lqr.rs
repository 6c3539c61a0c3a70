//! State-feedback design about an equilibrium: LQR (continuous and discrete), the
//! integral-extended LQR of report 9.2 and pole placement (plain and integral-extended, 8.1.1
//! and 9.1).
//!
//! **Conventions.** The state is `x = [theta, alpha, theta_dot, alpha_dot]`, the upright
//! equilibrium `x_up = [0, pi, 0, 0]`, and every gain is used as `u = -K (x - x_ref)` with
//! `x_ref = [theta_ref, pi, 0, 0]`. The integral-extended designs add the state
//! `z = integral of (theta_ref - theta) dt` (so `z_dot = theta_ref - theta`) and use
//! `u = -K5 [x - x_ref; z]` where `K5 = [K, k_z]`. For the report's weights `k_z > 0`: in
//! steady state the other terms vanish and the integrator alone supplies the voltage that
//! holds the arm against the cable stiffness, so `z` settles at `-u_ss / k_z`. (Controllers
//! that integrate `theta - theta_ref` instead must flip the sign of `k_z`.)

use crate::place::{place, PlaceError};
use crate::riccati::{care, dare, RiccatiError};
use nalgebra::{DMatrix, RowVector4, SMatrix};
use qube_plant::lti::{LinearPlant, C64};

/// Errors of a state-feedback or observer design.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignError {
    /// The Riccati equation has no stabilising solution.
    #[error(transparent)]
    Riccati(#[from] RiccatiError),
    /// The poles cannot be placed.
    #[error(transparent)]
    Place(#[from] PlaceError),
    /// The inputs are inconsistent (the message says how).
    #[error("{0}")]
    Invalid(String),
    /// The linearisation or its discretisation could not be computed (bounded numerics).
    #[error(transparent)]
    Numeric(#[from] qube_plant::lti::NumericError),
}

/// Copy a fixed-size matrix into a `DMatrix`.
pub fn dm<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> DMatrix<f64> {
    DMatrix::from_column_slice(R, C, m.as_slice())
}

/// A state-feedback gain `u = -K (x - x_ref)` with its closed-loop poles.
#[derive(Debug, Clone, PartialEq)]
pub struct Gain<const N: usize> {
    /// The gain row `K` (`u = -K (x - x_ref)`) [V per unit of each state].
    pub k: SMatrix<f64, 1, N>,
    /// Eigenvalues of `A - B K` (continuous) or `Ad - Bd K` (discrete), sorted.
    pub poles: Vec<C64>,
}

/// The report's LQR state weights in radians (8.1.2, normalised by 135 deg, 360 deg, 10 rad/s,
/// 30 rad/s): `diag(1/45, 0.5, 0.01, 1/3)`; `R = 1` (100/10^2 normalised by 10 V).
pub const REPORT_LQR_Q: [f64; 4] = [1.0 / 45.0, 0.5, 0.01, 1.0 / 3.0];
/// The report's LQR input weight.
pub const REPORT_LQR_R: f64 = 1.0;
/// The fifth (integral) weight of the extended LQR (9.2).
pub const REPORT_LQR_INTEGRAL_Q: f64 = 20.0;
/// The pole of the integral state of the extended pole placement [1/s] (9.1).
pub const REPORT_INTEGRAL_POLE: f64 = -20.0;

fn diag(v: &[f64]) -> Result<DMatrix<f64>, DesignError> {
    if v.iter().any(|x| !x.is_finite() || *x < 0.0) {
        return Err(DesignError::Invalid(format!(
            "weights must be finite and >= 0: {v:?}"
        )));
    }
    Ok(DMatrix::from_diagonal(
        &nalgebra::DVector::from_column_slice(v),
    ))
}

fn to_gain<const N: usize>(k: &DMatrix<f64>, poles: Vec<C64>) -> Gain<N> {
    Gain {
        k: SMatrix::<f64, 1, N>::from_iterator(k.iter().copied()),
        poles,
    }
}

/// Continuous LQR: minimise `int x^T Q x + R u^2` for `x_dot = A x + B u`, `Q = diag(q)`.
///
/// The report's design (section 8.1.2): `Q = diag(1/45, 0.5, 0.01, 1/3)`, `R = 1` gives
/// `K = [-1.1002, 18.5731, -0.3100, 1.4081]` and a stable closed loop.
///
/// ```
/// use qube_mpc::lqr::{lqr, REPORT_LQR_Q, REPORT_LQR_R};
/// use qube_plant::lti::LinearPlant;
/// let plant = LinearPlant::upright(&qube_plant::Params::default()).unwrap();
/// let g = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
/// for (k, want) in g.k.iter().zip([-1.1002, 18.5731, -0.3100, 1.4081]) {
///     assert!((k - want).abs() < 1e-4 * want.abs().max(1.0), "K = {}", g.k);
/// }
/// assert!(g.poles.iter().all(|p| p.re < 0.0));
/// ```
pub fn lqr(plant: &LinearPlant, q: &[f64; 4], r: f64) -> Result<Gain<4>, DesignError> {
    let s = care(
        &dm(&plant.a),
        &dm(&plant.b),
        &diag(q)?,
        &DMatrix::from_element(1, 1, r),
    )?;
    Ok(to_gain(&s.k, s.poles))
}

/// Discrete LQR on the ZOH model at `plant.ts`: minimise `sum x^T Qd x + Rd u^2` with the
/// continuous weights sampled as `Qd = Q Ts`, `Rd = R Ts` (so that the discrete gain tends to
/// the continuous one as `Ts -> 0`; the poles are reported in the z-plane).
pub fn dlqr(plant: &LinearPlant, q: &[f64; 4], r: f64) -> Result<Gain<4>, DesignError> {
    let ts = plant.ts;
    let s = dare(
        &dm(&plant.ad),
        &dm(&plant.bd),
        &(diag(q)? * ts),
        &DMatrix::from_element(1, 1, r * ts),
    )?;
    Ok(to_gain(&s.k, s.poles))
}

/// Integral-extended continuous LQR (9.2): weights `diag(q, q_integral)` on `[x; z]`.
pub fn lqr_integral(
    plant: &LinearPlant,
    q: &[f64; 4],
    q_integral: f64,
    r: f64,
) -> Result<Gain<5>, DesignError> {
    let (a5, b5) = plant.integral_extended();
    let q5 = [q[0], q[1], q[2], q[3], q_integral];
    let s = care(&a5, &b5, &diag(&q5)?, &DMatrix::from_element(1, 1, r))?;
    Ok(to_gain(&s.k, s.poles))
}

/// Pole placement for the single voltage input (8.1.1).
///
/// The report's poles (`-30, -20, -3.2 +- 2.4i`) are placed exactly: the eigenvalues of
/// `A - B K` are the wanted ones.
///
/// ```
/// use qube_mpc::lqr::{place_state, report_place_poles};
/// use qube_plant::lti::LinearPlant;
/// let plant = LinearPlant::upright(&qube_plant::Params::default()).unwrap();
/// let wanted = report_place_poles();
/// let g = place_state(&plant, &wanted).unwrap();
/// let got = (plant.a - plant.b * g.k).complex_eigenvalues();
/// for w in wanted {
///     assert!(got.iter().any(|z| (z - w).norm() < 1e-6 * w.norm()), "{w} not in {got}");
/// }
/// ```
pub fn place_state(plant: &LinearPlant, poles: &[C64; 4]) -> Result<Gain<4>, DesignError> {
    let p = place(&dm(&plant.a), &dm(&plant.b), poles)?;
    Ok(to_gain(&p.k, p.poles))
}

/// Integral-extended pole placement (9.1): the four poles plus one for the integrator.
pub fn place_integral(
    plant: &LinearPlant,
    poles: &[C64; 4],
    extra: f64,
) -> Result<Gain<5>, DesignError> {
    let (a5, b5) = plant.integral_extended();
    let mut all = poles.to_vec();
    all.push(C64::new(extra, 0.0));
    let p = place(&a5, &b5, &all)?;
    Ok(to_gain(&p.k, p.poles))
}

/// The report's pole-placement poles `-[30, 20, 3.2 +- 2.4i]` (8.1.1).
pub fn report_place_poles() -> [C64; 4] {
    [
        C64::new(-30.0, 0.0),
        C64::new(-20.0, 0.0),
        C64::new(-3.2, 2.4),
        C64::new(-3.2, -2.4),
    ]
}

/// Row-vector gain of a 4-state design, for the runtime.
pub fn as_row(g: &Gain<4>) -> RowVector4<f64> {
    g.k
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;
    use qube_plant::lti::pole_mismatch;
    use qube_plant::Params;

    fn c(re: f64, im: f64) -> C64 {
        C64::new(re, im)
    }

    fn assert_poles(got: &[C64], want: &[C64], tol: f64) {
        let e = pole_mismatch(got, want);
        assert!(e < tol, "poles {got:?} vs {want:?}: {e:e}");
    }

    /// Issue 15: parameters no validator saw (`Km = 1e300`, a NaN) make the linearisation an
    /// error, not a hang in the eigenvalue or exponential routines.
    #[test]
    fn overflowing_parameters_are_a_numeric_error() {
        for km in [1e300, f64::NAN, f64::INFINITY] {
            let p = Params {
                Km: km,
                ..Params::default()
            };
            assert!(LinearPlant::upright(&p).is_err(), "Km = {km}");
        }
    }

    #[test]
    fn open_loop_poles_match_report() {
        let p = Params::default();
        assert_poles(
            &LinearPlant::upright(&p).unwrap().poles(),
            &[
                c(-15.8255, 0.0),
                c(14.7571, 0.0),
                c(-0.6484, 2.8278),
                c(-0.6484, -2.8278),
            ],
            1e-4,
        );
        assert_poles(
            &LinearPlant::down(&p).unwrap().poles(),
            &[
                c(-0.5981, 15.6308),
                c(-0.5981, -15.6308),
                c(-0.5845, 2.7734),
                c(-0.5845, -2.7734),
            ],
            1e-4,
        );
    }

    #[test]
    fn lqr_reproduces_report_poles_and_gain() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let g = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        assert_poles(
            &g.poles,
            &[
                c(-1.0902, 2.6766),
                c(-1.0902, -2.6766),
                c(-9.0871, 0.0),
                c(-26.8665, 0.0),
            ],
            1e-4,
        );
        let want = [-1.1002, 18.5731, -0.3100, 1.4081];
        for (k, w) in g.k.iter().zip(want) {
            assert!((k - w).abs() < 1e-4 * w.abs().max(1.0), "K {}", g.k);
        }
    }

    #[test]
    fn lqr_gain_is_optimal_against_perturbations() {
        // Independent check: the cost x0^T X x0 of the optimal gain is below that of nearby
        // stabilising gains (cost of a gain from a Lyapunov solve).
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let g = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        let q = diag(&REPORT_LQR_Q).unwrap();
        let cost = |k: &RowVector4<f64>| {
            let acl = dm(&(plant.a - plant.b * k));
            let w = &q + dm(&(k.transpose() * k));
            let x = qube_plant::lti::lyap_continuous(&acl, &w).unwrap();
            x.trace()
        };
        let j0 = cost(&g.k);
        for i in 0..4 {
            for s in [-1.0, 1.0] {
                let mut k = g.k;
                k[i] += s * 1e-3 * g.k[i].abs().max(0.1);
                assert!(cost(&k) > j0, "perturbing K[{i}] lowered the cost");
            }
        }
    }

    #[test]
    fn lqr_agrees_with_newton_kleinman_from_the_placed_gain() {
        // Independent solver: Kleinman's iteration K_{j+1} = R^-1 B^T X_j with
        // (A - B K_j)^T X_j + X_j (A - B K_j) + Q + K_j^T R K_j = 0, started from the
        // pole-placement gain (stabilising), converges to the stabilising CARE solution.
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let q = diag(&REPORT_LQR_Q).unwrap();
        let mut k = place_state(&plant, &report_place_poles()).unwrap().k;
        for _ in 0..30 {
            let acl = dm(&(plant.a - plant.b * k));
            let w = &q + dm(&(k.transpose() * k));
            let x = qube_plant::lti::lyap_continuous(&acl, &w).unwrap();
            let xb = &x * dm(&plant.b);
            k = RowVector4::from_iterator(xb.iter().copied());
        }
        let g = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        assert!((g.k - k).amax() < 1e-9 * g.k.amax(), "{} vs {}", g.k, k);
    }

    #[test]
    fn discrete_lqr_is_close_to_continuous_at_2ms() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let gc = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        let gd = dlqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        assert!(gd.poles.iter().all(|p| p.norm() < 1.0));
        // The z-plane poles map back close to the s-plane ones.
        let back: Vec<C64> = gd.poles.iter().map(|z| z.ln() / plant.ts).collect();
        assert_poles(&back, &gc.poles, 2e-2);
        assert!(
            (gd.k - gc.k).amax() < 0.05 * gc.k.amax(),
            "{} vs {}",
            gd.k,
            gc.k
        );
    }

    #[test]
    fn integral_lqr_reproduces_report_poles() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let g = lqr_integral(&plant, &REPORT_LQR_Q, REPORT_LQR_INTEGRAL_Q, REPORT_LQR_R).unwrap();
        // The three slow poles of 9.2; the two fast ones are not pinned by the report.
        let slow: Vec<C64> = g.poles.iter().copied().filter(|p| p.re > -5.0).collect();
        assert_poles(
            &slow,
            &[c(-1.8962, 3.9480), c(-1.8962, -3.9480), c(-3.4778, 0.0)],
            1e-4,
        );
        assert_eq!(g.poles.len(), 5);
        // The report prints the two fast ones as -9.0871 and -26.8665 (the values of the plain
        // LQR); the extended design gives -9.0823 and -26.8670, within 1e-3.
        let fast: Vec<C64> = g.poles.iter().copied().filter(|p| p.re <= -5.0).collect();
        assert_poles(&fast, &[c(-9.0871, 0.0), c(-26.8665, 0.0)], 1e-3);
        assert!(g.poles.iter().all(|p| p.re < 0.0));
        // Sign convention: z = int(theta_ref - theta), u = -K5 [dx; z]  =>  k_z > 0.
        assert!(g.k[4] > 0.0, "{}", g.k);
    }

    #[test]
    fn pole_placement_places_report_poles() {
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let want = report_place_poles();
        let g = place_state(&plant, &want).unwrap();
        assert_poles(&g.poles, &want, 1e-6);
        let gi = place_integral(&plant, &want, -20.0).unwrap();
        let mut w5 = want.to_vec();
        w5.push(c(-20.0, 0.0));
        // Two poles at -20: a Jordan chain for one input, verified to eps^(1/2) level.
        assert_poles(&gi.poles, &w5, 1e-6);
    }

    #[test]
    fn pole_placement_matches_ackermann_on_the_same_plant() {
        // Independent derivation: Ackermann's formula K = e_n^T Wc^-1 phi(A). Fine here (the
        // 4x4 controllability matrix is only moderately conditioned), and it must agree.
        let plant = LinearPlant::upright(&Params::default()).unwrap();
        let (a, b) = (plant.a, plant.b);
        let wc = Matrix4::from_columns(&[b, a * b, a * a * b, a * a * a * b]);
        let want = report_place_poles();
        // phi(s) = prod (s - p_i), real coefficients.
        let mut coef = vec![c(1.0, 0.0)];
        for p in want {
            let mut next = vec![c(0.0, 0.0); coef.len() + 1];
            for (i, ci) in coef.iter().enumerate() {
                next[i] += ci;
                next[i + 1] -= ci * p;
            }
            coef = next;
        }
        let mut phi = Matrix4::zeros();
        for ci in &coef {
            phi = phi * a + Matrix4::identity() * ci.re;
        }
        let en = RowVector4::new(0.0, 0.0, 0.0, 1.0);
        let k_ack = en * wc.try_inverse().unwrap() * phi;
        let g = place_state(&plant, &want).unwrap();
        assert!(
            (g.k - k_ack).amax() < 1e-8 * k_ack.amax(),
            "{} vs {}",
            g.k,
            k_ack
        );
    }

    #[test]
    fn gains_follow_the_parameters() {
        let mut p = Params::default();
        p.mp *= 1.2;
        let plant = LinearPlant::upright(&p).unwrap();
        let g = lqr(&plant, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        let g0 = lqr(
            &LinearPlant::upright(&Params::default()).unwrap(),
            &REPORT_LQR_Q,
            REPORT_LQR_R,
        )
        .unwrap();
        assert!((g.k - g0.k).amax() > 1e-3);
        assert!(g.poles.iter().all(|p| p.re < 0.0));
    }
}
