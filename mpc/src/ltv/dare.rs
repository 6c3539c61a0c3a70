//! Terminal cost of the LTV-MPC: the discrete algebraic Riccati equation at the reference end
//! point, solved by the structure-preserving doubling algorithm (SDA).
//!
//! Private to the MPC until the crate-level DARE/LQR lands; it is small, allocation-free
//! (fixed-size 4x4 blocks) and converges quadratically, so it is cheap enough to rerun when the
//! set-point changes. Why doubling and not the plain fixed-point iteration: on the 2 ms grid the
//! upright model's fast unstable pole is only `exp(14.8 * 0.002) = 1.03` outside the unit circle,
//! so `P <- Q + A'PA - ...` needs thousands of sweeps; doubling needs about 20.

use nalgebra::{Matrix1, Matrix4, RowVector4, Vector4};

/// Why the DARE could not be solved.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DareError {
    #[error("R must be positive (got {0})")]
    NotPositiveR(f64),
    #[error(
        "a doubling step met a singular matrix (is (A, B) stabilisable and (A, Q) detectable?)"
    )]
    Singular,
    #[error("no convergence in {0} doubling steps")]
    NoConvergence(usize),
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
    let eye = Matrix4::identity();
    let mut ak = *a;
    let mut gk = b * b.transpose() / r;
    let mut hk = (q + q.transpose()) * 0.5;
    const MAX: usize = 60;
    for _ in 0..MAX {
        let w = (eye + gk * hk).try_inverse().ok_or(DareError::Singular)?;
        let a_next = ak * w * ak;
        let g_next = gk + ak * w * gk * ak.transpose();
        let h_next = hk + ak.transpose() * hk * w * ak;
        let change = (h_next - hk).amax() / h_next.amax().max(1e-300);
        ak = a_next;
        gk = (g_next + g_next.transpose()) * 0.5;
        hk = (h_next + h_next.transpose()) * 0.5;
        if !hk.iter().all(|v| v.is_finite()) {
            return Err(DareError::Singular);
        }
        if change < 1e-14 {
            let s = Matrix1::new(r) + b.transpose() * hk * b;
            let k = (b.transpose() * hk * a) / s[0];
            return Ok(DareSolution { p: hk, k });
        }
    }
    Err(DareError::NoConvergence(MAX))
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
