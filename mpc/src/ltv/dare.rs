//! Terminal cost of the LTV-MPC: the discrete algebraic Riccati equation at the reference end
//! point, in the MPC's fixed-size types.
//!
//! Two entry points:
//! - [`dare`]: a thin adapter over the crate's [`crate::riccati::dare`] (structured doubling
//!   with PBH checks, Hewer refinement and a residual check). It allocates (dynamic-size
//!   matrices) and runs at construction, where its PBH diagnostics name an unstabilisable or
//!   undetectable mode.
//! - [`dare_fixed`]: the same structured doubling on `Matrix4`/`Vector4` only, no heap. It runs
//!   when the reference changes on the real-time path ([`crate::ltv::LtvMpc::set_reference`]),
//!   where a tick must not allocate. It has no PBH pre-check; instead it accepts a result only
//!   when the doubling converged, the relative residual is below `1e-9` and every closed-loop
//!   pole is strictly inside the unit circle (the same acceptance test as `riccati::dare`), so
//!   an unstabilisable pair is still an error, never a wrong gain.

use crate::riccati::{self, RiccatiError};
use nalgebra::{DMatrix, Matrix4, RowVector4, Vector4};

/// Why the DARE could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DareError {
    /// `R` is not positive.
    #[error("R must be positive (got {0})")]
    NotPositiveR(f64),
    /// The underlying Riccati solver failed.
    #[error(transparent)]
    Riccati(#[from] RiccatiError),
    /// The allocation-free solver ([`dare_fixed`]) did not reach an acceptable solution.
    #[error("no stabilising solution: {0}")]
    NoStabilisingSolution(&'static str),
}

/// The stabilising solution `P` of `P = Q + A'PA - A'PB (R + B'PB)^-1 B'PA` and its gain
/// `K = (R + B'PB)^-1 B'PA` (so `u = -K x`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DareSolution {
    /// The stabilising solution `P` (the terminal cost-to-go).
    pub p: Matrix4<f64>,
    /// The gain `K` (`u = -K x`).
    pub k: RowVector4<f64>,
}

/// The input weight both entry points need: finite and positive.
fn positive_r(r: f64) -> Result<(), DareError> {
    if !(r.is_finite() && r > 0.0) {
        return Err(DareError::NotPositiveR(r));
    }
    Ok(())
}

/// Solve the DARE for a single-input, four-state system.
pub fn dare(
    a: &Matrix4<f64>,
    b: &Vector4<f64>,
    q: &Matrix4<f64>,
    r: f64,
) -> Result<DareSolution, DareError> {
    positive_r(r)?;
    let sol = riccati::dare(
        &DMatrix::from_column_slice(4, 4, a.as_slice()),
        &DMatrix::from_column_slice(4, 1, b.as_slice()),
        &DMatrix::from_column_slice(4, 4, q.as_slice()),
        &DMatrix::from_element(1, 1, r),
    )?;
    Ok(DareSolution {
        p: Matrix4::from_column_slice(sol.x.as_slice()),
        k: RowVector4::from_column_slice(sol.k.as_slice()),
    })
}

/// Relative residual accepted by [`dare_fixed`] (as in `riccati::dare`).
const RESIDUAL_TOL: f64 = 1e-9;
/// Bound on the closed-loop Schur iterations (the same as the plant's bounded eigenvalues).
const SCHUR_MAX_ITERATIONS: usize = qube_plant::lti::eig::MAX_ITERATIONS;

/// Relative residual of the DARE at `p` (Frobenius norms, scaled by the sizes of its terms).
fn residual(a: &Matrix4<f64>, b: &Vector4<f64>, q: &Matrix4<f64>, r: f64, p: &Matrix4<f64>) -> f64 {
    let atpa = a.transpose() * p * a;
    let btpa = b.transpose() * p * a;
    let s = r + (b.transpose() * p * b)[0];
    let corr = btpa.transpose() * btpa / s;
    let res = atpa - p - corr + q;
    let scale = atpa.norm() + p.norm() + corr.norm() + q.norm();
    res.norm() / scale.max(f64::MIN_POSITIVE)
}

#[inline]
fn sym(m: &Matrix4<f64>) -> Matrix4<f64> {
    (m + m.transpose()) * 0.5
}

