//! A small general SISO state-space type (dynamic size) that the PID design and any loop
//! analysis reuse: series, parallel, feedback, evaluation at any `s`, poles, zeros, Bode data
//! with continuous phase, margins, exact step response.

use super::eig::{symmetric_eigen, NumericError};
use super::poly::{eig_sorted, poly_from_roots, snap_roots, sort_roots, spectral_radius};
use super::{margins, FreqPoint, LinearError, MarginOptions, Margins, Tf, C64};
use nalgebra::{DMatrix, DVector, RowDVector, SMatrix, SVector};
use std::f64::consts::PI;

/// A SISO continuous-time state-space system `x' = A x + B u`, `y = C x + D u`
/// (dynamic size; for analysis, not for the real-time path).
#[derive(Debug, Clone, PartialEq)]
pub struct Ss {
    /// State matrix `A` (n x n).
    pub a: DMatrix<f64>,
    /// Input vector `B` (n).
    pub b: DVector<f64>,
    /// Output row `C` (n).
    pub c: RowDVector<f64>,
    /// Feed-through `D`.
    pub d: f64,
}

impl Ss {
    /// Build and check dimensions and finiteness.
    pub fn new(
        a: DMatrix<f64>,
        b: DVector<f64>,
        c: RowDVector<f64>,
        d: f64,
    ) -> Result<Self, LinearError> {
        let n = a.nrows();
        if a.ncols() != n || b.len() != n || c.len() != n {
            return Err(LinearError::Dimension(format!(
                "A is {}x{}, B has {} rows, C has {} columns",
                a.nrows(),
                a.ncols(),
                b.len(),
                c.len()
            )));
        }
        if a.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite("A"));
        }
        if b.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite("B"));
        }
        if c.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite("C"));
        }
        if !d.is_finite() {
            return Err(LinearError::NonFinite("D"));
        }
        Ok(Self { a, b, c, d })
    }

    /// From fixed-size matrices (`c` given as a column vector).
    pub fn from_fixed<const N: usize>(
        a: &SMatrix<f64, N, N>,
        b: &SVector<f64, N>,
        c: &SVector<f64, N>,
        d: f64,
    ) -> Self {
        Self {
            a: DMatrix::from_column_slice(N, N, a.as_slice()),
            b: DVector::from_column_slice(b.as_slice()),
            c: RowDVector::from_row_slice(c.as_slice()),
            d,
        }
    }

    /// A static gain `y = d u` (order 0).
    pub fn gain(d: f64) -> Self {
        Self {
            a: DMatrix::zeros(0, 0),
            b: DVector::zeros(0),
            c: RowDVector::zeros(0),
            d,
        }
    }

    /// Number of states.
    pub fn order(&self) -> usize {
        self.a.nrows()
    }

    /// `G(s) = C (sI - A)^-1 B + D`. At a pole the result is not finite.
    pub fn eval(&self, s: C64) -> C64 {
        let n = self.order();
        if n == 0 {
            return C64::new(self.d, 0.0);
        }
        let m = DMatrix::<C64>::from_fn(n, n, |i, j| {
            let v = C64::new(-self.a[(i, j)], 0.0);
            if i == j {
                v + s
            } else {
                v
            }
        });
        let rhs = DVector::<C64>::from_fn(n, |i, _| C64::new(self.b[i], 0.0));
        match m.lu().solve(&rhs) {
            Some(x) => {
                let mut y = C64::new(self.d, 0.0);
                for i in 0..n {
                    y += x[i] * self.c[i];
                }
                y
            }
            None => C64::new(f64::INFINITY, f64::NAN),
        }
    }

    /// `G(j omega)`.
    pub fn freq(&self, omega: f64) -> C64 {
        self.eval(C64::new(0.0, omega))
    }

    /// Eigenvalues of `A`, sorted.
    pub fn poles(&self) -> Result<Vec<C64>, NumericError> {
        eig_sorted(&self.a)
    }

    /// Relative degree `r` and the first non-zero Markov parameter `C A^{r-1} B` (`r = 0`
    /// and `D` when `D != 0`). `None` when the transfer function is identically zero.
    pub fn relative_degree(&self) -> Option<(usize, f64)> {
        if self.d != 0.0 {
            return Some((0, self.d));
        }
        let n = self.order();
        let na = self.a.norm().max(f64::MIN_POSITIVE);
        let mut v = self.b.clone();
        let mut scale = self.c.norm() * self.b.norm();
        for k in 1..=n {
            let m = (&self.c * &v)[0];
            if m.abs() > 1e-12 * scale {
                return Some((k, m));
            }
            v = &self.a * v;
            scale *= na;
        }
        None
    }

    /// Transmission zeros, sorted like the poles; roots within `ROOT_SNAP` of the origin
    /// (relative to the spectral radius of `A`) are exact zeros (see module docs).
    pub fn zeros(&self) -> Result<Vec<C64>, NumericError> {
        let n = self.order();
        let Some((r, m)) = self.relative_degree() else {
            return Ok(Vec::new());
        };
        let mut z = if r == 0 {
            // G = D + C (sI-A)^-1 B: zeros are the eigenvalues of A - B C / D.
            let az = &self.a - (&self.b * &self.c) / m;
            eig_sorted(&az)?
        } else if r == n {
            Vec::new()
        } else {
            // Rows C A^k, k = 0..r-1, orthonormalised (they are independent for relative degree r).
            let mut q: Vec<RowDVector<f64>> = Vec::with_capacity(r);
            let mut row = self.c.clone();
            for _ in 0..r {
                let mut w = row.clone();
                for qi in &q {
                    let p = (qi * w.transpose())[0];
                    w -= qi * p;
                }
                let nw = w.norm();
                q.push(w / nw);
                row = &row * &self.a;
            }
            // `row` is now C A^r. Output-zeroing feedback u = -(C A^r x) / m.
            let acl = &self.a - (&self.b * &row) / m;
            // Orthonormal basis of ker[C; ...; CA^{r-1}]: eigenvectors of the projector I - Q^T Q
            // with eigenvalue 1.
            let mut proj = DMatrix::<f64>::identity(n, n);
            for qi in &q {
                proj -= qi.transpose() * qi;
            }
            let (values, vectors) = symmetric_eigen(&proj)?;
            let cols: Vec<DVector<f64>> = (0..n)
                .filter(|&i| values[i] > 0.5)
                .map(|i| vectors.column(i).into_owned())
                .collect();
            let nmat = DMatrix::from_columns(&cols);
            let zd = nmat.transpose() * acl * &nmat;
            eig_sorted(&zd)?
        };
        snap_roots(&mut z, spectral_radius(&self.a)?);
        sort_roots(&mut z);
        Ok(z)
    }

    /// The transfer function `k prod(s - z_i) / prod(s - p_i)`, from the zeros, the poles and
    /// the first non-zero Markov parameter.
    pub fn tf(&self) -> Result<Tf, NumericError> {
        let den = poly_from_roots(&self.poles()?);
        Ok(match self.relative_degree() {
            None => Tf {
                num: vec![0.0],
                den,
            },
            Some((_, k)) => {
                let num: Vec<f64> = poly_from_roots(&self.zeros()?)
                    .into_iter()
                    .map(|c| c * k)
                    .collect();
                Tf { num, den }
            }
        })
    }

    /// Frequency response with continuous phase (see module docs).
    pub fn bode(&self, omegas: &[f64]) -> Result<Vec<FreqPoint>, NumericError> {
        let poles = self.poles()?;
        let zeros = self.zeros()?;
        let k = self.relative_degree().map(|(_, k)| k).unwrap_or(0.0);
        Ok(omegas
            .iter()
            .map(|&w| {
                let g = self.freq(w);
                let s = C64::new(0.0, w);
                let mut branch = if k < 0.0 { PI } else { 0.0 };
                for z in &zeros {
                    branch += (s - z).arg();
                }
                for p in &poles {
                    branch -= (s - p).arg();
                }
                let raw = g.arg();
                let phase = raw + 2.0 * PI * ((branch - raw) / (2.0 * PI)).round();
                FreqPoint {
                    omega: w,
                    re: g.re,
                    im: g.im,
                    mag_db: 20.0 * g.norm().log10(),
                    phase_deg: phase.to_degrees(),
                }
            })
            .collect())
    }

    /// Stability margins of this system taken as a loop transfer function (see [`margins()`](crate::lti::margins::margins)).
    pub fn margins(&self, opts: &MarginOptions) -> Result<Margins, LinearError> {
        margins(|w| self.freq(w), opts)
    }

    /// Unit-step response sampled every `dt` for `n` samples (`y_0` at t = 0), exact for the
    /// linear system (ZOH discretisation of a constant input).
    pub fn step_response(&self, dt: f64, n: usize) -> Result<Vec<f64>, LinearError> {
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(LinearError::Option {
                key: "dt",
                problem: format!("must be > 0, got {dt}"),
            });
        }
        let k = self.order();
        let mut aug = DMatrix::<f64>::zeros(k + 1, k + 1);
        aug.view_mut((0, 0), (k, k)).copy_from(&(&self.a * dt));
        aug.view_mut((0, k), (k, 1)).copy_from(&(&self.b * dt));
        let e = super::eig::expm(&aug)?;
        let ad = e.view((0, 0), (k, k)).into_owned();
        let bd = e.view((0, k), (k, 1)).into_owned();
        let mut x = DVector::<f64>::zeros(k);
        let mut y = Vec::with_capacity(n);
        for _ in 0..n {
            y.push((&self.c * &x)[0] + self.d);
            x = &ad * x + &bd;
        }
        Ok(y)
    }

    /// `other` after `self` (`y = other(self(u))`).
    pub fn series(&self, other: &Ss) -> Ss {
        let (n1, n2) = (self.order(), other.order());
        let n = n1 + n2;
        let mut a = DMatrix::zeros(n, n);
        a.view_mut((0, 0), (n1, n1)).copy_from(&self.a);
        a.view_mut((n1, n1), (n2, n2)).copy_from(&other.a);
        a.view_mut((n1, 0), (n2, n1))
            .copy_from(&(&other.b * &self.c));
        let mut b = DVector::zeros(n);
        b.rows_mut(0, n1).copy_from(&self.b);
        b.rows_mut(n1, n2).copy_from(&(&other.b * self.d));
        let mut c = RowDVector::zeros(n);
        c.columns_mut(0, n1).copy_from(&(&self.c * other.d));
        c.columns_mut(n1, n2).copy_from(&other.c);
        Ss {
            a,
            b,
            c,
            d: self.d * other.d,
        }
    }

    /// `y = self(u) + other(u)`.
    pub fn parallel(&self, other: &Ss) -> Ss {
        let (n1, n2) = (self.order(), other.order());
        let n = n1 + n2;
        let mut a = DMatrix::zeros(n, n);
        a.view_mut((0, 0), (n1, n1)).copy_from(&self.a);
        a.view_mut((n1, n1), (n2, n2)).copy_from(&other.a);
        let mut b = DVector::zeros(n);
        b.rows_mut(0, n1).copy_from(&self.b);
        b.rows_mut(n1, n2).copy_from(&other.b);
        let mut c = RowDVector::zeros(n);
        c.columns_mut(0, n1).copy_from(&self.c);
        c.columns_mut(n1, n2).copy_from(&other.c);
        Ss {
            a,
            b,
            c,
            d: self.d + other.d,
        }
    }

    /// Negative feedback: `y = self(e)`, `e = r - h(y)`. Fails if `1 + D_self D_h = 0`
    /// (algebraic loop without a solution).
    pub fn feedback(&self, h: &Ss) -> Result<Ss, LinearError> {
        let (n1, n2) = (self.order(), h.order());
        let den = 1.0 + self.d * h.d;
        if den.abs() < 1e-12 {
            return Err(LinearError::Dimension(
                "ill-posed feedback: 1 + D G D H = 0".into(),
            ));
        }
        // e = (r - Ch xh - Dh C1 x1) / den;  y = C1 x1 + D1 e
        let n = n1 + n2;
        let mut a = DMatrix::zeros(n, n);
        // x1' = A1 x1 + B1 e
        // xh' = Ah xh + Bh y = Ah xh + Bh (C1 x1 + D1 e)
        let e_x1 = -(&self.c * h.d) / den; // row, n1
        let e_xh = -(&h.c) / den; // row, n2
        a.view_mut((0, 0), (n1, n1))
            .copy_from(&(&self.a + &self.b * &e_x1));
        a.view_mut((0, n1), (n1, n2)).copy_from(&(&self.b * &e_xh));
        let y_x1 = &self.c + &e_x1 * self.d;
        let y_xh = &e_xh * self.d;
        a.view_mut((n1, 0), (n2, n1)).copy_from(&(&h.b * &y_x1));
        a.view_mut((n1, n1), (n2, n2))
            .copy_from(&(&h.a + &h.b * &y_xh));
        let mut b = DVector::zeros(n);
        b.rows_mut(0, n1).copy_from(&(&self.b / den));
        b.rows_mut(n1, n2).copy_from(&(&h.b * (self.d / den)));
        let mut c = RowDVector::zeros(n);
        c.columns_mut(0, n1).copy_from(&y_x1);
        c.columns_mut(n1, n2).copy_from(&y_xh);
        Ok(Ss {
            a,
            b,
            c,
            d: self.d / den,
        })
    }
}
