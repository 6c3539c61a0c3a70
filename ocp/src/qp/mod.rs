//! The stage-structured OCP-QP shared by the FHOCP's SQP and the LTV-MPC, and the solver trait.
//!
//! ```text
//! min  sum_{k<N} [ 1/2 x_k'Q_k x_k + u_k'S_k x_k + 1/2 u_k'R_k u_k + q_k'x_k + r_k'u_k ]
//!      + 1/2 x_N'Q_N x_N + q_N'x_N  + soft-bound penalties
//! s.t. x_0 = x0,  x_{k+1} = A_k x_k + B_k u_k + c_k,
//!      u_lo_k <= u_k <= u_hi_k,  x_lo_k <= x_k <= x_hi_k (k = 1..N; +-inf = no bound),
//!      soft state bounds x_lo - s <= x <= x_hi + s, s >= 0, penalty l1 s + 1/2 l2 s^2.
//! ```
//! Variables are whatever the producer chooses (deviations for SQP/LTV-MPC). Sizes are const
//! generics: `NX = 4, NU = 1` for the pendulum, `NX = 5` for the integral-extended model.
//!
//! Conventions shared by every backend:
//! - `x_0` is fixed, so the hard *and* soft state bounds of stage 0 are ignored (they would only
//!   add a constant).
//! - `Q_k`, `R_k` are used through their symmetric part; they need only be positive
//!   semidefinite (the native solver regularises).
//! - Dynamics multipliers: the Lagrangian is
//!   `L = f + lam_0'(x0 - x_0) + sum_k lam_{k+1}'(A_k x_k + B_k u_k + c_k - x_{k+1}) + bound terms`,
//!   so `lam_k` is the costate: `lam_k = Q_k x_k + S_k'u_k + q_k + A_k'lam_{k+1} + (bound mult.)`
//!   and `lam_N = Q_N x_N + q_N + (bound mult.)`; `lam_k` is the gradient of the optimal
//!   cost-to-go with respect to `x_k` (`lam_0` = sensitivity of the optimum to `x0`).
//!
//! Backends: [`riccati::RiccatiIpm`] (native interior point, the default),
//! [`active_set::RiccatiActiveSet`] (native primal active set, the warm-started real-time
//! one), [`clarabel::ClarabelSolver`], and `osqp::OsqpSolver` behind the `osqp` feature; the
//! time-limited solver and the one solver chain over them: [`chain`].

use nalgebra::{SMatrix, SVector};
use std::time::Duration;

pub mod active_set;
pub mod chain;
pub mod clarabel;
pub mod dense;
pub mod examples;
pub(crate) mod kernel;
#[cfg(feature = "osqp")]
pub mod osqp;
pub mod riccati;
mod sparse;

pub use active_set::{ActiveSetSettings, ActiveSetSettingsError, RiccatiActiveSet};
pub use chain::{BudgetedSolver, DynSolver, NativeWithFallback, NativeWithRescue, SolverChain};
pub use clarabel::{ClarabelLdl, ClarabelSettings, ClarabelSettingsError, ClarabelSolver};
#[cfg(feature = "osqp")]
pub use osqp::{OsqpSettings, OsqpSettingsError, OsqpSolver};
pub use riccati::{RiccatiIpm, RiccatiSettings};

/// One stage `k < N` of an OCP-QP.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage<const NX: usize, const NU: usize> {
    /// Dynamics `A_k`.
    pub a: SMatrix<f64, NX, NX>,
    /// Dynamics `B_k`.
    pub b: SMatrix<f64, NX, NU>,
    /// Dynamics offset `c_k`.
    pub c: SVector<f64, NX>,
    /// State Hessian `Q_k` (its symmetric part is used; positive semidefinite).
    pub q: SMatrix<f64, NX, NX>,
    /// Cross term `S_k` (cost `u_k'S_k x_k`).
    pub s: SMatrix<f64, NU, NX>,
    /// Input Hessian `R_k`.
    pub r: SMatrix<f64, NU, NU>,
    /// Linear state cost `q_k`.
    pub qv: SVector<f64, NX>,
    /// Linear input cost `r_k`.
    pub rv: SVector<f64, NU>,
    /// Lower input bound `u_lo_k` (`-inf`: none).
    pub u_lo: SVector<f64, NU>,
    /// Upper input bound `u_hi_k` (`+inf`: none).
    pub u_hi: SVector<f64, NU>,
    /// Hard bounds on `x_k` (ignored for k = 0, which is fixed to `x0`). +-inf = none.
    pub x_lo: SVector<f64, NX>,
    /// Upper hard bound on `x_k` (see `x_lo`).
    pub x_hi: SVector<f64, NX>,
    /// Soft bounds on `x_k` with their penalties; +-inf bound or zero weights = none.
    pub soft: SoftBounds<NX>,
}

