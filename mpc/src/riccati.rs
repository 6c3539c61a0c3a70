//! Algebraic Riccati equations: continuous (CARE) and discrete (DARE).
//!
//! CARE `A^T X + X A - X B R^-1 B^T X + Q = 0` is solved with the matrix sign function of the
//! Hamiltonian `[[A, -G], [-Q, -A^T]]` (`G = B R^-1 B^T`, Newton iteration with determinant
//! scaling), whose stable invariant subspace `[I; X]` is the kernel of `sign(H) + I`; the
//! result is refined by Newton-Kleinman steps (one Lyapunov solve each).
//!
//! DARE `A^T X A - X - A^T X B (R + B^T X B)^-1 B^T X A + Q = 0` is solved with the structured
//! doubling algorithm (SDA), quadratically convergent to the stabilising solution, refined by
//! Hewer steps.
//!
//! Both first run PBH tests so that an unstabilisable pair, or a mode on the stability
//! boundary that the state weight does not see, is reported as such; both then check the
//! result: a relative residual below `1e-9` and a stable closed loop. Anything else is an
//! error, never a silently wrong gain.

use nalgebra::allocator::Allocator;
use nalgebra::{DMatrix, DefaultAllocator, DimMin, OMatrix};
use qube_plant::lti::{
    eig_by_real_part, lyap_continuous, lyap_discrete, uncontrollable_modes, C64,
};

/// Why a Riccati equation has no (computable) stabilising solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RiccatiError {
    /// The matrices' sizes do not agree.
    #[error("matrix dimensions do not agree: {0}")]
    Dimensions(String),
    /// `R` is not positive definite.
    #[error("R is not positive definite")]
    RNotPositiveDefinite,
    /// `Q` is not symmetric positive semidefinite.
    #[error("Q is not symmetric positive semidefinite")]
    QNotPsd,
    /// A mode cannot be moved by the input.
    #[error("the pair (A, B) is not stabilisable: mode {re:.6} {im:+.6}i cannot be moved")]
    Unstabilisable {
        /// Real part of the mode's eigenvalue.
        re: f64,
        /// Imaginary part of the mode's eigenvalue.
        im: f64,
    },
    /// A mode on the stability boundary is not seen by `Q`.
    #[error("mode {re:.6} {im:+.6}i on the stability boundary is not seen by Q (undetectable)")]
    Undetectable {
        /// Real part of the mode's eigenvalue.
        re: f64,
        /// Imaginary part of the mode's eigenvalue.
        im: f64,
    },
    /// The iteration found no stabilising solution (the message says why).
    #[error("no stabilising solution: {0}")]
    NoStabilisingSolution(String),
}

/// A solved Riccati equation.
#[derive(Debug, Clone)]
pub struct RiccatiSolution {
    /// The stabilising solution `X` (symmetric).
    pub x: DMatrix<f64>,
    /// The optimal gain `K` (`u = -K x`): `R^-1 B^T X` (CARE) or `(R + B^T X B)^-1 B^T X A` (DARE).
    pub k: DMatrix<f64>,
    /// Closed-loop eigenvalues of `A - B K`.
    pub poles: Vec<C64>,
    /// Relative residual of the equation at `X`.
    pub residual: f64,
}

const PBH_TOL: f64 = 1e-9;
const RESIDUAL_TOL: f64 = 1e-9;

