//! Terminal cost of the LTV-MPC: the discrete algebraic Riccati equation at the reference end
//! point, in the MPC's fixed-size types.
//!
//! A thin adapter over the crate's [`crate::riccati::dare`] (structured doubling with PBH
//! checks and a residual check), so the algorithm is written once. It runs at construction and
//! when the reference changes, never per tick.

use crate::riccati::{self, RiccatiError};
use nalgebra::{DMatrix, Matrix4, RowVector4, Vector4};

/// Why the DARE could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DareError {
    #[error("R must be positive (got {0})")]
    NotPositiveR(f64),
    #[error(transparent)]
    Riccati(#[from] RiccatiError),
}

/// The stabilising solution `P` of `P = Q + A'PA - A'PB (R + B'PB)^-1 B'PA` and its gain
/// `K = (R + B'PB)^-1 B'PA` (so `u = -K x`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DareSolution {
    pub p: Matrix4<f64>,
    pub k: RowVector4<f64>,
}

/// Solve the DARE for a single-input, four-state system.
pub fn dare(
    a: &Matrix4<f64>,
    b: &Vector4<f64>,
    q: &Matrix4<f64>,
    r: f64,
) -> Result<DareSolution, DareError> {
    if !(r.is_finite() && r > 0.0) {
        return Err(DareError::NotPositiveR(r));
    }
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
}
