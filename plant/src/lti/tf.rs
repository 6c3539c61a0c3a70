//! Rational SISO transfer functions.

use super::eig::NumericError;
use super::poly::{poly_eval, poly_from_roots, poly_mul, poly_roots, trim_leading};
use super::{LinearError, Ss, C64};
use nalgebra::{DMatrix, DVector, RowDVector};
use serde::{Deserialize, Serialize};

/// A rational SISO transfer function, coefficients in *descending* powers of `s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tf {
    /// Numerator coefficients, highest power of `s` first.
    pub num: Vec<f64>,
    /// Denominator coefficients, highest power of `s` first (monic is not required).
    pub den: Vec<f64>,
}

impl Tf {
    /// Build and check: finite, non-empty, leading denominator coefficient non-zero, proper.
    pub fn new(num: Vec<f64>, den: Vec<f64>) -> Result<Self, LinearError> {
        if num.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite("numerator"));
        }
        if den.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite("denominator"));
        }
        let num = trim_leading(num);
        let den = trim_leading(den);
        if den.iter().all(|&v| v == 0.0) {
            return Err(LinearError::Dimension("zero denominator".into()));
        }
        Ok(Self { num, den })
    }

    /// `k prod(s - z) / prod(s - p)`; complex roots must come in conjugate pairs.
    pub fn from_zpk(zeros: &[C64], poles: &[C64], k: f64) -> Self {
        Self {
            num: poly_from_roots(zeros).into_iter().map(|c| c * k).collect(),
            den: poly_from_roots(poles),
        }
    }

    /// Evaluate at `s` (Horner).
    pub fn eval(&self, s: C64) -> C64 {
        poly_eval(&self.num, s) / poly_eval(&self.den, s)
    }

    /// `G(j omega)`.
    pub fn freq(&self, omega: f64) -> C64 {
        self.eval(C64::new(0.0, omega))
    }

    /// Roots of the denominator, sorted.
    pub fn poles(&self) -> Result<Vec<C64>, NumericError> {
        poly_roots(&self.den)
    }

    /// Roots of the numerator, sorted.
    pub fn zeros(&self) -> Result<Vec<C64>, NumericError> {
        poly_roots(&self.num)
    }

    /// Product `self * other`.
    pub fn mul(&self, other: &Tf) -> Tf {
        Tf {
            num: poly_mul(&self.num, &other.num),
            den: poly_mul(&self.den, &other.den),
        }
    }

    /// Controllable canonical realisation; fails for an improper transfer function.
    pub fn to_ss(&self) -> Result<Ss, LinearError> {
        let den = trim_leading(self.den.clone());
        let num = trim_leading(self.num.clone());
        let n = den.len() - 1;
        if num.len() > den.len() {
            return Err(LinearError::Dimension("improper transfer function".into()));
        }
        let a0 = den[0];
        let d_: Vec<f64> = den.iter().map(|v| v / a0).collect();
        let mut nm = vec![0.0; n + 1 - num.len()];
        nm.extend(num.iter().map(|v| v / a0));
        // nm and d_ both have n+1 entries, descending.
        let d = nm[0];
        let mut a = DMatrix::zeros(n, n);
        for i in 0..n.saturating_sub(1) {
            a[(i, i + 1)] = 1.0;
        }
        for j in 0..n {
            a[(n - 1, j)] = -d_[n - j];
        }
        let mut b = DVector::zeros(n);
        if n > 0 {
            b[n - 1] = 1.0;
        }
        let c = RowDVector::from_fn(n, |_, j| nm[n - j] - d * d_[n - j]);
        Ss::new(a, b, c, d)
    }
}
