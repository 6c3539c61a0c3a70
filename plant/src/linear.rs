//! Linear analysis: linearisation, poles, transmission zeros, frequency response, stability
//! margins and the step-response figures of the report's section 5.
//!
//! Two layers:
//! - [`LinearModel`]: the plant linearised about any `(x, u)`, fixed-size (`A` 4x4, `B` 4x1,
//!   `C` 2x4 selecting theta and alpha), with the report's analysis as methods;
//! - [`Ss`] and [`Tf`]: small general SISO state-space / transfer-function types (dynamic
//!   size) that the PID design and any loop analysis reuse (series, feedback, evaluation at
//!   any `s`, poles, zeros), and [`margins`], which takes the loop as a closure `omega -> L(j omega)`
//!   so that any loop (state-space, rational, with delays) can be analysed.
//!
//! Numerical notes (why it is done this way):
//! - Zeros are computed from the zero dynamics (relative degree `r`, the kernel of
//!   `[C; CA; ...; CA^{r-1}]` and the output-zeroing feedback), not from a difference of
//!   characteristic polynomials, which cancels catastrophically.
//! - A multiple zero is ill-conditioned: a double zero moves by about `sqrt(eps ||A||)`
//!   (the report prints alpha/V's double zero at the origin as `+-0.79e-7 i`, which is that
//!   artefact). Roots with `|z| <= ROOT_SNAP * max(1, spectral radius of A)` are therefore
//!   reported as exactly 0.
//! - Poles and zeros are sorted deterministically: by modulus, largest first, then by
//!   imaginary part, positive first (this is the order the report prints them in).
//! - Phases are unwrapped by choosing, at each frequency, the branch of `arg G(j omega)` closest
//!   to `arg k + sum arg(j omega - z_i) - sum arg(j omega - p_i)`, which is continuous in omega:
//!   the result does not depend on how dense the frequency grid is.

use crate::integrate::zoh_siso;
use crate::model::{Model, State};
use nalgebra::{
    Complex, DMatrix, DVector, Matrix2x4, Matrix4, RowDVector, SMatrix, SVector, Vector4,
};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Complex number type used throughout the analysis.
pub type C64 = Complex<f64>;

/// Relative threshold below which a root is reported as exactly zero (see module docs).
pub const ROOT_SNAP: f64 = 1e-6;

/// Errors from the linear-analysis helpers (bad input, never a numerical "did not converge").
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinearError {
    /// Matrix dimensions do not fit together.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A matrix or coefficient is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// An option is out of range.
    #[error("invalid option `{key}`: {problem}")]
    Option { key: &'static str, problem: String },
}

/// The two equilibria of the pendulum with the arm at theta = 0 and zero input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Equilibrium {
    /// Hanging, alpha = 0 (stable).
    Down,
    /// Upright, alpha = pi (unstable).
    Up,
}

impl Equilibrium {
    /// The equilibrium state `[0, alpha_eq, 0, 0]`.
    pub fn state(self) -> State {
        match self {
            Equilibrium::Down => Vector4::zeros(),
            Equilibrium::Up => Vector4::new(0.0, PI, 0.0, 0.0),
        }
    }

    /// `down` or `up` (as printed and parsed).
    pub fn name(self) -> &'static str {
        match self {
            Equilibrium::Down => "down",
            Equilibrium::Up => "up",
        }
    }
}

impl std::str::FromStr for Equilibrium {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "down" => Ok(Equilibrium::Down),
            "up" => Ok(Equilibrium::Up),
            _ => Err(format!(
                "unknown equilibrium `{s}` (expected `down` or `up`)"
            )),
        }
    }
}

/// Which measured output a SISO channel refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Output {
    /// Arm angle theta (row 0 of `C`).
    Theta,
    /// Pendulum angle alpha (row 1 of `C`).
    Alpha,
}

impl Output {
    fn row(self) -> usize {
        match self {
            Output::Theta => 0,
            Output::Alpha => 1,
        }
    }
}

/// The plant linearised about `(x0, u0)`: `dx' = A dx + B du + f0`, `y = C x`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearModel {
    /// `df/dx` at the operating point.
    pub a: Matrix4<f64>,
    /// `df/du` at the operating point.
    pub b: Vector4<f64>,
    /// Output map: row 0 theta, row 1 alpha.
    pub c: Matrix2x4<f64>,
    /// The operating point.
    pub at: OperatingPoint,
    /// `f(x0, u0)`: zero at an equilibrium, the drift of the affine model elsewhere.
    pub f0: State,
}

/// Where a [`LinearModel`] was taken.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatingPoint {
    pub x: State,
    pub u: f64,
    /// Set when the point is one of the named equilibria.
    pub equilibrium: Option<Equilibrium>,
}

