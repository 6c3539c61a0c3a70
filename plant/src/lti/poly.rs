//! Real polynomials (descending coefficients) and the deterministic handling of roots
//! (sorting, snapping near-zero roots, eigenvalues of a dynamic matrix, matching two pole
//! sets).
//!
//! Two orders of a root list, each for its readers: [`sort_roots`] (modulus descending, the
//! order the report prints poles and zeros of the analysis in) and [`sort_by_real_part`]
//! (real part ascending, the order of the design's closed-loop pole lists).

use super::eig::{eigenvalues, NumericError};
use super::{C64, ROOT_SNAP};
use nalgebra::DMatrix;

/// Sort roots deterministically: modulus descending, then imaginary part descending, then
/// real part descending.
pub fn sort_roots(v: &mut [C64]) {
    v.sort_by(|a, b| {
        b.norm()
            .total_cmp(&a.norm())
            .then(b.im.total_cmp(&a.im))
            .then(b.re.total_cmp(&a.re))
    });
}

/// Sort poles by real part, then by imaginary part (ascending), so that printed design lists
/// are stable.
pub fn sort_by_real_part(p: &mut [C64]) {
    p.sort_by(|a, b| {
        a.re.partial_cmp(&b.re)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.im.partial_cmp(&b.im).unwrap_or(std::cmp::Ordering::Equal))
    });
}

/// Eigenvalues of a real square matrix in [`sort_by_real_part`] order (bounded: a non-finite
/// matrix or a Schur iteration that does not converge is an error, never a hang).
pub fn eig_by_real_part(m: &DMatrix<f64>) -> Result<Vec<C64>, NumericError> {
    let mut ev = eigenvalues(m)?;
    sort_by_real_part(&mut ev);
    Ok(ev)
}

/// The largest relative mismatch between two pole sets of equal size, pairing each wanted pole
/// with its nearest still-unused actual pole: `|actual - wanted| / max(|wanted|, 1e-12)`
/// (infinite for sets of different sizes).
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

/// Replace roots within `ROOT_SNAP * max(1, scale)` of the origin by exact zeros.
pub(crate) fn snap_roots(v: &mut [C64], scale: f64) {
    let tol = ROOT_SNAP * scale.max(1.0);
    for z in v.iter_mut() {
        if z.norm() <= tol {
            *z = C64::new(0.0, 0.0);
        }
    }
}

pub(crate) fn spectral_radius(a: &DMatrix<f64>) -> Result<f64, NumericError> {
    Ok(eigenvalues(a)?.iter().map(|z| z.norm()).fold(0.0, f64::max))
}

pub(crate) fn eig_sorted(a: &DMatrix<f64>) -> Result<Vec<C64>, NumericError> {
    let mut v = eigenvalues(a)?;
    sort_roots(&mut v);
    Ok(v)
}

pub(crate) fn trim_leading(mut v: Vec<f64>) -> Vec<f64> {
    while v.len() > 1 && v[0] == 0.0 {
        v.remove(0);
    }
    if v.is_empty() {
        v.push(0.0);
    }
    v
}

/// Evaluate a real polynomial (descending) at a complex point (Horner).
pub fn poly_eval(c: &[f64], s: C64) -> C64 {
    c.iter().fold(C64::new(0.0, 0.0), |acc, &a| acc * s + a)
}

/// Polynomial product (descending).
pub fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

/// Polynomial sum (descending, aligned at the constant term).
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

/// Characteristic polynomial `det(s I - a)` by the Faddeev-LeVerrier recursion (descending,
/// monic). Exact in exact arithmetic and fine for the 4x4-5x5 matrices of the designs, where
/// it *checks* a placement; it is not how a transfer function is built (a numerator as the
/// difference of two such polynomials cancels badly: [`super::Ss::tf`] goes through the
/// zeros instead).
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

/// Monic polynomial (descending) with the given roots; imaginary parts of the coefficients
/// (round-off from conjugate pairs) are dropped.
pub fn poly_from_roots(roots: &[C64]) -> Vec<f64> {
    let mut c = vec![C64::new(1.0, 0.0)];
    for r in roots {
        let mut next = vec![C64::new(0.0, 0.0); c.len() + 1];
        for (i, a) in c.iter().enumerate() {
            next[i] += a;
            next[i + 1] -= a * r;
        }
        c = next;
    }
    c.into_iter().map(|z| z.re).collect()
}

/// Roots of a real polynomial (descending coefficients) as eigenvalues of its companion
/// matrix (bounded: non-finite coefficients or a non-converging iteration are errors).
pub fn poly_roots(c: &[f64]) -> Result<Vec<C64>, NumericError> {
    let c = trim_leading(c.to_vec());
    let n = c.len() - 1;
    if n == 0 {
        return Ok(Vec::new());
    }
    let mut a = DMatrix::zeros(n, n);
    for j in 0..n {
        a[(0, j)] = -c[j + 1] / c[0];
    }
    for i in 1..n {
        a[(i, i - 1)] = 1.0;
    }
    let mut z = eig_sorted(&a)?;
    // Exact trailing zero coefficients are exact roots at the origin.
    let nzero = c.iter().rev().take_while(|&&v| v == 0.0).count();
    if nzero > 0 {
        z.sort_by(|a, b| a.norm().total_cmp(&b.norm()));
        for r in z.iter_mut().take(nzero) {
            *r = C64::new(0.0, 0.0);
        }
        sort_roots(&mut z);
    }
    Ok(z)
}