/// The checks both solvers start with (sizes, finite entries, the weights): `R^-1` and the
/// symmetric part of `Q`.
fn checked_inputs(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(DMatrix<f64>, DMatrix<f64>), RiccatiError> {
    check_dims(a, b, q, r)?;
    let rinv = check_weights(q, r)?;
    Ok((rinv, sym(q)))
}

fn check_dims(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), RiccatiError> {
    let n = a.nrows();
    let m = b.ncols();
    if !a.is_square() || b.nrows() != n || q.shape() != (n, n) || r.shape() != (m, m) {
        return Err(RiccatiError::Dimensions(format!(
            "A {:?}, B {:?}, Q {:?}, R {:?}",
            a.shape(),
            b.shape(),
            q.shape(),
            r.shape()
        )));
    }
    if a.iter()
        .chain(b.iter())
        .chain(q.iter())
        .chain(r.iter())
        .any(|v| !v.is_finite())
    {
        return Err(RiccatiError::Dimensions("non-finite entry".into()));
    }
    Ok(())
}

fn sym(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

fn check_weights(q: &DMatrix<f64>, r: &DMatrix<f64>) -> Result<DMatrix<f64>, RiccatiError> {
    let scale_q = q.amax().max(1.0);
    if (q - q.transpose()).amax() > 1e-12 * scale_q {
        return Err(RiccatiError::QNotPsd);
    }
    let qe = qube_plant::lti::eig::symmetric_eigenvalues(&sym(q))
        .map_err(|e| RiccatiError::NoStabilisingSolution(e.to_string()))?;
    if qe.iter().any(|v| *v < -1e-12 * scale_q) {
        return Err(RiccatiError::QNotPsd);
    }
    if (r - r.transpose()).amax() > 1e-12 * r.amax().max(1.0) {
        return Err(RiccatiError::RNotPositiveDefinite);
    }
    sym(r)
        .cholesky()
        .ok_or(RiccatiError::RNotPositiveDefinite)?;
    sym(r)
        .try_inverse()
        .ok_or(RiccatiError::RNotPositiveDefinite)
}

/// PBH checks shared by both equations. `unstable` selects modes that must be controllable;
/// `boundary` selects modes that must be seen by `Q`.
fn pbh_checks(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    unstable: impl Fn(C64) -> bool,
    boundary: impl Fn(C64) -> bool,
) -> Result<(), RiccatiError> {
    if let Some(l) = uncontrollable_modes(a, b, unstable, PBH_TOL).first() {
        return Err(RiccatiError::Unstabilisable { re: l.re, im: l.im });
    }
    // Observability of (Q, A) on the boundary is the dual PBH test on (A^T, Q^T).
    if let Some(l) = uncontrollable_modes(&a.transpose(), q, boundary, PBH_TOL).first() {
        return Err(RiccatiError::Undetectable { re: l.re, im: l.im });
    }
    Ok(())
}

fn care_residual(a: &DMatrix<f64>, g: &DMatrix<f64>, q: &DMatrix<f64>, x: &DMatrix<f64>) -> f64 {
    let atx = a.transpose() * x;
    let xgx = x * g * x;
    let res = &atx + atx.transpose() - &xgx + q;
    let scale = 2.0 * atx.norm() + xgx.norm() + q.norm();
    res.norm() / scale.max(f64::MIN_POSITIVE)
}

/// Matrix sign function by the scaled Newton iteration `Z <- (c Z + (c Z)^-1) / 2`.
fn matrix_sign(h: &DMatrix<f64>) -> Result<DMatrix<f64>, RiccatiError> {
    let n = h.nrows();
    let mut z = h.clone();
    for it in 0..100 {
        let lu = z.clone().lu();
        let det = lu.determinant();
        let zi = lu.try_inverse().ok_or_else(|| {
            RiccatiError::NoStabilisingSolution(
                "Hamiltonian has eigenvalues on the imaginary axis".into(),
            )
        })?;
        // Determinant scaling while far from convergence; plain Newton near the end.
        let c = if it < 20 && det.is_finite() && det != 0.0 {
            det.abs().powf(-1.0 / n as f64)
        } else {
            1.0
        };
        let next = (&z * c + zi / c) * 0.5;
        let change = (&next - &z).norm() / next.norm().max(1.0);
        z = next;
        if !z.iter().all(|v| v.is_finite()) {
            break;
        }
        if change < 1e-13 {
            return Ok(z);
        }
    }
    Err(RiccatiError::NoStabilisingSolution(
        "sign-function iteration did not converge (eigenvalues near the imaginary axis)".into(),
    ))
}

/// Solve the CARE `A^T X + X A - X B R^-1 B^T X + Q = 0` for its stabilising solution.
pub fn care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<RiccatiSolution, RiccatiError> {
    let (rinv, q) = checked_inputs(a, b, q, r)?;
    pbh_checks(a, b, &q, |l| l.re >= -1e-10, |l| l.re.abs() <= 1e-10)?;
    let n = a.nrows();
    let g = sym(&(b * &rinv * b.transpose()));
    let mut h = DMatrix::<f64>::zeros(2 * n, 2 * n);
    h.view_mut((0, 0), (n, n)).copy_from(a);
    h.view_mut((0, n), (n, n)).copy_from(&(-&g));
    h.view_mut((n, 0), (n, n)).copy_from(&(-&q));
    h.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));
    let w = matrix_sign(&h)?;
    // (W + I) [I; X] = 0  =>  [W12; W22 + I] X = -[W11 + I; W21]
    let eye = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::<f64>::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&w.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(w.view((n, n), (n, n)) + &eye));
    let mut rhs = DMatrix::<f64>::zeros(2 * n, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(w.view((0, 0), (n, n)) + &eye)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-w.view((n, 0), (n, n))));
    let x0 = nalgebra::SVD::try_new(
        lhs,
        true,
        true,
        f64::EPSILON,
        qube_plant::lti::eig::MAX_ITERATIONS,
    )
    .ok_or_else(|| RiccatiError::NoStabilisingSolution("SVD did not converge".into()))?
    .solve(&rhs, 1e-14)
    .map_err(|e| RiccatiError::NoStabilisingSolution(e.to_string()))?;
    let mut x = sym(&x0);
    // Newton-Kleinman refinement: (A - G X)^T X+ + X+ (A - G X) + Q + X G X = 0.
    for _ in 0..4 {
        let acl = a - &g * &x;
        let rhs = &q + &x * &g * &x;
        match lyap_continuous(&acl, &rhs) {
            Some(xn) if xn.iter().all(|v| v.is_finite()) => {
                let better = care_residual(a, &g, &q, &xn) <= care_residual(a, &g, &q, &x);
                if better {
                    x = xn;
                } else {
                    break;
                }
            }
            _ => break,
        }
    }
    let residual = care_residual(a, &g, &q, &x);
    let k = &rinv * b.transpose() * &x;
    let acl = a - b * &k;
    let poles = eig_by_real_part(&acl)
        .ok()
        .ok_or_else(|| RiccatiError::NoStabilisingSolution("eigenvalues".into()))?;
    if residual > RESIDUAL_TOL {
        return Err(RiccatiError::NoStabilisingSolution(format!(
            "residual {residual:.3e}"
        )));
    }
    if let Some(p) = poles.iter().find(|p| p.re >= 0.0) {
        return Err(RiccatiError::NoStabilisingSolution(format!(
            "closed-loop pole {:.6} {:+.6}i not stable",
            p.re, p.im
        )));
    }
    Ok(RiccatiSolution {
        x,
        k,
        poles,
        residual,
    })
}

