//! The plant linearised about any operating point, with the report's analysis (section 5) as
//! methods: poles, transmission zeros, frequency response, dominant-pole figures, ZOH.

use super::eig::{eigenvalues, NumericError};
use super::poly::sort_roots;
use super::{dominant_pole, FreqPoint, Ss, StepFigures, C64};
use crate::integrate::zoh_siso;
use crate::model::{Model, State};
use crate::params::Params;
use nalgebra::{DMatrix, Matrix2x4, Matrix4, Vector4};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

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

/// A name that is no [`Equilibrium`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown equilibrium `{0}` (expected `down` or `up`)")]
pub struct UnknownEquilibrium(pub String);

impl std::str::FromStr for Equilibrium {
    type Err = UnknownEquilibrium;
    fn from_str(s: &str) -> Result<Self, UnknownEquilibrium> {
        match s.to_ascii_lowercase().as_str() {
            "down" => Ok(Equilibrium::Down),
            "up" => Ok(Equilibrium::Up),
            _ => Err(UnknownEquilibrium(s.to_string())),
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
    /// State `[theta, alpha, theta_dot, alpha_dot]` [rad, rad, rad/s, rad/s] of the point.
    pub x: State,
    /// Input voltage \[V\] of the point.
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
    pub fn poles(&self) -> Result<Vec<C64>, NumericError> {
        let mut v = eigenvalues(&self.a)?;
        sort_roots(&mut v);
        Ok(v)
    }

    /// The SISO channel `V -> output` as a general state-space system.
    pub fn siso(&self, out: Output) -> Ss {
        Ss::from_fixed(&self.a, &self.b, &self.c.row(out.row()).transpose(), 0.0)
    }

    /// Transmission zeros of `V -> output`, sorted like the poles.
    pub fn zeros(&self, out: Output) -> Result<Vec<C64>, NumericError> {
        self.siso(out).zeros()
    }

    /// `G(j omega)` of `V -> output`.
    pub fn freq_response(&self, out: Output, omega: f64) -> C64 {
        self.siso(out).freq(omega)
    }

    /// Bode data of `V -> output` at the given frequencies (phase unwrapped, see module docs).
    pub fn bode(&self, out: Output, omegas: &[f64]) -> Result<Vec<FreqPoint>, NumericError> {
        self.siso(out).bode(omegas)
    }

    /// Second-order step-response figures from the dominant pole pair (report section 5).
    pub fn dominant(&self) -> Result<Option<StepFigures>, NumericError> {
        Ok(dominant_pole(&self.poles()?).and_then(StepFigures::from_pole))
    }

    /// Exact ZOH discretisation over `ts`: `(A_d, B_d)`.
    pub fn discretize(&self, ts: f64) -> Result<(Matrix4<f64>, Vector4<f64>), NumericError> {
        zoh_siso(&self.a, &self.b, ts)
    }
}

/// A linearisation `x_dot = A dx + B du`, `y = C dx` about an equilibrium, with its ZOH
/// discretisation at the parameters' sample time: what the state-feedback and observer
/// designs of `qube-mpc` work on (the fixed-size pair of a [`LinearModel`] with its sampled
/// counterpart).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearPlant {
    /// The equilibrium state (`[0, pi, 0, 0]` upright, `0` down).
    pub x_eq: Vector4<f64>,
    /// Continuous state matrix `A` of the linearisation.
    pub a: Matrix4<f64>,
    /// Continuous input vector `B` [per V].
    pub b: Vector4<f64>,
    /// The two encoder outputs `[theta, alpha]`.
    pub c: Matrix2x4<f64>,
    /// Sample time of the discretisation.
    pub ts: f64,
    /// ZOH-discretised `Ad = exp(A Ts)`.
    pub ad: Matrix4<f64>,
    /// ZOH-discretised input vector `Bd`.
    pub bd: Vector4<f64>,
}

impl LinearPlant {
    /// Linearise the nonlinear model about `[0, alpha_eq, 0, 0]` with `u = 0` (analytic
    /// Jacobians, [`LinearModel`]), discretise with exact ZOH at `p.Ts`.
    /// Parameters whose matrices overflow are an error, never a hang.
    pub fn at(p: &Params, alpha_eq: f64) -> Result<Self, NumericError> {
        let x_eq = Vector4::new(0.0, alpha_eq, 0.0, 0.0);
        let lin = LinearModel::linearize(&Model::new(p), &x_eq, 0.0);
        let (ad, bd) = lin.discretize(p.Ts)?;
        Ok(Self {
            x_eq,
            a: lin.a,
            b: lin.b,
            c: lin.c,
            ts: p.Ts,
            ad,
            bd,
        })
    }

    /// The upright equilibrium `alpha = pi`.
    pub fn upright(p: &Params) -> Result<Self, NumericError> {
        Self::at(p, PI)
    }

    /// The hanging equilibrium `alpha = 0`.
    pub fn down(p: &Params) -> Result<Self, NumericError> {
        Self::at(p, 0.0)
    }

    /// Open-loop poles (eigenvalues of `A`).
    pub fn poles(&self) -> Vec<C64> {
        super::eig_by_real_part(&DMatrix::from_column_slice(4, 4, self.a.as_slice()))
            .unwrap_or_default()
    }

    /// The integral-extended pair `(A5, B5)`: `z_dot = theta_ref - theta`, i.e. the fifth row
    /// of `A5` is `[-1, 0, 0, 0, 0]` in deviation coordinates.
    pub fn integral_extended(&self) -> (DMatrix<f64>, DMatrix<f64>) {
        let mut a5 = DMatrix::<f64>::zeros(5, 5);
        a5.view_mut((0, 0), (4, 4)).copy_from(&self.a);
        a5[(4, 0)] = -1.0;
        let mut b5 = DMatrix::<f64>::zeros(5, 1);
        b5.view_mut((0, 0), (4, 1)).copy_from(&self.b);
        (a5, b5)
    }
}