impl LinearModel {
    /// Linearise about any `(x, u)` with the model's analytic Jacobians.
    pub fn linearize(model: &Model, x: &State, u: f64) -> Self {
        let (f0, a, b) = model.jacobians(x, u);
        let mut c = Matrix2x4::zeros();
        c[(0, 0)] = 1.0;
        c[(1, 1)] = 1.0;
        Self {
            a,
            b,
            c,
            at: OperatingPoint {
                x: *x,
                u,
                equilibrium: None,
            },
            f0,
        }
    }

    /// Linearise about one of the named equilibria (zero input).
    pub fn at_equilibrium(model: &Model, eq: Equilibrium) -> Self {
        let mut lm = Self::linearize(model, &eq.state(), 0.0);
        lm.at.equilibrium = Some(eq);
        lm
    }

    /// About the hanging equilibrium, alpha = 0.
    pub fn down(model: &Model) -> Self {
        Self::at_equilibrium(model, Equilibrium::Down)
    }

    /// About the upright equilibrium, alpha = pi.
    pub fn up(model: &Model) -> Self {
        Self::at_equilibrium(model, Equilibrium::Up)
    }

    /// Eigenvalues of `A`, sorted (modulus descending, then positive imaginary part first).
    pub fn poles(&self) -> Vec<C64> {
        let ev = self.a.complex_eigenvalues();
        let mut v: Vec<C64> = ev.iter().copied().collect();
        sort_roots(&mut v);
        v
    }

    /// The SISO channel `V -> output` as a general state-space system.
    pub fn siso(&self, out: Output) -> Ss {
        Ss::from_fixed(&self.a, &self.b, &self.c.row(out.row()).transpose(), 0.0)
    }

    /// Transmission zeros of `V -> output`, sorted like the poles.
    pub fn zeros(&self, out: Output) -> Vec<C64> {
        self.siso(out).zeros()
    }

    /// `G(j omega)` of `V -> output`.
    pub fn freq_response(&self, out: Output, omega: f64) -> C64 {
        self.siso(out).freq(omega)
    }

    /// Bode data of `V -> output` at the given frequencies (phase unwrapped, see module docs).
    pub fn bode(&self, out: Output, omegas: &[f64]) -> Vec<FreqPoint> {
        self.siso(out).bode(omegas)
    }

    /// Second-order step-response figures from the dominant pole pair (report section 5).
    pub fn dominant(&self) -> Option<StepFigures> {
        dominant_pole(&self.poles()).and_then(StepFigures::from_pole)
    }

    /// Exact ZOH discretisation over `ts`: `(A_d, B_d)`.
    pub fn discretize(&self, ts: f64) -> (Matrix4<f64>, Vector4<f64>) {
        zoh_siso(&self.a, &self.b, ts)
    }
}

/// One point of a frequency response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FreqPoint {
    /// Frequency \[rad/s\].
    pub omega: f64,
    /// Real part of `G(j omega)`.
    pub re: f64,
    /// Imaginary part of `G(j omega)`.
    pub im: f64,
    /// `20 log10 |G|`.
    pub mag_db: f64,
    /// Unwrapped phase \[deg\].
    pub phase_deg: f64,
}

/// Figures of the step response of a standard second-order system with the given pole pair:
/// `omega_n`, `xi`, peak time `pi / (omega_n sqrt(1 - xi^2))`, settling time
/// `4.6 / (xi omega_n)` (1 % band, as in the report) and overshoot
/// `100 exp(-pi xi / sqrt(1 - xi^2))`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepFigures {
    pub omega_n: f64,
    pub xi: f64,
    pub peak_time_s: f64,
    pub settling_time_s: f64,
    pub overshoot_pct: f64,
}

impl StepFigures {
    /// From one pole of a stable, underdamped pair (`re < 0`, `im != 0`); `None` otherwise.
    pub fn from_pole(p: C64) -> Option<Self> {
        if !(p.re < 0.0 && p.im != 0.0 && p.re.is_finite() && p.im.is_finite()) {
            return None;
        }
        let omega_n = p.norm();
        let xi = -p.re / omega_n;
        let wd = omega_n * (1.0 - xi * xi).sqrt();
        Some(Self {
            omega_n,
            xi,
            peak_time_s: PI / wd,
            settling_time_s: 4.6 / (xi * omega_n),
            overshoot_pct: 100.0 * (-PI * xi / (1.0 - xi * xi).sqrt()).exp(),
        })
    }
}