fn dare_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    x: &DMatrix<f64>,
) -> f64 {
    let atxa = a.transpose() * x * a;
    let btxa = b.transpose() * x * a;
    let s = r + b.transpose() * x * b;
    let Some(si) = s.try_inverse() else {
        return f64::INFINITY;
    };
    let corr = btxa.transpose() * si * &btxa;
    let res = &atxa - x - &corr + q;
    let scale = atxa.norm() + x.norm() + corr.norm() + q.norm();
    res.norm() / scale.max(f64::MIN_POSITIVE)
}

/// The structured doubling algorithm for the DARE, written once for every size: `DMatrix`
/// at design time, `Matrix4` in the MPC's loop (no heap). From `A_0 = A`, `G_0 = B R^-1 B'`,
/// `H_0 = Q`: `W = I + G_k H_k`, `A_{k+1} = A_k W^-1 A_k`, `G_{k+1} = G_k + A_k W^-1 G_k A_k'`,
/// `H_{k+1} = H_k + A_k' H_k W^-1 A_k`; `H_k` converges quadratically to the stabilising
/// solution when one exists. The callers check the residual and the closed loop.
pub fn doubling<D>(
    a: OMatrix<f64, D, D>,
    g: OMatrix<f64, D, D>,
    h: OMatrix<f64, D, D>,
) -> Result<OMatrix<f64, D, D>, &'static str>
where
    D: DimMin<D, Output = D>,
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    let symg = |m: OMatrix<f64, D, D>| (&m + m.transpose()) * 0.5;
    let (nr, _) = a.shape_generic();
    let eye = OMatrix::<f64, D, D>::identity_generic(nr, nr);
    let (mut ak, mut gk, mut hk) = (a, g, h);
    for _ in 0..200 {
        let lu = (&eye + &gk * &hk).lu();
        let (Some(wa), Some(wg)) = (lu.solve(&ak), lu.solve(&gk)) else {
            return Err("I + G H singular in doubling");
        };
        let g_next = symg(&gk + &ak * &wg * ak.transpose());
        let h_next = symg(&hk + ak.transpose() * &hk * &wa);
        let change = (&h_next - &hk).norm() / h_next.norm().max(1e-300);
        ak = &ak * &wa;
        gk = g_next;
        hk = h_next;
        if !hk.iter().all(|v| v.is_finite()) {
            break;
        }
        if change < 1e-14 || ak.norm() < 1e-300 {
            return Ok(hk);
        }
    }
    Err("doubling did not converge")
}

