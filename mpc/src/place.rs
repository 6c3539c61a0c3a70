//! Pole placement by the parametric eigenvector (Jordan-chain) method.
//!
//! For a wanted pole `l` that is not an eigenvalue of `A`, any closed-loop eigenvector of
//! `A - B K` lies in `S(l) = (A - l I)^-1 B`: with `v = (A - l I)^-1 B f`, the condition
//! `(A - B K) v = l v` is `K v = f`. Choosing one direction `f` per pole and stacking the
//! real and imaginary parts of the `v`'s into `V` gives `K = F V^-1`. A pole repeated `mu`
//! times is given `min(mu, m)` chains; a chain `w_1 = (A - l I)^-1 B f`,
//! `w_j = (A - l I)^-1 w_{j-1}` with `K w_1 = f`, `K w_j = 0` makes `A - B K` carry a Jordan
//! block on it (with `m = 2` inputs a double pole gets two independent eigenvectors and the
//! closed loop stays diagonalisable).
//!
//! Unlike Ackermann's formula this never forms the controllability matrix (whose condition
//! number grows like the ratio of the plant's time scales to the power n); the only matrices
//! inverted are `A - l I` (well conditioned when the wanted poles are away from the plant's)
//! and `V` (whose conditioning *is* the sensitivity of the placed poles). Single input: the
//! gain is unique and this is exact. Every result is verified: the eigenvalues of `A - B K`
//! must match the wanted ones to `1e-6` relative (for Jordan chains, which only exist when a
//! pole is repeated more often than there are inputs, to the `eps^(1/L)` that eigenvalues of a
//! defective matrix can be computed to, and then the characteristic polynomial of `A - B K`
//! must also match the wanted one to `1e-8` relative); otherwise an error is returned.

use nalgebra::{DMatrix, DVector};
use qube_plant::lti::{charpoly, eig_by_real_part, pole_mismatch, C64};

/// Why a placement failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlaceError {
    /// The matrices' sizes do not agree.
    #[error("matrix dimensions do not agree: {0}")]
    Dimensions(String),
    /// The wanted poles are not finite or not closed under complex conjugation.
    #[error("wanted poles must be finite and closed under complex conjugation")]
    NotConjugate,
    /// A wanted pole equals an open-loop pole (the placement is singular there).
    #[error("wanted pole {re} {im:+}i coincides with an open-loop pole (choose a different one)")]
    OpenLoopPole {
        /// Real part of the pole [1/s].
        re: f64,
        /// Imaginary part of the pole [1/s].
        im: f64,
    },
    #[error(
        "the pair is not controllable enough to place these poles (eigenvector matrix singular)"
    )]
    /// The pair is not controllable enough for these poles.
    Singular,
    #[error(
        "placed poles miss the wanted ones by {0:.3e} (relative), the placement is ill-conditioned"
    )]
    /// The placement missed the wanted poles by this relative error.
    Inaccurate(f64),
}

/// A placed gain and the verified closed-loop poles.
#[derive(Debug, Clone)]
pub struct Placement {
    /// `u = -K x`.
    pub k: DMatrix<f64>,
    /// Eigenvalues of `A - B K`.
    pub poles: Vec<C64>,
    /// Largest relative distance between placed and wanted poles.
    pub mismatch: f64,
}

/// Relative tolerance of the verification.
pub const PLACE_TOL: f64 = 1e-6;

/// Group the wanted poles: the ones with non-negative imaginary part, each with multiplicity.
fn group(poles: &[C64]) -> Result<Vec<(C64, usize)>, PlaceError> {
    let tol = 1e-9;
    let mut groups: Vec<(C64, usize)> = Vec::new();
    let mut upper = Vec::new();
    let mut lower = Vec::new();
    for p in poles {
        if !p.re.is_finite() || !p.im.is_finite() {
            return Err(PlaceError::NotConjugate);
        }
        let scale = p.norm().max(1.0);
        if p.im.abs() <= tol * scale {
            upper.push(C64::new(p.re, 0.0));
        } else if p.im > 0.0 {
            upper.push(*p);
        } else {
            lower.push(*p);
        }
    }
    // Every lower-half pole needs its conjugate in the upper half.
    let mut pool: Vec<C64> = upper.iter().filter(|p| p.im != 0.0).copied().collect();
    for l in &lower {
        let pos = pool
            .iter()
            .position(|u| (u - l.conj()).norm() <= tol * l.norm().max(1.0))
            .ok_or(PlaceError::NotConjugate)?;
        pool.remove(pos);
    }
    if !pool.is_empty() {
        return Err(PlaceError::NotConjugate);
    }
    for p in upper {
        match groups
            .iter_mut()
            .find(|(g, _)| (g - p).norm() <= tol * p.norm().max(1.0))
        {
            Some((_, n)) => *n += 1,
            None => groups.push((p, 1)),
        }
    }
    Ok(groups)
}

