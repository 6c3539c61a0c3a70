//! Bounded dense eigen- and singular-value decompositions: the one place the workspace calls
//! nalgebra's iterative factorisations.
//!
//! nalgebra's convenience calls (`complex_eigenvalues`, `symmetric_eigen`, `svd`) iterate
//! until convergence with no bound: a matrix with a NaN, an infinity or entries near the
//! overflow threshold (a parameter of `1e300`) never converges, and the command hangs (or
//! the SVD panics on a NaN singular value). These wrappers reject non-finite input up front
//! and pass an iteration bound, so every failure is a typed [`NumericError`].

use super::C64;
use nalgebra::{
    ComplexField, DMatrix, DVector, Dim, Matrix, RawStorage, Schur, SymmetricEigen, SVD,
};

/// Iteration bound of one decomposition. nalgebra counts QR sweeps; a well-scaled 10x10
/// matrix needs a few dozen, so this bound is only ever reached when the iteration is not
/// converging at all (and still costs milliseconds).
pub const MAX_ITERATIONS: usize = 10_000;

/// A decomposition that could not be computed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NumericError {
    /// The matrix has a NaN or infinite entry (from parameters or weights out of range).
    #[error("{what}: the matrix has a NaN or infinite entry")]
    NonFinite {
        /// Which decomposition was asked for (for the message).
        what: &'static str,
    },
    /// The iteration did not converge within its bound.
    #[error("{what}: no convergence within {iterations} iterations (badly scaled matrix)")]
    NoConvergence {
        /// Which decomposition was asked for (for the message).
        what: &'static str,
        /// The iteration bound that was reached.
        iterations: usize,
    },
}

fn to_dmatrix<T, R, C, S>(m: &Matrix<T, R, C, S>) -> DMatrix<T>
where
    T: nalgebra::Scalar,
    R: Dim,
    C: Dim,
    S: RawStorage<T, R, C>,
{
    DMatrix::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)].clone())
}

fn finite<T: ComplexField>(m: &DMatrix<T>, what: &'static str) -> Result<(), NumericError> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(NumericError::NonFinite { what })
    }
}

/// Eigenvalues of a real square matrix (any storage, fixed or dynamic size), unsorted.
pub fn eigenvalues<R, C, S>(m: &Matrix<f64, R, C, S>) -> Result<Vec<C64>, NumericError>
where
    R: Dim,
    C: Dim,
    S: RawStorage<f64, R, C>,
{
    assert_eq!(m.nrows(), m.ncols(), "eigenvalues of a non-square matrix");
    if m.nrows() == 0 {
        return Ok(Vec::new());
    }
    let d = to_dmatrix(m);
    finite(&d, "eigenvalues")?;
    let schur =
        Schur::try_new(d, f64::EPSILON, MAX_ITERATIONS).ok_or(NumericError::NoConvergence {
            what: "eigenvalues",
            iterations: MAX_ITERATIONS,
        })?;
    let ev: Vec<C64> = schur.complex_eigenvalues().iter().copied().collect();
    if ev.iter().all(|z| z.re.is_finite() && z.im.is_finite()) {
        Ok(ev)
    } else {
        Err(NumericError::NonFinite {
            what: "eigenvalues",
        })
    }
}

/// Eigenvalues and eigenvectors (columns) of a real symmetric matrix (the lower triangle is
/// read).
pub fn symmetric_eigen<R, C, S>(
    m: &Matrix<f64, R, C, S>,
) -> Result<(DVector<f64>, DMatrix<f64>), NumericError>
where
    R: Dim,
    C: Dim,
    S: RawStorage<f64, R, C>,
{
    assert_eq!(m.nrows(), m.ncols(), "eigenvalues of a non-square matrix");
    let d = to_dmatrix(m);
    finite(&d, "symmetric eigenvalues")?;
    let e = SymmetricEigen::try_new(d, f64::EPSILON, MAX_ITERATIONS).ok_or(
        NumericError::NoConvergence {
            what: "symmetric eigenvalues",
            iterations: MAX_ITERATIONS,
        },
    )?;
    Ok((e.eigenvalues, e.eigenvectors))
}