/// Solve the DARE for a single-input, four-state system without touching the heap: the same
/// [`doubling`](crate::riccati::doubling) as [`crate::riccati::dare`], on fixed-size matrices.
/// Accepted only with a relative residual below `1e-9` and a strictly stable closed loop.
pub fn dare_fixed(
    a: &Matrix4<f64>,
    b: &Vector4<f64>,
    q: &Matrix4<f64>,
    r: f64,
) -> Result<DareSolution, DareError> {
    positive_r(r)?;
    if !(a
        .iter()
        .chain(b.iter())
        .chain(q.iter())
        .all(|v| v.is_finite()))
    {
        return Err(DareError::NoStabilisingSolution("data not finite"));
    }
    let q = sym(q);
    let p = crate::riccati::doubling(*a, b * b.transpose() / r, q)
        .map_err(DareError::NoStabilisingSolution)?;
    if residual(a, b, &q, r, &p) > RESIDUAL_TOL {
        return Err(DareError::NoStabilisingSolution("residual too large"));
    }
    let s = r + (b.transpose() * p * b)[0];
    let k = (b.transpose() * p * a) / s;
    // Fixed-size Schur with an iteration bound: bounded and heap-free (the loop retunes the
    // MPC's terminal cost through this at run time).
    let poles = nalgebra::linalg::Schur::try_new(a - b * k, f64::EPSILON, SCHUR_MAX_ITERATIONS)
        .ok_or(DareError::NoStabilisingSolution("closed-loop eigenvalues"))?
        .complex_eigenvalues();
    if !poles.iter().all(|l| l.norm() < 1.0) {
        return Err(DareError::NoStabilisingSolution(
            "closed-loop pole outside the unit circle",
        ));
    }
    Ok(DareSolution { p, k })
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_plant::integrate::steps_sens;
    use qube_plant::{Method, Model, Params};

    fn upright(ts: f64) -> (Matrix4<f64>, Vector4<f64>) {
        let m = Model::new(&Params::default());
        let s = steps_sens(
            &m,
            Method::Rk4,
            &Vector4::new(0.0, std::f64::consts::PI, 0.0, 0.0),
            0.0,
            ts,
            1,
        );
        (s.a, s.b)
    }

    #[test]
    fn solves_the_riccati_equation_and_stabilises() {
        let (a, b) = upright(2e-3);
        let q = Matrix4::from_diagonal(&Vector4::new(1.0 / 45.0, 0.5, 0.01, 1.0 / 3.0)) * 2e-3;
        let r = 2e-3;
        let sol = dare(&a, &b, &q, r).unwrap();
        let p = sol.p;
        let s = r + (b.transpose() * p * b)[0];
        let res =
            q + a.transpose() * p * a - a.transpose() * p * b * (b.transpose() * p * a) / s - p;
        assert!(res.amax() < 1e-9 * p.amax(), "residual {res}");
        let acl = a - b * sol.k;
        let eig = acl.complex_eigenvalues();
        assert!(eig.iter().all(|l| l.norm() < 1.0), "{eig}");
        assert!(p.symmetric_eigenvalues().iter().all(|&l| l > 0.0));
    }

    /// With cost `Q ts`, `R ts` on a fine grid the discrete LQR tends to the continuous one,
    /// whose gain the report prints: K = [-1.1002, 18.5731, -0.3100, 1.4081] (the repository's
    /// sign convention: alpha = pi upright, u = -K (x - x_ref)).
    #[test]
    fn fine_grid_gain_approaches_the_reports_care_gain() {
        let ts = 1e-4;
        let (a, b) = upright(ts);
        let q = Matrix4::from_diagonal(&Vector4::new(1.0 / 45.0, 0.5, 0.01, 1.0 / 3.0)) * ts;
        let sol = dare(&a, &b, &q, ts).unwrap();
        let want = [-1.1002, 18.5731, -0.3100, 1.4081];
        for (k, w) in sol.k.iter().zip(want) {
            assert!((k - w).abs() < 0.01 * w.abs() + 2e-3, "K = {}", sol.k);
        }
    }

    #[test]
    fn rejects_bad_r() {
        let (a, b) = upright(2e-3);
        assert_eq!(
            dare(&a, &b, &Matrix4::identity(), 0.0),
            Err(DareError::NotPositiveR(0.0))
        );
    }

    /// The allocation-free doubling agrees with the crate's DARE (PBH checks, Hewer
    /// refinement) on the upright model, on the 2 ms grid and on a coarse grid.
    #[test]
    fn fixed_size_dare_matches_the_dynamic_one() {
        for (ts, w) in [
            (2e-3, [10.0, 40.0, 0.05, 0.5]),
            (1e-2, [1.0 / 45.0, 0.5, 0.01, 1.0 / 3.0]),
        ] {
            let (a, b) = upright(ts);
            let q = Matrix4::from_diagonal(&Vector4::from(w)) * ts;
            let want = dare(&a, &b, &q, ts).unwrap();
            let got = dare_fixed(&a, &b, &q, ts).unwrap();
            assert!(
                (got.p - want.p).amax() <= 1e-9 * want.p.amax(),
                "P {} vs {}",
                got.p,
                want.p
            );
            assert!(
                (got.k - want.k).amax() <= 1e-9 * want.k.amax(),
                "K {}",
                got.k
            );
        }
    }

    /// An unstable mode the input cannot reach has no stabilising solution: an error, not a
    /// gain (the doubling still converges on the stable part, so it is the pole check that
    /// catches it).
    #[test]
    fn fixed_size_dare_rejects_an_unstabilisable_pair() {
        let a = Matrix4::from_diagonal(&Vector4::new(0.5, 0.9, 1.2, 0.3));
        let b = Vector4::new(1.0, 1.0, 0.0, 1.0);
        let q = Matrix4::identity();
        assert!(matches!(
            dare_fixed(&a, &b, &q, 1.0),
            Err(DareError::NoStabilisingSolution(_))
        ));
        assert!(dare(&a, &b, &q, 1.0).is_err());
        assert_eq!(
            dare_fixed(&a, &b, &q, -1.0),
            Err(DareError::NotPositiveR(-1.0))
        );
    }
}