/// The dominant pole: the stable pole closest to the imaginary axis (largest real part), its
/// upper member if it is a complex pair. `None` if no pole is stable.
pub fn dominant_pole(poles: &[C64]) -> Option<C64> {
    poles
        .iter()
        .filter(|p| p.re < 0.0)
        .copied()
        .max_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)))
}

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
fn snap_roots(v: &mut [C64], scale: f64) {
    let tol = ROOT_SNAP * scale.max(1.0);
    for z in v.iter_mut() {
        if z.norm() <= tol {
            *z = C64::new(0.0, 0.0);
        }
    }
}

fn spectral_radius(a: &DMatrix<f64>) -> f64 {
    if a.nrows() == 0 {
        return 0.0;
    }
    a.complex_eigenvalues()
        .iter()
        .map(|z| z.norm())
        .fold(0.0, f64::max)
}

fn eig_sorted(a: &DMatrix<f64>) -> Vec<C64> {
    if a.nrows() == 0 {
        return Vec::new();
    }
    let mut v: Vec<C64> = a.complex_eigenvalues().iter().copied().collect();
    sort_roots(&mut v);
    v
}

/// A SISO continuous-time state-space system `x' = A x + B u`, `y = C x + D u`
/// (dynamic size; for analysis, not for the real-time path).
#[derive(Debug, Clone, PartialEq)]
pub struct Ss {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub c: RowDVector<f64>,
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
    pub fn poles(&self) -> Vec<C64> {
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
    pub fn zeros(&self) -> Vec<C64> {
        let n = self.order();
        let Some((r, m)) = self.relative_degree() else {
            return Vec::new();
        };
        let mut z = if r == 0 {
            // G = D + C (sI-A)^-1 B: zeros are the eigenvalues of A - B C / D.
            let az = &self.a - (&self.b * &self.c) / m;
            eig_sorted(&az)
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
            let se = proj.symmetric_eigen();
            let cols: Vec<DVector<f64>> = (0..n)
                .filter(|&i| se.eigenvalues[i] > 0.5)
                .map(|i| se.eigenvectors.column(i).into_owned())
                .collect();
            let nmat = DMatrix::from_columns(&cols);
            let zd = nmat.transpose() * acl * &nmat;
            eig_sorted(&zd)
        };
        snap_roots(&mut z, spectral_radius(&self.a));
        sort_roots(&mut z);
        z
    }

    /// The transfer function `k prod(s - z_i) / prod(s - p_i)`, from the zeros, the poles and
    /// the first non-zero Markov parameter.
    pub fn tf(&self) -> Tf {
        let den = poly_from_roots(&self.poles());
        match self.relative_degree() {
            None => Tf {
                num: vec![0.0],
                den,
            },
            Some((_, k)) => {
                let num: Vec<f64> = poly_from_roots(&self.zeros())
                    .into_iter()
                    .map(|c| c * k)
                    .collect();
                Tf { num, den }
            }
        }
    }

    /// Frequency response with continuous phase (see module docs).
    pub fn bode(&self, omegas: &[f64]) -> Vec<FreqPoint> {
        let poles = self.poles();
        let zeros = self.zeros();
        let k = self.relative_degree().map(|(_, k)| k).unwrap_or(0.0);
        omegas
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
            .collect()
    }

    /// Stability margins of this system taken as a loop transfer function (see [`margins`]).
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
        let e = aug.exp();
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

/// A rational SISO transfer function, coefficients in *descending* powers of `s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tf {
    pub num: Vec<f64>,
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
        horner(&self.num, s) / horner(&self.den, s)
    }

    /// `G(j omega)`.
    pub fn freq(&self, omega: f64) -> C64 {
        self.eval(C64::new(0.0, omega))
    }

    /// Roots of the denominator, sorted.
    pub fn poles(&self) -> Vec<C64> {
        poly_roots(&self.den)
    }