/// Place the eigenvalues of `A - B K` at `poles` (any number of inputs; unique for one).
pub fn place(a: &DMatrix<f64>, b: &DMatrix<f64>, poles: &[C64]) -> Result<Placement, PlaceError> {
    let n = a.nrows();
    let m = b.ncols();
    if !a.is_square() || b.nrows() != n || poles.len() != n || m == 0 {
        return Err(PlaceError::Dimensions(format!(
            "A {:?}, B {:?}, {} poles",
            a.shape(),
            b.shape(),
            poles.len()
        )));
    }
    let groups = group(poles)?;
    let ac = a.map(|v| C64::new(v, 0.0));
    let bc = b.map(|v| C64::new(v, 0.0));
    let eye = DMatrix::<C64>::identity(n, n);
    let mut vcols: Vec<DVector<f64>> = Vec::with_capacity(n);
    let mut fcols: Vec<DVector<f64>> = Vec::with_capacity(n);
    let mut direction = 0usize;
    let mut longest_chain = 1usize;
    for (lam, mult) in groups {
        let shifted = &ac - &eye * lam;
        let lu = shifted.lu();
        let scale = a.norm().max(lam.norm());
        // A singular (A - l I): the wanted pole is an open-loop pole.
        if lu.u().diagonal().iter().any(|d| d.norm() <= 1e-13 * scale) {
            return Err(PlaceError::OpenLoopPole {
                re: lam.re,
                im: lam.im,
            });
        }
        let real = lam.im == 0.0;
        // Distribute `mult` over `min(mult, m)` chains of nearly equal length.
        let chains = mult.min(m);
        for c in 0..chains {
            let len = mult / chains + usize::from(c < mult % chains);
            longest_chain = longest_chain.max(len);
            let dir = (direction + c) % m;
            let mut f = DVector::<f64>::zeros(m);
            f[dir] = 1.0;
            let mut w = lu
                .solve(&(&bc * f.map(|v| C64::new(v, 0.0))))
                .ok_or(PlaceError::Singular)?;
            for j in 0..len {
                if j > 0 {
                    w = lu.solve(&w).ok_or(PlaceError::Singular)?;
                }
                // Normalise for conditioning (K w = f scales with w).
                let nrm = w.norm();
                let fj = if j == 0 { f.clone() } else { DVector::zeros(m) };
                let (w_re, w_im) = (w.map(|z| z.re / nrm), w.map(|z| z.im / nrm));
                if real {
                    vcols.push(w_re);
                    fcols.push(fj / nrm);
                } else {
                    // K (w_re + i w_im) = f  =>  K w_re = f, K w_im = 0.
                    vcols.push(w_re);
                    fcols.push(fj / nrm);
                    vcols.push(w_im);
                    fcols.push(DVector::zeros(m));
                }
                // Keep the chain's magnitude consistent with the normalisation.
                w /= C64::new(nrm, 0.0);
            }
        }
        direction += chains;
    }
    let v = DMatrix::from_columns(&vcols);
    let f = DMatrix::from_columns(&fcols);
    // K V = F  =>  V^T K^T = F^T
    let kt = v
        .transpose()
        .lu()
        .solve(&f.transpose())
        .ok_or(PlaceError::Singular)?;
    let k = kt.transpose();
    if !k.iter().all(|x| x.is_finite()) {
        return Err(PlaceError::Singular);
    }
    let acl = a - b * &k;
    let placed = eig_by_real_part(&acl).map_err(|_| PlaceError::Singular)?;
    let mismatch = pole_mismatch(&placed, poles);
    // Eigenvalues of a Jordan block of length L are only computable to eps^(1/L); there the
    // characteristic polynomial (well conditioned) is the real check.
    let tol = if longest_chain == 1 {
        PLACE_TOL
    } else {
        PLACE_TOL.max(100.0 * f64::EPSILON.powf(1.0 / longest_chain as f64))
    };
    if mismatch > tol {
        return Err(PlaceError::Inaccurate(mismatch));
    }
    let want_poly = poles.iter().fold(vec![C64::new(1.0, 0.0)], |acc, p| {
        let mut out = vec![C64::new(0.0, 0.0); acc.len() + 1];
        for (i, c) in acc.iter().enumerate() {
            out[i] += c;
            out[i + 1] -= c * p;
        }
        out
    });
    let got_poly = charpoly(&acl);
    let scale = want_poly.iter().map(|c| c.norm()).fold(0.0, f64::max);
    let poly_err = want_poly
        .iter()
        .zip(&got_poly)
        .map(|(w, g)| (w.re - g).abs() + w.im.abs())
        .fold(0.0, f64::max)
        / scale;
    if longest_chain > 1 && poly_err > 1e-8 {
        return Err(PlaceError::Inaccurate(poly_err));
    }
    Ok(Placement {
        k,
        poles: placed,
        mismatch,
    })
}