/// Eigenvalues of a real symmetric matrix.
pub fn symmetric_eigenvalues<R, C, S>(
    m: &Matrix<f64, R, C, S>,
) -> Result<DVector<f64>, NumericError>
where
    R: Dim,
    C: Dim,
    S: RawStorage<f64, R, C>,
{
    symmetric_eigen(m).map(|(v, _)| v)
}

/// Singular values of a real or complex matrix (nalgebra's SVD panics on a NaN; this refuses
/// it first).
pub fn singular_values<T>(m: &DMatrix<T>) -> Result<DVector<f64>, NumericError>
where
    T: ComplexField<RealField = f64>,
{
    finite(m, "singular values")?;
    let svd = SVD::try_new(m.clone(), false, false, f64::EPSILON, MAX_ITERATIONS).ok_or(
        NumericError::NoConvergence {
            what: "singular values",
            iterations: MAX_ITERATIONS,
        },
    )?;
    Ok(svd.singular_values)
}

/// `(U, sigma, V^T)`.
pub type Svd = (DMatrix<f64>, DVector<f64>, DMatrix<f64>);

/// The full SVD `(U, sigma, V^T)` of a real matrix.
pub fn svd(m: &DMatrix<f64>) -> Result<Svd, NumericError> {
    finite(m, "singular values")?;
    let fail = NumericError::NoConvergence {
        what: "singular values",
        iterations: MAX_ITERATIONS,
    };
    let s =
        SVD::try_new(m.clone(), true, true, f64::EPSILON, MAX_ITERATIONS).ok_or(fail.clone())?;
    match (s.u, s.v_t) {
        (Some(u), Some(vt)) => Ok((u, s.singular_values, vt)),
        _ => Err(fail),
    }
}

/// The matrix exponential. nalgebra's scaling and squaring squares `log2(norm)` times: an
/// infinite entry makes that 2^64 squarings, so non-finite input is refused (and a result that
/// overflowed is an error too).
pub fn expm(m: &DMatrix<f64>) -> Result<DMatrix<f64>, NumericError> {
    finite(m, "matrix exponential")?;
    let e = m.exp();
    finite(&e, "matrix exponential")?;
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;

    #[test]
    fn agrees_with_nalgebra_on_a_plain_matrix() {
        let m = Matrix4::new(
            0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 152.0, -12.25, -0.5, 0.0, 264.3, -12.11,
            -0.87,
        );
        let mut a = eigenvalues(&m).unwrap();
        let mut b: Vec<C64> = m.complex_eigenvalues().iter().copied().collect();
        super::super::sort_roots(&mut a);
        super::super::sort_roots(&mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).norm() < 1e-9 * (1.0 + y.norm()), "{x} {y}");
        }
    }

    #[test]
    fn non_finite_and_overflowing_matrices_are_errors_not_hangs() {
        let mut m = Matrix4::<f64>::identity();
        m[(1, 2)] = f64::NAN;
        assert!(matches!(
            eigenvalues(&m),
            Err(NumericError::NonFinite { .. })
        ));
        m[(1, 2)] = f64::INFINITY;
        assert!(symmetric_eigenvalues(&m).is_err());
        assert!(singular_values(&to_dmatrix(&m)).is_err());
        // Entries near the overflow threshold: the iteration overflows inside and must stop.
        let big = Matrix4::from_fn(
            |i, j| if (i + j) % 2 == 0 { 1e300 } else { -1e300 } * (i as f64 + 1.0),
        );
        let _ = eigenvalues(&big);
        let _ = singular_values(&to_dmatrix(&big));
        let mut inf = DMatrix::<f64>::identity(3, 3);
        inf[(0, 1)] = f64::INFINITY;
        assert!(expm(&inf).is_err());
        assert!(expm(&(DMatrix::<f64>::identity(3, 3) * 1e300)).is_err());
    }
}