    /// Roots of the numerator, sorted.
    pub fn zeros(&self) -> Vec<C64> {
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

fn trim_leading(mut v: Vec<f64>) -> Vec<f64> {
    while v.len() > 1 && v[0] == 0.0 {
        v.remove(0);
    }
    if v.is_empty() {
        v.push(0.0);
    }
    v
}

fn horner(c: &[f64], s: C64) -> C64 {
    c.iter().fold(C64::new(0.0, 0.0), |acc, &a| acc * s + a)
}

fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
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

/// Roots of a real polynomial (descending coefficients) as eigenvalues of its companion matrix.
pub fn poly_roots(c: &[f64]) -> Vec<C64> {
    let c = trim_leading(c.to_vec());
    let n = c.len() - 1;
    if n == 0 {
        return Vec::new();
    }
    let mut a = DMatrix::zeros(n, n);
    for j in 0..n {
        a[(0, j)] = -c[j + 1] / c[0];
    }
    for i in 1..n {
        a[(i, i - 1)] = 1.0;
    }
    let mut z = eig_sorted(&a);
    // Exact trailing zero coefficients are exact roots at the origin.
    let nzero = c.iter().rev().take_while(|&&v| v == 0.0).count();
    if nzero > 0 {
        z.sort_by(|a, b| a.norm().total_cmp(&b.norm()));
        for r in z.iter_mut().take(nzero) {
            *r = C64::new(0.0, 0.0);
        }
        sort_roots(&mut z);
    }
    z
}

/// Frequency grid for [`margins`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MarginOptions {
    /// Lowest frequency searched \[rad/s\].
    pub omega_min: f64,
    /// Highest frequency searched \[rad/s\].
    pub omega_max: f64,
    /// Log-spaced grid density; crossings are then refined by bisection to machine precision.
    /// The grid must be dense enough that the phase moves by less than 180 deg between points.
    pub points_per_decade: usize,
}

impl Default for MarginOptions {
    fn default() -> Self {
        Self {
            omega_min: 1e-3,
            omega_max: 1e4,
            points_per_decade: 400,
        }
    }
}

/// One crossing of the loop's frequency response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Crossing {
    /// Where it crosses \[rad/s\].
    pub omega: f64,
    /// Phase margin \[deg\] at a gain crossover (`|L| = 1`), or gain margin \[dB\] at a phase
    /// crossover (`arg L = -180 deg mod 360`).
    pub margin: f64,
}

/// Stability margins of a loop transfer function (like MATLAB's `allmargin` + `margin`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Margins {
    /// Every gain crossover with its phase margin `180 + arg L` wrapped to (-180, 180].
    pub gain_crossings: Vec<Crossing>,
    /// Every phase crossover with its gain margin `-20 log10 |L|`.
    pub phase_crossings: Vec<Crossing>,
    /// The smallest phase margin \[deg\] (None: no gain crossover in the range).
    pub phase_margin_deg: Option<f64>,
    /// Where the smallest phase margin occurs \[rad/s\].
    pub gain_crossover: Option<f64>,
    /// The gain margin closest to 0 dB (None: no phase crossover in the range).
    pub gain_margin_db: Option<f64>,
    /// Where that gain margin occurs \[rad/s\].
    pub phase_crossover: Option<f64>,
}

fn wrap_pi(x: f64) -> f64 {
    // to (-pi, pi]
    let y = x - 2.0 * PI * (x / (2.0 * PI)).round();
    if y <= -PI {
        y + 2.0 * PI
    } else {
        y
    }
}

/// Gain and phase margins of the loop `L(j omega)` given as a closure, searched on a log grid
/// and refined by bisection. Margins say nothing about closed-loop stability on their own for
/// an open-loop unstable `L`; check the closed-loop poles too.
pub fn margins(l: impl Fn(f64) -> C64, opts: &MarginOptions) -> Result<Margins, LinearError> {
    if !(opts.omega_min > 0.0 && opts.omega_min.is_finite()) {
        return Err(LinearError::Option {
            key: "omega_min",
            problem: format!("must be > 0, got {}", opts.omega_min),
        });
    }
    if !(opts.omega_max > opts.omega_min && opts.omega_max.is_finite()) {
        return Err(LinearError::Option {
            key: "omega_max",
            problem: format!("must be > omega_min, got {}", opts.omega_max),
        });
    }
    if opts.points_per_decade < 10 {
        return Err(LinearError::Option {
            key: "points_per_decade",
            problem: format!("must be >= 10, got {}", opts.points_per_decade),
        });
    }
    let (lo, hi) = (opts.omega_min.ln(), opts.omega_max.ln());
    let decades = (hi - lo) / std::f64::consts::LN_10;
    let n = ((decades * opts.points_per_decade as f64).ceil() as usize).max(2);
    let w_at = |i: usize| (lo + (hi - lo) * i as f64 / n as f64).exp();

    let mut gain_crossings = Vec::new();
    let mut phase_crossings = Vec::new();
    let mut w_prev = w_at(0);
    let mut l_prev = l(w_prev);
    let mut ph_prev = l_prev.arg();
    for i in 1..=n {
        let w = w_at(i);
        let lw = l(w);
        let finite = |z: C64| z.re.is_finite() && z.im.is_finite();
        if !finite(lw) || !finite(l_prev) {
            w_prev = w;
            l_prev = lw;
            ph_prev = lw.arg();
            continue;
        }
        let ph = ph_prev + wrap_pi(lw.arg() - l_prev.arg());
        // Unwrapped phase inside [w_prev, w], anchored at the left end.
        let phase_in = |om: f64| ph_prev + wrap_pi(l(om).arg() - l_prev.arg());
        // Gain crossover: ln|L| changes sign.
        let (g0, g1) = (l_prev.norm().ln(), lw.norm().ln());
        if g0 == 0.0 || (g0 < 0.0) != (g1 < 0.0) {
            let wc = bisect(w_prev, w, |om| l(om).norm().ln(), g0);
            let pm = wrap_pi(PI + phase_in(wc)).to_degrees();
            gain_crossings.push(Crossing {
                omega: wc,
                margin: pm,
            });
        }
        // Phase crossover: the unwrapped phase passes an odd multiple of pi.
        let k0 = ((ph_prev - PI) / (2.0 * PI)).floor();
        let k1 = ((ph - PI) / (2.0 * PI)).floor();
        if k0 != k1 {
            let level = PI + 2.0 * PI * k0.max(k1);
            let wp = bisect(w_prev, w, |om| phase_in(om) - level, ph_prev - level);
            let gm = -20.0 * l(wp).norm().log10();
            phase_crossings.push(Crossing {
                omega: wp,
                margin: gm,
            });
        }
        w_prev = w;
        l_prev = lw;
        ph_prev = ph;
    }
    let pm = gain_crossings
        .iter()
        .min_by(|a, b| a.margin.total_cmp(&b.margin))
        .copied();
    let gm = phase_crossings
        .iter()
        .min_by(|a, b| a.margin.abs().total_cmp(&b.margin.abs()))
        .copied();
    Ok(Margins {
        gain_crossings,
        phase_crossings,
        phase_margin_deg: pm.map(|c| c.margin),
        gain_crossover: pm.map(|c| c.omega),
        gain_margin_db: gm.map(|c| c.margin),
        phase_crossover: gm.map(|c| c.omega),
    })
}

