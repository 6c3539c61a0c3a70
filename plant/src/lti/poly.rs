//! Real polynomials (descending coefficients) and the deterministic handling of roots
//! (sorting, snapping near-zero roots, eigenvalues of a dynamic matrix).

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

pub(crate) fn horner(c: &[f64], s: C64) -> C64 {
    c.iter().fold(C64::new(0.0, 0.0), |acc, &a| acc * s + a)
}

pub(crate) fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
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