/// Soft (slacked) state bounds: `x_lo - s <= x <= x_hi + s`, `s >= 0`, cost `l1 s + l2/2 s^2`.
/// With `l1` larger than the largest multiplier the penalty is exact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SoftBounds<const NX: usize> {
    /// Lower soft bound.
    pub lo: SVector<f64, NX>,
    /// Upper soft bound.
    pub hi: SVector<f64, NX>,
    /// Linear penalty on the slack (exact when larger than the largest multiplier).
    pub l1: SVector<f64, NX>,
    /// Quadratic penalty on the slack.
    pub l2: SVector<f64, NX>,
}

impl<const NX: usize> SoftBounds<NX> {
    /// No soft bounds (infinite bounds, zero weights).
    pub fn none() -> Self {
        Self {
            lo: SVector::repeat(f64::NEG_INFINITY),
            hi: SVector::repeat(f64::INFINITY),
            l1: SVector::zeros(),
            l2: SVector::zeros(),
        }
    }
    /// True when component `i` carries a soft bound.
    pub fn active(&self, i: usize) -> bool {
        (self.lo[i].is_finite() || self.hi[i].is_finite()) && (self.l1[i] > 0.0 || self.l2[i] > 0.0)
    }
}

impl<const NX: usize, const NU: usize> Stage<NX, NU> {
    /// A stage with zero dynamics and cost and no bounds.
    pub fn zeros() -> Self {
        Self {
            a: SMatrix::zeros(),
            b: SMatrix::zeros(),
            c: SVector::zeros(),
            q: SMatrix::zeros(),
            s: SMatrix::zeros(),
            r: SMatrix::zeros(),
            qv: SVector::zeros(),
            rv: SVector::zeros(),
            u_lo: SVector::repeat(f64::NEG_INFINITY),
            u_hi: SVector::repeat(f64::INFINITY),
            x_lo: SVector::repeat(f64::NEG_INFINITY),
            x_hi: SVector::repeat(f64::INFINITY),
            soft: SoftBounds::none(),
        }
    }
}

/// The terminal stage `k = N`.
#[derive(Debug, Clone, PartialEq)]
pub struct Terminal<const NX: usize> {
    /// Terminal Hessian `Q_N`.
    pub q: SMatrix<f64, NX, NX>,
    /// Linear terminal cost `q_N`.
    pub qv: SVector<f64, NX>,
    /// Lower hard bound on `x_N` (`-inf`: none).
    pub x_lo: SVector<f64, NX>,
    /// Upper hard bound on `x_N` (`+inf`: none).
    pub x_hi: SVector<f64, NX>,
    /// Soft bounds on `x_N`.
    pub soft: SoftBounds<NX>,
}

impl<const NX: usize> Terminal<NX> {
    /// No cost, no bounds.
    pub fn zeros() -> Self {
        Self {
            q: SMatrix::zeros(),
            qv: SVector::zeros(),
            x_lo: SVector::repeat(f64::NEG_INFINITY),
            x_hi: SVector::repeat(f64::INFINITY),
            soft: SoftBounds::none(),
        }
    }
}

/// A whole OCP-QP. Built once at the horizon length and refilled in place each time.
#[derive(Debug, Clone, PartialEq)]
pub struct OcpQp<const NX: usize, const NU: usize> {
    /// Fixed initial state.
    pub x0: SVector<f64, NX>,
    /// Stages `0..N`.
    pub stages: Vec<Stage<NX, NU>>,
    /// Stage `N`.
    pub terminal: Terminal<NX>,
}