/// Bisection on log omega for a sign change of `f` in `[a, b]`; `fa = f(a)`.
fn bisect(a: f64, b: f64, f: impl Fn(f64) -> f64, fa: f64) -> f64 {
    let (mut lo, mut hi) = (a.ln(), b.ln());
    let mut flo = fa;
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        let fm = f(mid.exp());
        if fm == 0.0 {
            return mid.exp();
        }
        if (fm < 0.0) == (flo < 0.0) {
            lo = mid;
            flo = fm;
        } else {
            hi = mid;
        }
    }
    (0.5 * (lo + hi)).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;

    fn model() -> Model {
        Model::new(&Params::default())
    }

    /// Round to `d` decimals, as the report prints.
    fn r(x: f64, d: i32) -> f64 {
        let k = 10f64.powi(d);
        (x * k).round() / k
    }

    fn assert_roots(got: &[C64], want: &[(f64, f64)], decimals: i32) {
        assert_eq!(got.len(), want.len(), "{got:?}");
        for (g, w) in got.iter().zip(want) {
            assert_eq!((r(g.re, decimals), r(g.im, decimals)), *w, "got {got:?}");
        }
    }

    #[test]
    fn down_poles_match_report() {
        let p = LinearModel::down(&model()).poles();
        assert_roots(
            &p,
            &[
                (-0.5981, 15.6308),
                (-0.5981, -15.6308),
                (-0.5845, 2.7734),
                (-0.5845, -2.7734),
            ],
            4,
        );
    }

    #[test]
    fn up_poles_match_report() {
        let p = LinearModel::up(&model()).poles();
        assert_roots(
            &p,
            &[
                (-15.8255, 0.0),
                (14.7571, 0.0),
                (-0.6484, 2.8278),
                (-0.6484, -2.8278),
            ],
            4,
        );
    }

    #[test]
    fn theta_zeros_match_report_and_closed_form() {
        let m = model();
        let z = LinearModel::down(&m).zeros(Output::Theta);
        assert_roots(&z, &[(-0.0294, 11.4262), (-0.0294, -11.4262)], 4);
        // Closed form: the theta/V numerator is kv (Jpp s^2 + Bp s + mp lp g) at alpha = 0.
        let re = -m.bp / (2.0 * m.jpp);
        let im = (m.gp / m.jpp - re * re).sqrt();
        assert!((z[0] - C64::new(re, im)).norm() < 1e-9 * im, "{z:?}");
        // Upright: gravity flips sign, the zeros become real +-sqrt(gp/Jpp) (nearly).
        let zu = LinearModel::up(&m).zeros(Output::Theta);
        let disc = (m.bp * m.bp + 4.0 * m.jpp * m.gp).sqrt();
        let want = [
            (-m.bp + disc) / (2.0 * m.jpp),
            (-m.bp - disc) / (2.0 * m.jpp),
        ];
        let mut got: Vec<f64> = zu.iter().map(|z| z.re).collect();
        got.sort_by(|a, b| b.total_cmp(a));
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-9 * w.abs(), "{zu:?}");
        }
        assert!(zu.iter().all(|z| z.im == 0.0));
    }

    #[test]
    fn alpha_has_a_double_zero_at_the_origin() {
        for lm in [LinearModel::down(&model()), LinearModel::up(&model())] {
            let z = lm.zeros(Output::Alpha);
            assert_eq!(z, vec![C64::new(0.0, 0.0); 2]);
            // +40 dB/decade at low frequency (report Fig. 19).
            let g1 = lm.freq_response(Output::Alpha, 1e-3).norm();
            let g2 = lm.freq_response(Output::Alpha, 1e-2).norm();
            assert!((20.0 * (g2 / g1).log10() - 40.0).abs() < 0.01);
        }
    }

    #[test]
    fn dominant_figures_match_report() {
        let f = LinearModel::down(&model()).dominant().unwrap();
        assert_eq!(r(f.omega_n, 2), 2.83);
        assert_eq!(r(f.xi, 3), 0.206);
        assert_eq!(r(f.peak_time_s, 2), 1.13);
        assert_eq!(r(f.overshoot_pct, 1), 51.6);
        // The report's 7.89 s is 4.6/(0.206*2.83) from the *rounded* omega_n and xi; from the
        // unrounded pole it is 4.6/0.5845 = 7.87 s.
        assert_eq!(r(f.settling_time_s, 2), 7.87);
        assert_eq!(r(4.6 / (r(f.xi, 3) * r(f.omega_n, 2)), 2), 7.89);
        // Unstable upright model: the dominant stable pole is the slow complex pair.
        assert!(LinearModel::up(&model()).dominant().is_some());
    }

    #[test]
    fn poles_follow_physics_when_params_change() {
        let base = LinearModel::down(&model()).poles();
        let slow = |p: &[C64]| p[2].im;
        let fast = |p: &[C64]| p[0].im;
        let mut p = Params::default();
        p.Jtot = Some(1.2 * p.jtot());
        let heavier = LinearModel::down(&Model::new(&p)).poles();
        assert!(slow(&heavier) < slow(&base) - 0.1, "{heavier:?}");
        let mut p = Params::default();
        p.Ks *= 1.5;
        let stiffer = LinearModel::down(&Model::new(&p)).poles();
        assert!(slow(&stiffer) > slow(&base) + 0.1);
        // Longer pendulum (larger pivot inertia, same mass): lower pendulum frequency.
        let mut p = Params::default();
        p.Jp *= 2.0;
        let longer = LinearModel::down(&Model::new(&p)).poles();
        assert!(fast(&longer) < fast(&base) - 0.5);
        // More pendulum damping moves the fast pair left.
        let mut p = Params::default();
        p.Bp *= 3.0;
        let damped = LinearModel::down(&Model::new(&p)).poles();
        assert!(damped[0].re < base[0].re - 0.1);
    }

    #[test]
    fn linearisation_is_first_order_accurate_anywhere() {
        let m = model();
        let x0 = Vector4::new(0.4, 2.0, -3.0, 5.0);
        let lm = LinearModel::linearize(&m, &x0, 2.0);
        let dx = Vector4::new(1e-4, -2e-4, 3e-4, -1e-4);
        let du = 1e-3;
        let lin = lm.f0 + lm.a * dx + lm.b * du;
        let err = (m.f(&(x0 + dx), 2.0 + du) - lin).norm();
        let err2 = (m.f(&(x0 + dx * 2.0), 2.0 + 2.0 * du)
            - (lm.f0 + lm.a * dx * 2.0 + lm.b * 2.0 * du))
            .norm();
        // Second-order remainder: doubling the step quadruples the error.
        assert!((err2 / err - 4.0).abs() < 0.1, "{err} {err2}");
    }

    #[test]
    fn freq_response_matches_transfer_function_and_dc_gain() {
        let m = model();
        let lm = LinearModel::down(&m);
        let ss = lm.siso(Output::Theta);
        let tf = ss.tf();
        for w in [0.1, 1.0, 2.77, 11.4, 15.6, 100.0] {
            let a = ss.freq(w);
            let b = tf.freq(w);
            assert!((a - b).norm() < 1e-8 * a.norm(), "{w}: {a} vs {b}");
        }
        // DC gain of theta/V with the cable spring: kv / Ks.
        let g0 = ss.eval(C64::new(0.0, 0.0));
        assert!((g0.re - m.kv / m.ks).abs() < 1e-10 * g0.re && g0.im.abs() < 1e-12);
        // Bode phase: 0 at DC, continuous, -180 deg above both resonances (2 poles - 0 zeros net
        // after the zero pair: 4 poles, 2 zeros).
        let omegas: Vec<f64> = (0..400)
            .map(|i| 10f64.powf(-2.0 + 5.0 * i as f64 / 399.0))
            .collect();
        let b = lm.bode(Output::Theta, &omegas);
        assert!(b[0].phase_deg.abs() < 1.0);
        assert!((b.last().unwrap().phase_deg + 180.0).abs() < 1.0);
        // Coarse grid gives the same unwrapped phase at shared frequencies.
        let coarse = lm.bode(Output::Theta, &[omegas[0], omegas[200], omegas[399]]);
        assert_eq!(coarse[1].phase_deg, b[200].phase_deg);
        for p in &b {
            let g = C64::new(p.re, p.im);
            assert!((p.mag_db - 20.0 * g.norm().log10()).abs() < 1e-12);
            assert!(wrap_pi(p.phase_deg.to_radians() - g.arg()).abs() < 1e-9);
        }
    }

    #[test]
    fn margins_of_a_textbook_loop() {
        // L = 2 / (s (s+1) (s+2)): phase crossover at sqrt(2), |L| = 1/3 there (GM 9.54 dB).
        let tf = Tf::from_zpk(
            &[],
            &[C64::new(0.0, 0.0), C64::new(-1.0, 0.0), C64::new(-2.0, 0.0)],
            2.0,
        );
        let mg = margins(|w| tf.freq(w), &MarginOptions::default()).unwrap();
        assert!((mg.phase_crossover.unwrap() - 2f64.sqrt()).abs() < 1e-9);
        assert!((mg.gain_margin_db.unwrap() - 20.0 * 3f64.log10()).abs() < 1e-9);
        // Gain crossover: w^2 (w^2+1)(w^2+4) = 4, i.e. x^3 + 5x^2 + 4x - 4 = 0 with x = w^2.
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid * mid * mid + 5.0 * mid * mid + 4.0 * mid - 4.0 > 0.0 {
                hi = mid
            } else {
                lo = mid
            }
        }
        let wc = lo.sqrt();
        let pm = 180.0 - 90.0 - wc.atan().to_degrees() - (wc / 2.0).atan().to_degrees();
        assert!((mg.gain_crossover.unwrap() - wc).abs() < 1e-9);
        assert!((mg.phase_margin_deg.unwrap() - pm).abs() < 1e-7);
        assert_eq!(mg.gain_crossings.len(), 1);
        assert_eq!(mg.phase_crossings.len(), 1);
    }

    #[test]
    fn margins_of_the_reports_pid_loop() {
        // Section 6: IFB PID Kp = 6.2, Ki = 6.3, Kd = 1.5, N = 20, designed for
        // omega_c = 4 rad/s and 75 deg phase margin on theta/V (the gains are rounded).
        let g = LinearModel::down(&model()).siso(Output::Theta);
        let (kp, ki, kd, nf) = (6.2, 6.3, 1.5, 20.0);
        let (ti, td) = (kp / ki, kd / kp);
        let l = |w: f64| {
            let s = C64::new(0.0, w);
            let gs = g.freq(w);
            let pi_part = (s * ti + 1.0) / (s * ti) * kp;
            let d_part = s * (kp * td) / (s * (td / nf) + 1.0);
            pi_part * gs / (d_part * gs + 1.0)
        };
        let mg = margins(l, &MarginOptions::default()).unwrap();
        let wc = mg.gain_crossover.unwrap();
        let pm = mg.phase_margin_deg.unwrap();
        // With the printed (rounded) gains: omega_c = 4.05 rad/s, PM = 73.1 deg.
        assert!((wc - 4.0).abs() < 0.1, "wc {wc}");
        assert!((pm - 75.0).abs() < 2.5, "pm {pm}");
    }

    #[test]
    fn series_feedback_and_realisation_agree_with_rational_algebra() {
        let g = LinearModel::down(&model()).siso(Output::Theta);
        let k = Tf::new(vec![2.0, 3.0], vec![1.0, 10.0]).unwrap(); // (2s+3)/(s+10)
        let kss = k.to_ss().unwrap();
        let open = kss.series(&g);
        let closed = open.feedback(&Ss::gain(1.0)).unwrap();
        for w in [0.3, 3.0, 30.0] {
            let s = C64::new(0.0, w);
            let lw = k.eval(s) * g.eval(s);
            assert!((open.eval(s) - lw).norm() < 1e-9 * lw.norm());
            let t = lw / (lw + 1.0);
            assert!((closed.eval(s) - t).norm() < 1e-9 * t.norm());
            let par = kss.parallel(&g).eval(s);
            assert!((par - (k.eval(s) + g.eval(s))).norm() < 1e-9 * par.norm());
        }
        // Closed-loop poles = roots of den_k den_g + num_k num_g.
        let gt = g.tf();
        let num = poly_mul(&k.num, &gt.num);
        let den = poly_mul(&k.den, &gt.den);
        let n = den.len();
        let mut char_poly = den.clone();
        for (i, c) in num.iter().enumerate() {
            char_poly[n - num.len() + i] += c;
        }
        let want = poly_roots(&char_poly);
        let got = closed.poles();
        for (a, b) in got.iter().zip(&want) {
            assert!(
                (a - b).norm() < 1e-6 * b.norm().max(1.0),
                "{got:?} vs {want:?}"
            );
        }
        // Zeros of a biproper Tf through its realisation (D != 0 branch).
        let z = kss.zeros();
        assert_eq!(z.len(), 1);
        assert!((z[0] - C64::new(-1.5, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn step_response_is_exact_and_the_dominant_pair_predicts_it() {
        // First order 2/(s+3): y = 2/3 (1 - exp(-3t)).
        let g = Tf::new(vec![2.0], vec![1.0, 3.0]).unwrap().to_ss().unwrap();
        let y = g.step_response(0.01, 200).unwrap();
        for (i, v) in y.iter().enumerate() {
            let t = i as f64 * 0.01;
            assert!((v - 2.0 / 3.0 * (1.0 - (-3.0 * t).exp())).abs() < 1e-12);
        }
        // theta/V: settles at the DC gain; the first peak lies near the dominant pair's peak
        // time (the fast pendulum mode and the zeros shift it; the report's Fig. 21).
        let m = model();
        let lm = LinearModel::down(&m);
        let y = lm.siso(Output::Theta).step_response(1e-3, 30_000).unwrap();
        let dc = m.kv / m.ks;
        assert!((y.last().unwrap() - dc).abs() < 1e-3 * dc);
        let (ipk, ypk) = y
            .iter()
            .enumerate()
            .take(3000)
            .fold(
                (0, f64::MIN),
                |acc, (i, &v)| if v > acc.1 { (i, v) } else { acc },
            );
        let f = lm.dominant().unwrap();
        let tp = ipk as f64 * 1e-3;
        assert!(
            (tp - f.peak_time_s).abs() < 0.15,
            "{tp} vs {}",
            f.peak_time_s
        );
        let os = 100.0 * (ypk - dc) / dc;
        assert!(os > 30.0 && os < 70.0, "{os}");
        assert!(g.margins(&MarginOptions::default()).is_ok());
        assert!(g.step_response(0.0, 3).is_err());
    }

    #[test]
    fn poly_roots_and_from_roots_invert() {
        let roots = [
            C64::new(-1.0, 2.0),
            C64::new(-1.0, -2.0),
            C64::new(3.0, 0.0),
            C64::new(0.0, 0.0),
        ];
        let c = poly_from_roots(&roots);
        let mut back = poly_roots(&c);
        let mut want = roots.to_vec();
        sort_roots(&mut back);
        sort_roots(&mut want);
        for (a, b) in back.iter().zip(&want) {
            assert!((a - b).norm() < 1e-12);
        }
        assert!(Tf::new(vec![1.0], vec![0.0]).is_err());
        assert!(Tf::new(vec![1.0, 0.0, 0.0], vec![1.0, 1.0])
            .unwrap()
            .to_ss()
            .is_err());
        assert!(margins(
            |_| C64::new(1.0, 0.0),
            &MarginOptions {
                omega_min: -1.0,
                ..Default::default()
            }
        )
        .is_err());
    }

    #[test]
    fn zoh_of_the_linear_model_matches_small_step_integration() {
        let lm = LinearModel::down(&model());
        let (ad, bd) = lm.discretize(2e-3);
        // Integrate the linear ODE with tiny Euler-free RK4 steps as an independent check.
        let mut x = Vector4::new(0.1, -0.05, 0.2, 0.3);
        let x0 = x;
        let h = 2e-5;
        for _ in 0..100 {
            let f = |x: &Vector4<f64>| lm.a * x + lm.b * 1.5;
            let k1 = f(&x);
            let k2 = f(&(x + k1 * (h / 2.0)));
            let k3 = f(&(x + k2 * (h / 2.0)));
            let k4 = f(&(x + k3 * h));
            x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
        }
        assert!((ad * x0 + bd * 1.5 - x).norm() < 1e-12);
    }
}