/// Solve the DARE `A^T X A - X - A^T X B (R + B^T X B)^-1 B^T X A + Q = 0` for its
/// stabilising solution.
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<RiccatiSolution, RiccatiError> {
    let (rinv, q) = checked_inputs(a, b, q, r)?;
    let r = sym(r);
    pbh_checks(
        a,
        b,
        &q,
        |l| l.norm() >= 1.0 - 1e-10,
        |l| (l.norm() - 1.0).abs() <= 1e-10,
    )?;
    let mut x = doubling(a.clone(), sym(&(b * &rinv * b.transpose())), q.clone())
        .map_err(|m| RiccatiError::NoStabilisingSolution(m.into()))?;
    // Hewer refinement: X+ solves (A - B K)^T X+ (A - B K) - X+ + Q + K^T R K = 0.
    for _ in 0..3 {
        let s = &r + b.transpose() * &x * b;
        let Some(si) = s.try_inverse() else { break };
        let k = si * b.transpose() * &x * a;
        let acl = a - b * &k;
        let rhs = &q + k.transpose() * &r * &k;
        match lyap_discrete(&acl, &rhs) {
            Some(xn) if dare_residual(a, b, &q, &r, &xn) <= dare_residual(a, b, &q, &r, &x) => {
                x = xn
            }
            _ => break,
        }
    }
    let residual = dare_residual(a, b, &q, &r, &x);
    let s = &r + b.transpose() * &x * b;
    let si = s
        .try_inverse()
        .ok_or_else(|| RiccatiError::NoStabilisingSolution("R + B^T X B singular".into()))?;
    let k = si * b.transpose() * &x * a;
    let poles = eig_by_real_part(&(a - b * &k))
        .ok()
        .ok_or_else(|| RiccatiError::NoStabilisingSolution("eigenvalues".into()))?;
    if residual > RESIDUAL_TOL {
        return Err(RiccatiError::NoStabilisingSolution(format!(
            "residual {residual:.3e}"
        )));
    }
    if let Some(p) = poles.iter().find(|p| p.norm() >= 1.0) {
        return Err(RiccatiError::NoStabilisingSolution(format!(
            "closed-loop pole {:.6} {:+.6}i outside the unit circle",
            p.re, p.im
        )));
    }
    Ok(RiccatiSolution {
        x,
        k,
        poles,
        residual,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(r: usize, c: usize, v: &[f64]) -> DMatrix<f64> {
        DMatrix::from_row_slice(r, c, v)
    }

    /// Issue 15: weights and models near the overflow threshold (a design file's 1.7e308,
    /// a parameter of 1e300) end in a typed error, never a hang or a panic; non-finite ones
    /// are refused up front.
    #[test]
    fn overflowing_and_non_finite_data_are_errors() {
        let a = m(2, 2, &[0.0, 1.0, 2.0, -0.5]);
        let b = m(2, 1, &[0.0, 1.0]);
        let eye = DMatrix::<f64>::identity(2, 2);
        let r = m(1, 1, &[1.0]);
        for big in [1e150, 1e300, 1.7e308] {
            let q = &eye * big;
            let _ = care(&a, &b, &q, &r);
            let _ = dare(&a, &b, &q, &r);
            let _ = care(&(&a * big), &b, &eye, &r);
            let _ = dare(&(&a * big), &b, &eye, &r);
            let _ = care(&a, &b, &eye, &m(1, 1, &[1.0 / big]));
        }
        for bad in [f64::NAN, f64::INFINITY] {
            let q = m(2, 2, &[bad, 0.0, 0.0, 1.0]);
            assert!(care(&a, &b, &q, &r).is_err());
            assert!(dare(&a, &b, &q, &r).is_err());
        }
    }

    /// `care` or `dare`.
    type Solver = fn(
        &DMatrix<f64>,
        &DMatrix<f64>,
        &DMatrix<f64>,
        &DMatrix<f64>,
    ) -> Result<RiccatiSolution, RiccatiError>;

    /// `solve` on scalar `(a, b, q, r)` against the closed-form positive root `x`, to `tol`
    /// relative.
    fn scalar_closed_form(
        solve: Solver,
        cases: [(f64, f64, f64, f64); 3],
        x: fn(f64, f64, f64, f64) -> f64,
        tol: f64,
    ) {
        for (a, b, q, r) in cases {
            let s = solve(
                &m(1, 1, &[a]),
                &m(1, 1, &[b]),
                &m(1, 1, &[q]),
                &m(1, 1, &[r]),
            )
            .unwrap();
            let x = x(a, b, q, r);
            assert!(
                (s.x[0] - x).abs() < tol * x.abs().max(1.0),
                "{} vs {x}",
                s.x[0]
            );
        }
    }

    #[test]
    fn scalar_care_closed_form() {
        // 2 a x - b^2 x^2 / r + q = 0  =>  x = r (a + sqrt(a^2 + b^2 q / r)) / b^2
        scalar_closed_form(
            care,
            [
                (1.0, 1.0, 1.0, 1.0),
                (-2.0, 0.5, 3.0, 0.2),
                (14.7, 3.0, 1e-3, 10.0),
            ],
            |a, b, q, r| r * (a + (a * a + b * b * q / r).sqrt()) / (b * b),
            1e-10,
        );
    }

    #[test]
    fn double_integrator_care_closed_form() {
        // A = [[0,1],[0,0]], B = [0;1], Q = I, R = 1: X = [[sqrt3, 1], [1, sqrt3]], K = [1, sqrt3].
        let s = care(
            &m(2, 2, &[0.0, 1.0, 0.0, 0.0]),
            &m(2, 1, &[0.0, 1.0]),
            &DMatrix::identity(2, 2),
            &m(1, 1, &[1.0]),
        )
        .unwrap();
        let r3 = 3f64.sqrt();
        assert!((&s.x - m(2, 2, &[r3, 1.0, 1.0, r3])).amax() < 1e-12);
        assert!((&s.k - m(1, 2, &[1.0, r3])).amax() < 1e-12);
        assert!(s.residual < 1e-14);
    }

    #[test]
    fn scalar_dare_closed_form() {
        // b^2 x^2 + (r(1 - a^2) - q b^2) x - q r = 0 (positive root).
        scalar_closed_form(
            dare,
            [
                (1.2, 1.0, 1.0, 1.0),
                (0.5, 0.3, 2.0, 0.1),
                (1.03, 0.006, 1e-2, 1.0),
            ],
            |a, b, q, r| {
                let (qa, qb, qc) = (b * b, r * (1.0 - a * a) - q * b * b, -q * r);
                (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa)
            },
            1e-9,
        );
    }

    #[test]
    fn dare_of_discretised_double_integrator_converges_to_care_as_ts_shrinks() {
        let a = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = m(2, 1, &[0.0, 1.0]);
        let c = care(&a, &b, &DMatrix::identity(2, 2), &m(1, 1, &[1.0])).unwrap();
        let ts = 1e-3;
        let ad = m(2, 2, &[1.0, ts, 0.0, 1.0]);
        let bd = m(2, 1, &[ts * ts / 2.0, ts]);
        let d = dare(&ad, &bd, &(DMatrix::identity(2, 2) * ts), &m(1, 1, &[ts])).unwrap();
        assert!(d.residual < 1e-9);
        assert!((&d.k - &c.k).amax() < 5e-3, "{} vs {}", d.k, c.k);
    }

    #[test]
    fn random_systems_have_small_residuals() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for n in [2usize, 4, 5, 7] {
            let a = DMatrix::from_fn(n, n, |_, _| rng.random_range(-2.0..2.0));
            let b = DMatrix::from_fn(n, 2, |_, _| rng.random_range(-1.0..1.0));
            let cq = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
            let q = cq.transpose() * &cq;
            let r = DMatrix::identity(2, 2);
            let s = care(&a, &b, &q, &r).unwrap();
            assert!(s.residual < 1e-11, "care n={n}: {}", s.residual);
            let d = dare(&(&a * 0.5), &b, &q, &r).unwrap();
            assert!(d.residual < 1e-11, "dare n={n}: {}", d.residual);
        }
    }

    #[test]
    fn uncontrollable_unstable_mode_is_an_error() {
        let a = m(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        let b = m(2, 1, &[0.0, 1.0]);
        let ad = m(2, 2, &[1.5, 0.0, 0.0, 0.5]);
        let (c, d) = care_and_dare_errors(&a, &ad, &b, &DMatrix::identity(2, 2));
        assert!(matches!(c, RiccatiError::Unstabilisable { .. }), "{c:?}");
        assert!(matches!(d, RiccatiError::Unstabilisable { .. }), "{d:?}");
    }

    /// The errors of the CARE on `a` and the DARE on `ad`, with input `b`, weight `q` and
    /// `R = 1` (both must fail).
    fn care_and_dare_errors(
        a: &DMatrix<f64>,
        ad: &DMatrix<f64>,
        b: &DMatrix<f64>,
        q: &DMatrix<f64>,
    ) -> (RiccatiError, RiccatiError) {
        let r = m(1, 1, &[1.0]);
        (
            care(a, b, q, &r).unwrap_err(),
            dare(ad, b, q, &r).unwrap_err(),
        )
    }

    #[test]
    fn undetectable_boundary_mode_is_an_error() {
        // Double integrator with no weight on position: the mode at 0 is not seen.
        let a = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = m(2, 1, &[0.0, 1.0]);
        let q = m(2, 2, &[0.0, 0.0, 0.0, 1.0]);
        let ad = m(2, 2, &[1.0, 0.1, 0.0, 1.0]);
        let (c, d) = care_and_dare_errors(&a, &ad, &b, &q);
        assert!(matches!(c, RiccatiError::Undetectable { .. }), "{c:?}");
        assert!(matches!(d, RiccatiError::Undetectable { .. }), "{d:?}");
    }

    #[test]
    fn bad_weights_are_errors() {
        let a = m(1, 1, &[1.0]);
        let b = m(1, 1, &[1.0]);
        assert_eq!(
            care(&a, &b, &m(1, 1, &[-1.0]), &m(1, 1, &[1.0])).unwrap_err(),
            RiccatiError::QNotPsd
        );
        assert_eq!(
            care(&a, &b, &m(1, 1, &[1.0]), &m(1, 1, &[0.0])).unwrap_err(),
            RiccatiError::RNotPositiveDefinite
        );
    }
}