impl<const NX: usize, const NU: usize> OcpQp<NX, NU> {
    /// A QP of horizon `n` with all data zero and no bounds.
    pub fn new(n: usize) -> Self {
        Self {
            x0: SVector::zeros(),
            stages: vec![Stage::zeros(); n],
            terminal: Terminal::zeros(),
        }
    }
    /// Horizon length N.
    pub fn horizon(&self) -> usize {
        self.stages.len()
    }

    /// The objective at `(x, u)` of `sol`, with each soft-bound slack at its optimal value
    /// `s = max(0, violation)` (the penalty grows with `s`, so that is the minimiser).
    pub fn objective(&self, sol: &OcpSolution<NX, NU>) -> f64 {
        let n = self.horizon();
        let mut f = 0.0;
        for (k, st) in self.stages.iter().enumerate() {
            let (x, u) = (&sol.x[k], &sol.u[k]);
            f += 0.5 * (x.transpose() * st.q * x)[0]
                + (u.transpose() * st.s * x)[0]
                + 0.5 * (u.transpose() * st.r * u)[0]
                + st.qv.dot(x)
                + st.rv.dot(u);
            if k > 0 {
                f += soft_penalty(&st.soft, x);
            }
        }
        let x = &sol.x[n];
        f += 0.5 * (x.transpose() * self.terminal.q * x)[0] + self.terminal.qv.dot(x);
        if n > 0 {
            f += soft_penalty(&self.terminal.soft, x);
        }
        f
    }

    /// Max-norm of the violation of `x_0 = x0`, the dynamics and the hard bounds at `sol`.
    pub fn primal_residual(&self, sol: &OcpSolution<NX, NU>) -> f64 {
        let n = self.horizon();
        let mut r = (sol.x[0] - self.x0).amax();
        for (k, st) in self.stages.iter().enumerate() {
            let d = st.a * sol.x[k] + st.b * sol.u[k] + st.c - sol.x[k + 1];
            r = r.max(d.amax());
            r = r.max(box_violation(&st.u_lo, &st.u_hi, &sol.u[k]));
            if k > 0 {
                r = r.max(box_violation(&st.x_lo, &st.x_hi, &sol.x[k]));
            }
        }
        if n > 0 {
            r = r.max(box_violation(
                &self.terminal.x_lo,
                &self.terminal.x_hi,
                &sol.x[n],
            ));
        }
        r
    }
}

/// Penalty of the soft bounds at `x` with the optimal slack.
fn soft_penalty<const NX: usize>(sb: &SoftBounds<NX>, x: &SVector<f64, NX>) -> f64 {
    let mut f = 0.0;
    for i in 0..NX {
        if sb.active(i) {
            let v = (x[i] - sb.hi[i]).max(sb.lo[i] - x[i]).max(0.0);
            f += sb.l1[i] * v + 0.5 * sb.l2[i] * v * v;
        }
    }
    f
}

/// Largest violation of `lo <= v <= hi` (0 when inside; infinite bounds never violate).
fn box_violation<const M: usize>(
    lo: &SVector<f64, M>,
    hi: &SVector<f64, M>,
    v: &SVector<f64, M>,
) -> f64 {
    let mut r: f64 = 0.0;
    for i in 0..M {
        r = r.max(v[i] - hi[i]).max(lo[i] - v[i]);
    }
    r
}

/// A primal-dual solution, sized once for a horizon and reused.
#[derive(Debug, Clone, PartialEq)]
pub struct OcpSolution<const NX: usize, const NU: usize> {
    /// `x_0 .. x_N`.
    pub x: Vec<SVector<f64, NX>>,
    /// `u_0 .. u_{N-1}`.
    pub u: Vec<SVector<f64, NU>>,
    /// Multipliers of the dynamics `x_{k+1} = ...`, `k = 0..N-1`, and of `x_0 = x0` as `lam[0]`
    /// (so `lam` has N + 1 entries: `lam[0]` for the initial condition, `lam[k+1]` for stage k).
    pub lam: Vec<SVector<f64, NX>>,
}

impl<const NX: usize, const NU: usize> OcpSolution<NX, NU> {
    /// A zero solution for horizon `n` (sized once, refilled by each solve).
    pub fn new(n: usize) -> Self {
        Self {
            x: vec![SVector::zeros(); n + 1],
            u: vec![SVector::zeros(); n],
            lam: vec![SVector::zeros(); n + 1],
        }
    }