/// Observer gain by duality: the eigenvalues of `A - L C` at `poles`.
pub fn place_observer(
    a: &DMatrix<f64>,
    c: &DMatrix<f64>,
    poles: &[C64],
) -> Result<Placement, PlaceError> {
    let p = place(&a.transpose(), &c.transpose(), poles)?;
    Ok(Placement {
        k: p.k.transpose(),
        poles: p.poles,
        mismatch: p.mismatch,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(re: f64, im: f64) -> C64 {
        C64::new(re, im)
    }

    #[test]
    fn double_integrator_closed_form() {
        // s^2 + k2 s + k1 = (s + 2)(s + 3): K = [6, 5].
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
        // The plant poles are at 0; wanted poles are not.
        let p = place(&a, &b, &[c(-2.0, 0.0), c(-3.0, 0.0)]).unwrap();
        assert!(
            (p.k[0] - 6.0).abs() < 1e-12 && (p.k[1] - 5.0).abs() < 1e-12,
            "{}",
            p.k
        );
        let p = place(&a, &b, &[c(-1.0, 2.0), c(-1.0, -2.0)]).unwrap();
        assert!(
            (p.k[0] - 5.0).abs() < 1e-12 && (p.k[1] - 2.0).abs() < 1e-12,
            "{}",
            p.k
        );
    }

    #[test]
    fn repeated_single_input_poles_use_a_jordan_chain() {
        let a = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, -2.0, 0.5]);
        let b = DMatrix::from_row_slice(3, 1, &[0.0, 0.0, 1.0]);
        let p = place(&a, &b, &[c(-2.0, 0.0), c(-2.0, 0.0), c(-2.0, 0.0)]).unwrap();
        // Companion form: closed-loop char poly (s + 2)^3 = s^3 + 6 s^2 + 12 s + 8.
        // A - B K last row = [1 - k1, -2 - k2, 0.5 - k3] = [-8, -12, -6].
        assert!(
            (p.k[0] - 9.0).abs() < 1e-9
                && (p.k[1] - 10.0).abs() < 1e-9
                && (p.k[2] - 6.5).abs() < 1e-9
        );
    }

    #[test]
    fn non_conjugate_and_open_loop_poles_are_errors() {
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
        assert_eq!(
            place(&a, &b, &[c(-1.0, 1.0), c(-2.0, 0.0)]).unwrap_err(),
            PlaceError::NotConjugate
        );
        assert!(matches!(
            place(&a, &b, &[c(0.0, 0.0), c(-2.0, 0.0)]),
            Err(PlaceError::OpenLoopPole { .. })
        ));
    }

    #[test]
    fn widely_separated_time_scales() {
        // Five modes from 1 to 1e4 rad/s, in a rotated (non-diagonal) basis: the
        // controllability matrix is a scaled Vandermonde matrix with condition number beyond
        // 1e16, which the eigenvector method never forms; the poles are still placed to 1e-9.
        use rand::{Rng, SeedableRng};
        let n = 5;
        let ol = [-1.0, -10.0, -100.0, -1000.0, -10000.0];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let t = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0))
            .qr()
            .q();
        let a = &t * DMatrix::from_diagonal(&DVector::from_column_slice(&ol)) * t.transpose();
        let b = &t * DMatrix::from_element(n, 1, 1.0);
        let want: Vec<C64> = ol.iter().map(|p| c(2.0 * p, 0.0)).collect();
        let p = place(&a, &b, &want).unwrap();
        assert!(p.mismatch < 1e-9, "{}", p.mismatch);
        let mut wc = DMatrix::<f64>::zeros(n, n);
        let mut col = b.clone();
        for j in 0..n {
            wc.set_column(j, &col.column(0));
            col = &a * col;
        }
        let sv = wc.svd(false, false).singular_values;
        assert!(sv.max() / sv.min() > 1e16, "{:e}", sv.max() / sv.min());
    }

    #[test]
    fn multi_input_repeated_poles_give_a_diagonalisable_loop() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let a = DMatrix::from_fn(4, 4, |_, _| rng.random_range(-1.0..1.0));
        let b = DMatrix::from_fn(4, 2, |_, _| rng.random_range(-1.0..1.0));
        let want = [c(-5.0, 0.0), c(-5.0, 0.0), c(-3.0, 0.0), c(-3.0, 0.0)];
        let p = place(&a, &b, &want).unwrap();
        let acl = &a - &b * &p.k;
        // Two independent eigenvectors per double pole: rank(A_cl - l I) = 2.
        for l in [-5.0, -3.0] {
            let sv = (&acl - DMatrix::identity(4, 4) * l)
                .svd(false, false)
                .singular_values;
            let small = sv.iter().filter(|s| **s < 1e-9 * sv.max()).count();
            assert_eq!(small, 2, "{sv}");
        }
    }
}
