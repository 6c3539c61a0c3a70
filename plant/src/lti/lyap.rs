//! Lyapunov equations and the PBH rank test: the design-time checks of a Riccati solution
//! (stabilisability, detectability, the Newton refinement) on dynamic-size matrices, so every
//! size (the 4-state plant, the 5-state integral extension, observers as dual problems) goes
//! through the same routines. Never used in the per-tick path.

use super::eig::singular_values;
use super::poly::eig_by_real_part;
use super::C64;
use nalgebra::{DMatrix, DVector};

/// The smallest singular value of a complex matrix relative to its largest (a rank test that
/// is scale-free: `0` means rank deficient).
fn relative_min_singular_value(m: &DMatrix<C64>) -> f64 {
    // Bounded; a matrix it cannot decompose (non-finite) counts as rank deficient.
    let Ok(sv) = singular_values(m) else {
        return 0.0;
    };
    let max = sv.iter().cloned().fold(0.0_f64, f64::max);
    let min = sv.iter().cloned().fold(f64::INFINITY, f64::min);
    if max == 0.0 {
        0.0
    } else {
        min / max
    }
}

/// PBH test: the eigenvalues `lambda` of `a` for which `[lambda I - a, b]` loses rank, i.e. the
/// modes of `a` that `b` cannot move. `select` picks the eigenvalues to test (e.g. unstable
/// ones); `tol` is the relative singular-value threshold. A matrix whose eigenvalues cannot be
/// computed has no modes to report.
pub fn uncontrollable_modes(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    select: impl Fn(C64) -> bool,
    tol: f64,
) -> Vec<C64> {
    let n = a.nrows();
    let Ok(ev) = eig_by_real_part(a) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for lam in ev.into_iter().filter(|l| select(*l)) {
        let m = b.ncols();
        let mut pbh = DMatrix::<C64>::zeros(n, n + m);
        for i in 0..n {
            for j in 0..n {
                pbh[(i, j)] = C64::new(-a[(i, j)], 0.0);
            }
            pbh[(i, i)] += lam;
            for j in 0..m {
                pbh[(i, n + j)] = C64::new(b[(i, j)], 0.0);
            }
        }
        // Scale-free: compare against the size of the eigenvalue problem itself.
        if relative_min_singular_value(&pbh) < tol {
            out.push(lam);
        }
    }
    out
}

/// Solve the continuous Lyapunov equation `a^T x + x a + q = 0` (Kronecker form; fine for the
/// small sizes of design time). Returns `None` if `a` has eigenvalues `l_i + l_j = 0`.
pub fn lyap_continuous(a: &DMatrix<f64>, q: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = a.nrows();
    let eye = DMatrix::<f64>::identity(n, n);
    // vec(a^T x + x a) = (I kron a^T + a^T kron I) vec(x)
    let at = a.transpose();
    let m = eye.kronecker(&at) + at.kronecker(&eye);
    let rhs = -DVector::from_column_slice(q.as_slice());
    let sol = m.lu().solve(&rhs)?;
    let x = DMatrix::from_column_slice(n, n, sol.as_slice());
    Some((&x + x.transpose()) * 0.5)
}

/// Solve the discrete Lyapunov (Stein) equation `a^T x a - x + q = 0`. Returns `None` if `a`
/// has eigenvalues with `l_i l_j = 1`.
pub fn lyap_discrete(a: &DMatrix<f64>, q: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = a.nrows();
    let at = a.transpose();
    // vec(a^T x a) = (a^T kron a^T) vec(x)
    let m = at.kronecker(&at) - DMatrix::<f64>::identity(n * n, n * n);
    let rhs = -DVector::from_column_slice(q.as_slice());
    let sol = m.lu().solve(&rhs)?;
    let x = DMatrix::from_column_slice(n, n, sol.as_slice());
    Some((&x + x.transpose()) * 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lyapunov_solutions_satisfy_their_equations() {
        let a = DMatrix::from_row_slice(3, 3, &[-1.0, 2.0, 0.0, 0.0, -3.0, 1.0, 0.5, 0.0, -2.0]);
        let q = DMatrix::from_row_slice(3, 3, &[2.0, 0.1, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, 3.0]);
        let x = lyap_continuous(&a, &q).unwrap();
        assert!((a.transpose() * &x + &x * &a + &q).norm() < 1e-12);
        let ad = &a * 0.3;
        let x = lyap_discrete(&ad, &q).unwrap();
        assert!((ad.transpose() * &x * &ad - &x + &q).norm() < 1e-12);
    }

    #[test]
    fn pbh_finds_an_uncontrollable_mode() {
        // Mode 2 is decoupled from the input.
        let a = DMatrix::from_row_slice(2, 2, &[-1.0, 0.0, 0.0, 2.0]);
        let b = DMatrix::from_row_slice(2, 1, &[1.0, 0.0]);
        let m = uncontrollable_modes(&a, &b, |_| true, 1e-10);
        assert_eq!(m.len(), 1);
        assert!((m[0].re - 2.0).abs() < 1e-12);
    }
}