    /// Max relative primal difference from `reference`, `max |self - ref| / max(1, max |ref|)`
    /// over every state and input: how backends, warm starts and replays are compared.
    pub fn primal_rel_diff(&self, reference: &Self) -> f64 {
        let scale = reference
            .x
            .iter()
            .map(|v| v.amax())
            .chain(reference.u.iter().map(|v| v.amax()))
            .fold(1.0, f64::max);
        let d = self
            .x
            .iter()
            .zip(&reference.x)
            .map(|(p, q)| (p - q).amax())
            .chain(self.u.iter().zip(&reference.u).map(|(p, q)| (p - q).amax()))
            .fold(0.0, f64::max);
        d / scale
    }

    /// Make the solution fit horizon `n` (allocates only when it does not already).
    pub fn fit_horizon(&mut self, n: usize) {
        if self.x.len() != n + 1 || self.u.len() != n || self.lam.len() != n + 1 {
            *self = Self::new(n);
        }
    }
}

/// How a solve ended. A solver that does not converge returns a status, never an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum QpStatus {
    /// Converged to tolerance.
    Solved,
    /// The iteration cap was reached first.
    MaxIterations,
    /// The time limit was reached first.
    TimeLimit,
    /// The constraints cannot be met (infeasibility certificate or threshold).
    Infeasible,
    /// NaN, infinity or a failed factorisation.
    NumericalError,
}

/// What a solve reports besides the solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpInfo {
    /// How the solve ended.
    pub status: QpStatus,
    /// Iterations taken.
    pub iterations: usize,
    /// Wall time of the solve.
    pub solve_time: Duration,
    /// Max-norm of the equality and bound violation.
    pub primal_residual: f64,
    /// Max-norm of the stationarity residual.
    pub dual_residual: f64,
    /// Objective value at the returned point.
    pub objective: f64,
}

impl QpInfo {
    /// A solve that failed numerically after `solve_time`, with no usable point.
    pub fn numerical_error(solve_time: Duration) -> Self {
        Self {
            status: QpStatus::NumericalError,
            iterations: 0,
            solve_time,
            primal_residual: f64::INFINITY,
            dual_residual: f64::INFINITY,
            objective: f64::NAN,
        }
    }
}

/// Errors in the settings of an external backend (Clarabel, OSQP): the same two checks.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BackendSettingsError {
    /// The tolerance (named as the backend's settings name it) is not finite or not in (0, 1).
    #[error("{name} must be finite and in (0, 1), got {value}")]
    Tolerance {
        /// The setting's name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// `max_iter` is 0.
    #[error("max_iter must be at least 1")]
    MaxIter,
    /// The setting needs what this build does not have (the message says what).
    #[error("{0}")]
    Unavailable(&'static str),
}

impl BackendSettingsError {
    /// Check a tolerance called `name` and an iteration cap.
    fn check(name: &'static str, tol: f64, max_iter: u32) -> Result<(), Self> {
        if !(tol.is_finite() && tol > 0.0 && tol < 1.0) {
            return Err(Self::Tolerance { name, value: tol });
        }
        if max_iter == 0 {
            return Err(Self::MaxIter);
        }
        Ok(())
    }
}

/// Anything that solves an OCP-QP. `warm` is a starting point (may be ignored by a backend).
pub trait QpSolver<const NX: usize, const NU: usize> {
    /// Solve `qp`, writing into `sol`. Implementations size their workspace at construction
    /// for a horizon and must not allocate here when the horizon matches.
    fn solve(
        &mut self,
        qp: &OcpQp<NX, NU>,
        warm: Option<&OcpSolution<NX, NU>>,
        sol: &mut OcpSolution<NX, NU>,
    ) -> QpInfo;
    /// Real-time split: do now the work of the next [`QpSolver::solve`] that does not depend
    /// on `qp.x0` (for the active set: the start working set's factorisation and backward
    /// sweep), so that `solve` after the sample is mostly a forward sweep. The next `solve`
    /// must get the same QP except for `x0` (and the same warm start); a solver that cannot
    /// use this ignores it (the default). Must not allocate for the prepared horizon.
    fn prepare(&mut self, _qp: &OcpQp<NX, NU>, _warm: Option<&OcpSolution<NX, NU>>) {}
    /// A short name for logs and benchmarks.
    fn name(&self) -> &'static str;
}
