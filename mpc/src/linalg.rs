//! Small dense linear-algebra helpers used at design time (never in the per-tick path):
//! eigenvalues, PBH rank tests, Lyapunov equations, pole matching and polynomials.
//!
//! Design-time code works on `DMatrix` so every size (nx = 4 plant, nx = 5 integral-extended,
//! observers as dual problems) goes through the same, tested routines.

use nalgebra::{Complex, DMatrix, DVector};

/// A complex number as used for poles.
pub type C64 = Complex<f64>;

/// Eigenvalues of a real square matrix, sorted by real part then imaginary part (ascending).
///
/// Returns `None` for a non-finite matrix or when the Schur iteration does not converge
/// within its bound (the bounded routine of [`qube_plant::lti::eig`]), instead of hanging.
pub fn eigenvalues(m: &DMatrix<f64>) -> Option<Vec<C64>> {
    let mut ev = qube_plant::lti::eig::eigenvalues(m).ok()?;
    sort_poles(&mut ev);
    Some(ev)
}

/// Sort poles by real part, then by imaginary part, so that printed lists are stable.
pub fn sort_poles(p: &mut [C64]) {
    p.sort_by(|a, b| {
        a.re.partial_cmp(&b.re)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.im.partial_cmp(&b.im).unwrap_or(std::cmp::Ordering::Equal))
    });
}

/// The largest relative mismatch between two pole sets of equal size, pairing each wanted pole
/// with its nearest still-unused actual pole. `|actual - wanted| / max(|wanted|, 1e-12)`.
pub fn pole_mismatch(actual: &[C64], wanted: &[C64]) -> f64 {
    if actual.len() != wanted.len() {
        return f64::INFINITY;
    }
    let mut used = vec![false; actual.len()];
    let mut worst = 0.0_f64;
    for w in wanted {
        let mut best = None;
        let mut best_d = f64::INFINITY;
        for (i, a) in actual.iter().enumerate() {
            if !used[i] {
                let d = (a - w).norm();
                if d < best_d {
                    best_d = d;
                    best = Some(i);
                }
            }
        }
        match best {
            Some(i) => used[i] = true,
            None => return f64::INFINITY,
        }
        worst = worst.max(best_d / w.norm().max(1e-12));
    }
    worst
}

/// The smallest singular value of a complex matrix relative to its largest (a rank test that
/// is scale-free: `0` means rank deficient).
fn relative_min_singular_value(m: &DMatrix<C64>) -> f64 {
    // Bounded; a matrix it cannot decompose (non-finite) counts as rank deficient.
    let Ok(sv) = qube_plant::lti::eig::singular_values(m) else {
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
/// ones); `tol` is the relative singular-value threshold.
pub fn uncontrollable_modes(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    select: impl Fn(C64) -> bool,
    tol: f64,
) -> Vec<C64> {
    let n = a.nrows();
    let Some(ev) = eigenvalues(a) else {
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

/// Characteristic polynomial `det(s I - a)` by the Faddeev-LeVerrier recursion, coefficients
/// highest power first (monic). Exact in exact arithmetic; fine for the 4x4-5x5 matrices here.
pub fn charpoly(a: &DMatrix<f64>) -> Vec<f64> {
    let n = a.nrows();
    let mut coeffs = vec![1.0];
    let eye = DMatrix::<f64>::identity(n, n);
    let mut m = DMatrix::<f64>::zeros(n, n);
    let mut c = 1.0;
    for k in 1..=n {
        m = a * &m + &eye * c;
        c = -(a * &m).trace() / k as f64;
        coeffs.push(c);
    }
    coeffs
}

/// Polynomial product, highest power first.
pub fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

/// Polynomial sum (aligned at the constant term), highest power first.
pub fn poly_add(a: &[f64], b: &[f64]) -> Vec<f64> {
    let n = a.len().max(b.len());
    let mut out = vec![0.0; n];
    for (i, x) in a.iter().rev().enumerate() {
        out[n - 1 - i] += x;
    }
    for (i, x) in b.iter().rev().enumerate() {
        out[n - 1 - i] += x;
    }
    out
}

/// Evaluate a real polynomial (highest power first) at a complex point (Horner).
pub fn poly_eval(p: &[f64], s: C64) -> C64 {
    p.iter().fold(C64::new(0.0, 0.0), |acc, c| acc * s + c)
}

/// Roots of a polynomial (highest power first) as the eigenvalues of its companion matrix.
/// Leading zero coefficients are stripped.
pub fn poly_roots(p: &[f64]) -> Option<Vec<C64>> {
    let first = p.iter().position(|c| *c != 0.0)?;
    let p = &p[first..];
    let n = p.len() - 1;
    if n == 0 {
        return Some(Vec::new());
    }
    let mut comp = DMatrix::<f64>::zeros(n, n);
    for j in 0..n {
        comp[(0, j)] = -p[j + 1] / p[0];
    }
    for i in 1..n {
        comp[(i, i - 1)] = 1.0;
    }
    eigenvalues(&comp)
}

/// Relative residual `||r|| / scale` with a floor on `scale`.
pub fn rel(r: f64, scale: f64) -> f64 {
    r / scale.max(f64::MIN_POSITIVE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charpoly_matches_roots() {
        let a = DMatrix::from_row_slice(3, 3, &[1.0, 2.0, 0.0, 0.0, 3.0, 1.0, 4.0, 0.0, -2.0]);
        let p = charpoly(&a);
        let ev = eigenvalues(&a).unwrap();
        for l in &ev {
            assert!(poly_eval(&p, *l).norm() < 1e-9, "{l}");
        }
        let r = poly_roots(&p).unwrap();
        assert!(pole_mismatch(&r, &ev) < 1e-9);
    }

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

    #[test]
    fn polynomial_helpers() {
        assert_eq!(poly_mul(&[1.0, 2.0], &[1.0, -3.0]), vec![1.0, -1.0, -6.0]);
        assert_eq!(poly_add(&[1.0, 2.0, 3.0], &[1.0, 1.0]), vec![1.0, 3.0, 4.0]);
        assert!(pole_mismatch(&[C64::new(1.0, 0.0)], &[C64::new(1.0, 1e-9)]) < 1e-8);
    }
}
