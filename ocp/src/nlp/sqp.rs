//! Sequential quadratic programming for the multiple-shooting NLP.
//!
//! Each iteration linearises the interval maps at the current iterate (exact first- and
//! second-order sensitivities, [`super::shooting`]), builds the shared [`OcpQp`] in deviation
//! variables, solves it with any [`QpSolver`], and globalises with a line search.
//!
//! **Hessian and step (default).** [`HessianKind::Exact`]: the Lagrangian Hessian per stage,
//! `diag(cost'') + d^2(lam_{k+1}' Phi_k)/dz_k^2`; on the swing-up nearly every 5 x 5 stage
//! block is strongly indefinite (eigenvalues of +-1e4 with the large multipliers), but what
//! matters for a descent step is the *reduced* Hessian on the dynamics. The default
//! [`Convexification::Inertia`] solves the equality-constrained QP (bounds dropped) by one
//! backward Riccati recursion on the exact blocks: with one input per stage its pivots
//! `R + B'PB` are those of a Cholesky factorisation of the reduced Hessian, so all positive
//! means the exact Newton step with the right inertia; otherwise `delta I` is added to every
//! block and `delta` searched as in IPOPT (Waechter & Biegler 2006, sec. 3.1: first
//! `max(1e-20, delta_last / 3)` or [`SqpSettings::delta_init`], then x8, x100 the first
//! time). When that step keeps every bound (the usual case: at the report's optimum no bound
//! is active) it *is* the QP solution and no QP solver runs (the fast path, O(N), no
//! allocation); otherwise the same regularised QP goes to the backend in the Riccati-rewritten
//! convex form below. It is the default because it takes Newton steps throughout: the older
//! [`Convexification::Riccati`] projects the cost-to-go onto the PSD cone while the KKT
//! residual is above [`SqpSettings::exact_below_kkt`] and so takes modified (non-Newton)
//! steps in the long middle phase, which cost it several times the iterations on the
//! report's problem (figures in `docs/benchmarks.md`, "SQP design figures").
//!
//! [`Convexification::Riccati`] follows Verschueren et al. (2017): a backward Riccati
//! recursion on the exact Hessian, clipping only the reduced input Hessian `R + B'PB` where
//! it is not positive, and rewriting each stage cost with the telescoping terms
//! `1/2 x_{k+1}'P_{k+1}x_{k+1} - 1/2 x_k'P_k x_k`: the QP is unchanged on the dynamics
//! wherever its reduced Hessian is positive definite while every stage block becomes
//! positive semidefinite (any convex backend works; the inertia mode uses the same rewrite
//! for its bounded QPs). [`Convexification::StageClip`] clips every 5 x 5 block (destroys
//! the curvature, crawls). [`HessianKind::GaussNewton`] drops the multiplier term (on the
//! swing-up it converges only linearly: the multipliers are large).
//!
//! **Globalisation.** Filter line search on (infeasibility, cost) ([`Globalization::Filter`],
//! the default, Waechter & Biegler 2005 without restoration), or l1 merit
//! `phi = f + nu (||c||_1 + ||bound violation||_1)` with `nu >= 1.5 ||lam_QP||_inf` and
//! Armijo backtracking ([`Globalization::Merit`]). Each step length is tried first as a
//! *feedback rollout* ([`SqpSettings::feedback_rollout`]): the nonlinear model is simulated
//! from `x0` with `u_k + t du_k + K_k (x~_k - x_k - t dx_k)`, `K_k` the Riccati gains of the
//! step, which gives a defect-free trial that follows the QP step to second order (the
//! multiple-shooting trial `w + t dw` is tried next). The rollout is tried from the first
//! iteration on because it is what lets either globalisation take long steps through the
//! swing-up: without it both need far more iterations (the merit function does not converge),
//! and starting it only once the iterate is nearly feasible is slower in time (figures in
//! `docs/benchmarks.md`, "SQP design figures").
//! The gains are what make the rollout work through the unstable upright phase: the
//! open-loop single-shooting adjoint grows like `1.34^k` backwards there (the up pole
//! +14.76 1/s over 20 ms), so an adjoint (single-shooting) multiplier estimate blows up and
//! is not used; the multipliers are the QP's,
//! `lam <- lam + t (lam_QP - lam)`. An optional proximal term `rho I`
//! ([`SqpSettings::prox_min`], off by default: with the exact Hessian and the inertia
//! correction the steps need no extra damping, and it costs iterations) grows after
//! backtracking and decays after full steps. State bounds are softened in the QP with an
//! exact l1 penalty ([`SqpSettings::soft_state_l1`]) so that subproblems linearised at
//! infeasible guesses stay feasible.
//!
//! **Termination** on the KKT residuals at `(w, lam)` ([`KktResiduals`]): stationarity of the
//! Lagrangian, primal feasibility (defects and bounds), complementarity of the bound
//! multipliers. The bound multipliers are recovered from the stationarity residual: for a
//! bounded component with Lagrangian gradient `g`, `mu = -g` is attributed to the bound on the
//! side it pushes against (so stationarity holds exactly for it) and `mu * gap` is the
//! complementarity; unbounded components contribute `|g|` to stationarity. Stationarity and
//! complementarity are scaled as in IPOPT, divided by `s_d = max(1, mean |lam| / 100)`.

use super::second_order::Matrix5;
use super::shooting::{
    eval_interval, simulate_interval, IntervalEval, IntervalSpec, IntervalWorkspace, QuadCost,
};
use crate::qp::kernel;
use crate::qp::{OcpQp, OcpSolution, QpSolver, QpStatus};
use nalgebra::{Matrix4, SymmetricEigen, Vector1, Vector4};
use qube_plant::{Model, State};
use std::time::{Duration, Instant};

/// The multiple-shooting NLP: nodes `x_0..x_N` on the control grid, one input per interval
/// held over its `substeps` RK4 steps of length `h`.
///
/// ```text
/// min  sum_{k<N} l(x_k, u_k) [or sum over every substep point]  +  l_N(x_N)
/// s.t. x_0 = x0,  x_{k+1} = Phi(x_k, u_k),  u_lo <= u_k <= u_hi,
///      x_lo <= x_k <= x_hi (k = 1..N),  xn_lo <= x_N <= xn_hi.
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct MsOcp {
    /// The nonlinear model of the plant (the report's section 2.2).
    pub model: Model,
    /// Horizon in control intervals `N`.
    pub n: usize,
    /// Interval length, substeps and where the running cost is counted.
    pub spec: IntervalSpec,
    /// Fixed initial state.
    pub x0: State,
    /// Running cost `l(x, u)`.
    pub stage_cost: QuadCost,
    /// Terminal cost (its `wu` is unused).
    pub terminal_cost: QuadCost,
    /// Lower input bound \[V\].
    pub u_lo: f64,
    /// Upper input bound \[V\].
    pub u_hi: f64,
    /// Lower state bounds on nodes `1..=N` (`-inf`: none).
    pub x_lo: Vector4<f64>,
    /// Upper state bounds on nodes `1..=N` (`+inf`: none).
    pub x_hi: Vector4<f64>,
    /// Extra bounds on the terminal node (equal bounds = terminal equality constraint).
    pub xn_lo: Vector4<f64>,
    /// Upper terminal bounds (see `xn_lo`).
    pub xn_hi: Vector4<f64>,
}

/// Errors in building an SQP problem or settings (not convergence failures).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SqpError {
    /// The problem is inconsistent (the message says what).
    #[error("invalid problem: {0}")]
    Problem(String),
    /// A setting is out of range (the message names it).
    #[error("invalid settings: {0}")]
    Settings(String),
    /// The initial guess has the wrong length.
    #[error("initial guess has {got} nodes/inputs, expected {expected}")]
    GuessSize {
        /// Nodes/inputs the guess has.
        got: usize,
        /// Nodes/inputs the horizon needs.
        expected: usize,
    },
}

impl MsOcp {
    /// Check sizes, bounds and weights (finite, `u_lo <= u_hi`, non-negative weights).
    pub fn validate(&self) -> Result<(), SqpError> {
        let bad = |s: String| Err(SqpError::Problem(s));
        if self.n == 0 {
            return bad("horizon must have at least one interval".into());
        }
        if self.spec.substeps == 0 {
            return bad("at least one substep per interval".into());
        }
        if !(self.spec.h.is_finite() && self.spec.h > 0.0) {
            return bad(format!("substep length must be > 0, got {}", self.spec.h));
        }
        if self.u_lo.is_nan() || self.u_hi.is_nan() || self.u_lo > self.u_hi {
            return bad(format!(
                "input bounds [{}, {}] are empty",
                self.u_lo, self.u_hi
            ));
        }
        for i in 0..4 {
            let (lo, hi) = (
                self.xn_lo[i].max(self.x_lo[i]),
                self.xn_hi[i].min(self.x_hi[i]),
            );
            if lo.is_nan() || hi.is_nan() || self.x_lo[i] > self.x_hi[i] || lo > hi {
                return bad(format!("state bounds on component {i} are empty"));
            }
        }
        if self.x0.iter().any(|v| !v.is_finite()) {
            return bad("x0 must be finite".into());
        }
        Ok(())
    }

    fn terminal_bounds(&self) -> (Vector4<f64>, Vector4<f64>) {
        (self.x_lo.sup(&self.xn_lo), self.x_hi.inf(&self.xn_hi))
    }

    /// Clip a guess into the bounds and set `x_0 = x0` (the QP keeps bounds that hold).
    pub fn project_guess(&self, x: &mut [State], u: &mut [f64]) {
        x[0] = self.x0;
        let (tl, th) = self.terminal_bounds();
        let n = self.n;
        for (k, xk) in x.iter_mut().enumerate().skip(1) {
            let (lo, hi) = if k == n {
                (tl, th)
            } else {
                (self.x_lo, self.x_hi)
            };
            *xk = xk.sup(&lo).inf(&hi);
        }
        for uk in u.iter_mut() {
            *uk = uk.clamp(self.u_lo, self.u_hi);
        }
    }

    /// l1 norm of the state-bound violation of the nodes `1..=N`.
    pub fn bound_violation(&self, x: &[State]) -> f64 {
        let (tl, th) = self.terminal_bounds();
        let mut v = 0.0;
        for (k, xk) in x.iter().enumerate().skip(1) {
            let (lo, hi) = if k == self.n {
                (tl, th)
            } else {
                (self.x_lo, self.x_hi)
            };
            for i in 0..4 {
                v += (xk[i] - hi[i]).max(lo[i] - xk[i]).max(0.0);
            }
        }
        v
    }

    /// Cost and l1 / max-norm defect of a trajectory (nodes may be inconsistent).
    pub fn cost_and_defects(&self, x: &[State], u: &[f64]) -> (f64, f64, f64) {
        let (mut f, mut c1, mut cinf) = (0.0, 0.0, 0.0f64);
        for k in 0..self.n {
            let (xe, ck) =
                simulate_interval(&self.model, &self.spec, &self.stage_cost, &x[k], u[k]);
            f += ck;
            let d = xe - x[k + 1];
            c1 += d.abs().sum();
            cinf = cinf.max(d.amax());
        }
        f += self.terminal_cost.value(&x[self.n], 0.0);
        (f, c1, cinf)
    }

    /// Forward simulation from `x0` with the inputs `u` (nodes consistent by construction).
    pub fn rollout(&self, u: &[f64]) -> Vec<State> {
        let mut x = Vec::with_capacity(self.n + 1);
        x.push(self.x0);
        for k in 0..self.n {
            let (xe, _) = simulate_interval(&self.model, &self.spec, &self.stage_cost, &x[k], u[k]);
            x.push(xe);
        }
        x
    }
}

/// Which Hessian the QP subproblems use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HessianKind {
    /// Exact Lagrangian Hessian, convexified block by block.
    #[default]
    Exact,
    /// Cost Hessian only.
    GaussNewton,
}

/// SQP settings (validated by [`Sqp::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SqpSettings {
    /// SQP iteration cap (default 1000).
    pub max_iter: usize,
    /// Tolerance on every KKT residual.
    pub kkt_tol: f64,
    /// Which Hessian the QP subproblems use (default exact, convexified).
    pub hessian: HessianKind,
    /// Smallest eigenvalue a convexified stage block (or clipped reduced Hessian) may keep
    /// ([`Convexification::StageClip`], [`Convexification::Riccati`]).
    pub min_eig: f64,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
    /// Backtracking factor.
    pub backtrack: f64,
    /// Smallest step before the line search gives up.
    pub min_step: f64,
    /// Stop with [`SqpStatus::TimeLimit`] when the solve exceeds this (default none).
    pub time_limit: Option<Duration>,
    /// Try the feedback rollout of each step first (see the module docs).
    pub feedback_rollout: bool,
    /// How an indefinite Hessian is made convex (default [`Convexification::Inertia`]).
    pub convexification: Convexification,
    /// l1 penalty of the softened state bounds in the QP (0 = hard bounds). It must exceed
    /// the bound multipliers for the penalty to be exact.
    pub soft_state_l1: f64,
    /// Line search or filter (default [`Globalization::Filter`]).
    pub globalization: Globalization,
    /// [`Convexification::Riccati`] only: project every Riccati cost-to-go matrix onto the
    /// PSD cone (more robust far from a solution, at the price of a modified Hessian where
    /// `P_k` is indefinite); `false` projects only after a reduced-Hessian clip.
    pub project_cost_to_go: bool,
    /// [`Convexification::Riccati`] only: below this KKT residual the cost-to-go is no
    /// longer projected (exact reduced Hessian wherever it is positive definite).
    pub exact_below_kkt: f64,
    /// Proximal weight `rho I` added to every Hessian block after a backtracking step
    /// (`rho <- max(4 rho, prox_min)`; divided by 4 after each full step; 0 = off).
    pub prox_min: f64,
    /// Stop as soon as the iterate is feasible (feasibility problems, e.g. each horizon of
    /// the minimum-time bisection), with status [`SqpStatus::Feasible`].
    pub stop_when_feasible: bool,
    /// First inertia-correction weight ([`Convexification::Inertia`]).
    pub delta_init: f64,
    /// The feedback rollout is tried only while the l1 infeasibility (defects plus bound
    /// violation) is at most this (infinity = always, 0 = only from feasible iterates).
    pub rollout_below_infeasibility: f64,
    /// Reject every line-search trial whose state-bound violation (l1, nodes `1..=N`)
    /// exceeds the current iterate's: from a guess within the bounds the iterates then keep
    /// them (the multiple-shooting trial `w + t dw` between two points within the node
    /// bounds does; a feedback rollout that leaves them is not taken).
    ///
    /// Why: with the filter, a trial that trades a large defect for a bound violation is
    /// acceptable, and once the arm bound is violated the soft-bound multipliers (the l1
    /// penalty, [`SqpSettings::soft_state_l1`]) make the exact Hessian so indefinite that the
    /// inertia correction damps every later step (seen on re-plans from states with the arm
    /// moving towards its bound; `docs/benchmarks.md`, "SQP design figures"). Off by
    /// default: the report's cold solves pass through bound-violating iterates on their way.
    pub monotone_bounds: bool,
    /// With soft state bounds ([`SqpSettings::soft_state_l1`] > 0), retry a subproblem the
    /// QP backend calls infeasible as a numerical failure (stiffer proximal term) instead of
    /// ending with [`SqpStatus::QpInfeasible`]: such a subproblem is always feasible. Off by
    /// default (the report's solves never meet one).
    pub retry_infeasible_qp: bool,
}

/// Line-search acceptance rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Globalization {
    /// l1 merit function with penalty update and Armijo backtracking.
    #[default]
    Merit,
    /// Filter line search on (infeasibility, cost).
    Filter,
}

/// How indefinite Hessians are made acceptable to a convex QP solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Convexification {
    /// Inertia correction: the exact Hessian plus `delta I`, with `delta = 0` whenever every
    /// Riccati pivot `R + B'PB` of the equality-constrained QP is positive (the reduced
    /// Hessian is positive definite: the exact Newton step) and otherwise the smallest
    /// `delta` of an IPOPT-style geometric search that makes them positive.
    #[default]
    Inertia,
    /// Riccati-based: modify only the reduced Hessian where it is not positive definite.
    Riccati,
    /// Eigenvalue clipping of every 5 x 5 stage block.
    StageClip,
}

impl Default for SqpSettings {
    fn default() -> Self {
        Self {
            max_iter: 1000,
            kkt_tol: 1e-6,
            hessian: HessianKind::Exact,
            min_eig: 1e-4,
            armijo: 1e-4,
            backtrack: 0.5,
            min_step: 1e-10,
            time_limit: None,
            feedback_rollout: true,
            convexification: Convexification::Inertia,
            soft_state_l1: 1e6,
            globalization: Globalization::Filter,
            project_cost_to_go: true,
            exact_below_kkt: 10.0,
            prox_min: 0.0,
            stop_when_feasible: false,
            delta_init: 1e-4,
            rollout_below_infeasibility: f64::INFINITY,
            monotone_bounds: false,
            retry_infeasible_qp: false,
        }
    }
}

impl SqpSettings {
    /// Check every setting's range.
    pub fn validate(&self) -> Result<(), SqpError> {
        let bad = |s: &str| Err(SqpError::Settings(s.into()));
        if self.max_iter == 0 {
            return bad("max_iter must be >= 1");
        }
        if !(self.kkt_tol > 0.0 && self.kkt_tol.is_finite()) {
            return bad("kkt_tol must be > 0");
        }
        if !(self.min_eig > 0.0 && self.min_eig.is_finite()) {
            return bad("min_eig must be > 0");
        }
        if !(self.armijo > 0.0 && self.armijo < 0.5) {
            return bad("armijo must be in (0, 0.5)");
        }
        if !(self.backtrack > 0.0 && self.backtrack < 1.0) {
            return bad("backtrack must be in (0, 1)");
        }
        if !(self.min_step > 0.0 && self.min_step < 1.0) {
            return bad("min_step must be in (0, 1)");
        }
        if !(self.delta_init > 0.0 && self.delta_init.is_finite()) {
            return bad("delta_init must be > 0");
        }
        if !(self.prox_min >= 0.0 && self.prox_min.is_finite()) {
            return bad("prox_min must be >= 0");
        }
        if self.rollout_below_infeasibility.is_nan() || self.rollout_below_infeasibility < 0.0 {
            return bad("rollout_below_infeasibility must be >= 0");
        }
        Ok(())
    }
}

/// How an SQP solve ended. Non-convergence is a status, not an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum SqpStatus {
    /// All KKT residuals below tolerance.
    Solved,
    /// Feasible to tolerance and stopped there ([`SqpSettings::stop_when_feasible`]).
    Feasible,
    /// The iteration cap was reached first.
    MaxIterations,
    /// The time limit was reached first.
    TimeLimit,
    /// No step satisfied the Armijo condition.
    LineSearchFailed,
    /// The QP subproblem was infeasible (the linearised constraints cannot be met).
    QpInfeasible,
    /// The QP solver failed otherwise (max iterations, numerical trouble).
    QpFailed,
    /// NaN or infinity in the iterate.
    NumericalError,
}

/// KKT residuals (max-norms).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct KktResiduals {
    /// Scaled stationarity of the Lagrangian.
    pub stationarity: f64,
    /// Largest defect or bound violation.
    pub feasibility: f64,
    /// Largest bound multiplier times its gap.
    pub complementarity: f64,
}

impl KktResiduals {
    /// The largest of the three residuals (what is compared with the tolerance).
    pub fn max(&self) -> f64 {
        self.stationarity
            .max(self.feasibility)
            .max(self.complementarity)
    }
}

/// One line of the iteration log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterLog {
    /// Iteration number (0: the initial guess).
    pub iter: usize,
    /// Cost at the iterate.
    pub cost: f64,
    /// Max-norm of the defects.
    pub infeasibility: f64,
    /// Accepted step length of the previous iteration (1 at iteration 0).
    pub step: f64,
    /// KKT residuals at the iterate.
    pub kkt: KktResiduals,
    /// Iterations the QP solver took.
    pub qp_iterations: usize,
    /// Penalty parameter of the l1 merit function (the line-search globalisation).
    pub penalty: f64,
    /// Stages of the previous QP whose reduced input Hessian was clipped (Riccati
    /// convexification), a measure of how far the QP Hessian is from the exact one; in the
    /// inertia mode, the number of `delta` increases of the previous step.
    pub clipped_stages: usize,
    /// Stages of the previous QP whose cost-to-go matrix was projected onto the PSD cone.
    pub projected_stages: usize,
    /// Regularisation `delta + rho` of the previous step (0 = exact Hessian).
    pub regularization: f64,
    /// The previous step needed the QP backend (a bound left by the equality-constrained
    /// step, or a non-inertia convexification).
    pub full_qp: bool,
}

/// Result of a solve (the solution itself is in [`Sqp::x`], [`Sqp::u`], [`Sqp::lam`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SqpResult {
    /// How the solve ended.
    pub status: SqpStatus,
    /// SQP iterations.
    pub iterations: usize,
    /// QP iterations over all SQP iterations.
    pub qp_iterations: usize,
    /// Wall time of the solve.
    pub solve_time: Duration,
    /// Cost at the returned point.
    pub cost: f64,
    /// KKT residuals at the returned point.
    pub kkt: KktResiduals,
}

/// Where a solve starts: the nodes (`N + 1`), inputs (`N`) and, when known, the dynamics
/// multipliers (`N + 1`, QP convention as [`Sqp::lam`]) of a solved neighbouring problem, or
/// a primal guess (`lam = None`: multipliers zero). Borrowed, so that a planner passes its own
/// preallocated buffers.
///
/// This is everything of an SQP iterate that carries over to another problem: the filter and
/// the merit penalty are rebuilt by every [`Sqp::solve`], the QP backends in use solve each
/// subproblem without a warm start, and the bound multipliers are recovered from the
/// stationarity residual at each iterate (module docs). The multipliers matter: the exact
/// Hessian is the Lagrangian's, so from zero multipliers the first steps are cost-Hessian
/// steps, far from Newton's at a neighbour's optimum.
#[derive(Debug, Clone, Copy)]
pub struct WarmStart<'a> {
    /// Shooting nodes, `N + 1`.
    pub x: &'a [State],
    /// Voltages \[V\], `N`.
    pub u: &'a [f64],
    /// Dynamics multipliers, `N + 1` (`None`: zero).
    pub lam: Option<&'a [Vector4<f64>]>,
}

/// The SQP solver with its workspace, sized once for the problem's horizon.
pub struct Sqp<S> {
    /// The problem (change it with [`Sqp::set_problem`] to keep the workspace).
    pub ocp: MsOcp,
    /// The settings.
    pub settings: SqpSettings,
    /// The QP backend.
    pub qp_solver: S,
    qp: OcpQp<4, 1>,
    qp_sol: OcpSolution<4, 1>,
    /// Warm start of the QP backend: the equality-constrained step (inertia mode).
    qp_warm: OcpSolution<4, 1>,
    evals: Vec<IntervalEval>,
    ws: IntervalWorkspace,
    /// Current iterate: nodes, inputs, dynamics multipliers (QP convention, `lam[k+1]` for
    /// interval k).
    x: Vec<State>,
    u: Vec<f64>,
    lam: Vec<Vector4<f64>>,
    xt: Vec<State>,
    ut: Vec<f64>,
    xr: Vec<State>,
    ur: Vec<f64>,
    gains: Vec<nalgebra::RowVector4<f64>>,
    filter: Vec<(f64, f64)>,
    project_all: bool,
    /// Riccati matrices of the convexification (zero for stage clipping).
    pmat: Vec<Matrix4<f64>>,
    /// Modification counts of the last convexification (see [`IterLog`]).
    n_clipped: usize,
    n_projected: usize,
    /// Cost-to-go gradients of the Newton recursion and its feed-forward inputs.
    pvec: Vec<Vector4<f64>>,
    kff: Vec<f64>,
    /// Last inertia-correction weight (0 = none was needed).
    delta_last: f64,
    /// Horizon and substeps the workspace was sized for ([`Sqp::set_problem`]).
    capacity: (usize, usize),
}

impl<S: QpSolver<4, 1>> Sqp<S> {
    /// A solver for `ocp`, its workspace sized for the horizon; checks problem and settings.
    pub fn new(ocp: MsOcp, settings: SqpSettings, qp_solver: S) -> Result<Self, SqpError> {
        ocp.validate()?;
        settings.validate()?;
        let n = ocp.n;
        let zero = IntervalEval {
            x_end: State::zeros(),
            a: Matrix4::zeros(),
            b: Vector4::zeros(),
            cost: 0.0,
            grad: Default::default(),
            hess: Matrix5::zeros(),
        };
        let mut s = Self {
            ws: IntervalWorkspace::new(ocp.spec.substeps),
            qp: OcpQp::new(n),
            qp_sol: OcpSolution::new(n),
            qp_warm: OcpSolution::new(n),
            evals: vec![zero; n],
            x: vec![ocp.x0; n + 1],
            u: vec![0.0; n],
            lam: vec![Vector4::zeros(); n + 1],
            xt: vec![ocp.x0; n + 1],
            ut: vec![0.0; n],
            xr: vec![ocp.x0; n + 1],
            ur: vec![0.0; n],
            gains: vec![nalgebra::RowVector4::zeros(); n],
            pmat: vec![Matrix4::zeros(); n + 1],
            filter: Vec::with_capacity(1024),
            project_all: true,
            n_clipped: 0,
            n_projected: 0,
            pvec: vec![Vector4::zeros(); n + 1],
            kff: vec![0.0; n],
            delta_last: 0.0,
            capacity: (n, ocp.spec.substeps),
            ocp,
            settings,
            qp_solver,
        };
        s.ocp.project_guess(&mut s.x, &mut s.u);
        Ok(s)
    }

    /// Part of an iteration (benchmarks, tests): evaluate every interval with its
    /// sensitivities (and the exact Hessian) at the current iterate; returns the cost and
    /// the max-norm of the defects.
    pub fn linearize(&mut self) -> (f64, f64) {
        let (f, _, cinf) = self.evaluate();
        (f, cinf)
    }

    /// Part of an iteration: the inertia-corrected equality-constrained Newton step at the
    /// last [`Self::linearize`] (one or a few Riccati recursions); returns the `delta` used
    /// and whether the step keeps every bound (then it is the QP solution).
    pub fn equality_step(&mut self) -> Option<(f64, bool)> {
        let d = self.inertia_step(0.0)?;
        Some((d, self.step_within_bounds()))
    }

    /// The last step (QP primal-dual solution in deviation variables; dynamics multipliers
    /// of the untransformed QP).
    pub fn step(&self) -> &OcpSolution<4, 1> {
        &self.qp_sol
    }

    /// Part of an iteration: the QP subproblem at the last [`Self::linearize`] with `reg I`
    /// added to the Hessian, in the Riccati-rewritten convex form the backend gets.
    pub fn subproblem(&mut self, reg: f64) -> &OcpQp<4, 1> {
        self.project_all = false;
        self.build_qp(reg);
        &self.qp
    }

    /// Replace the problem, keeping the workspace: a new initial state, plant, cost, bounds
    /// or a shorter horizon (at most the intervals and substeps the solver was built for).
    /// No allocation (the vectors shrink and regrow within their capacity). The guess is
    /// kept (truncated or extended with its last node and input) and projected into the new
    /// bounds; the multipliers, the last step and the inertia correction are reset to zero
    /// (as in a new solver).
    ///
    /// Why: a planner re-solves the same problem from a new state many times; building a
    /// new [`Sqp`] each time allocates its whole workspace.
    pub fn set_problem(&mut self, ocp: MsOcp) -> Result<(), SqpError> {
        ocp.validate()?;
        let (cap_n, cap_m) = self.capacity;
        if ocp.n > cap_n || ocp.spec.substeps > cap_m {
            return Err(SqpError::Problem(format!(
                "{} intervals of {} substeps exceed the workspace ({cap_n} intervals of {cap_m})",
                ocp.n, ocp.spec.substeps
            )));
        }
        let n = ocp.n;
        let (xl, ul) = (
            *self.x.last().expect("n + 1 >= 1 nodes"),
            self.u.last().copied().unwrap_or(0.0),
        );
        let zero4 = Vector4::zeros();
        let zero_eval = self.evals[0];
        self.qp.stages.resize(n, crate::qp::Stage::zeros());
        // Zeroed, not only resized: the last step is the QP backend's warm start of the
        // first subproblem outside the inertia mode, and must not carry over.
        for sol in [&mut self.qp_sol, &mut self.qp_warm] {
            sol.x.resize(n + 1, zero4);
            sol.u.resize(n, Vector1::zeros());
            sol.lam.resize(n + 1, zero4);
            sol.x.iter_mut().for_each(|v| *v = zero4);
            sol.u.iter_mut().for_each(|v| *v = Vector1::zeros());
            sol.lam.iter_mut().for_each(|v| *v = zero4);
        }
        self.evals.resize(n, zero_eval);
        self.x.resize(n + 1, xl);
        self.u.resize(n, ul);
        self.lam.resize(n + 1, zero4);
        self.lam.iter_mut().for_each(|l| *l = zero4);
        for v in [&mut self.xt, &mut self.xr] {
            v.resize(n + 1, zero4);
        }
        for v in [&mut self.ut, &mut self.ur] {
            v.resize(n, 0.0);
        }
        self.gains.resize(n, nalgebra::RowVector4::zeros());
        self.pmat.resize(n + 1, Matrix4::zeros());
        self.pvec.resize(n + 1, zero4);
        self.kff.resize(n, 0.0);
        self.delta_last = 0.0;
        self.ocp = ocp;
        self.ocp.project_guess(&mut self.x, &mut self.u);
        Ok(())
    }

    /// Solve `ocp` from `from` in this workspace: [`Self::set_problem`], [`Self::set_guess`],
    /// [`Self::solve`] under the current settings. The one warm-start path of the FHOCP layer:
    /// each point of a sweep from its solved neighbour, each re-plan from its guess and its
    /// polish from the coarse solution (`crate::fhocp::sweep`, `crate::fhocp::Replanner`).
    /// The iterate depends only on `ocp`, `from` and the settings, never on what the
    /// workspace solved before. No allocation within the workspace's capacity.
    pub fn solve_from(
        &mut self,
        ocp: MsOcp,
        from: WarmStart<'_>,
        log: impl FnMut(&IterLog),
    ) -> Result<SqpResult, SqpError> {
        self.set_problem(ocp)?;
        self.set_guess(from.x, from.u, from.lam)?;
        Ok(self.solve(log))
    }

    /// Intervals and RK4 substeps per interval the workspace was sized for (the largest
    /// problem [`Self::set_problem`] takes).
    pub fn capacity(&self) -> (usize, usize) {
        self.capacity
    }

    /// Give the QP backend back (to reuse its workspace for another problem).
    pub fn into_qp_solver(self) -> S {
        self.qp_solver
    }

    /// The shooting nodes of the last solve (`N + 1`).
    pub fn x(&self) -> &[State] {
        &self.x
    }
    /// The inputs of the last solve (`N`) \[V\].
    pub fn u(&self) -> &[f64] {
        &self.u
    }
    /// The dynamics multipliers (costates) of the last solve (`N + 1`).
    pub fn lam(&self) -> &[Vector4<f64>] {
        &self.lam
    }

    /// Set the initial guess (nodes `N + 1`, inputs `N`; multipliers reset to zero unless
    /// given). The guess is projected into the bounds and `x_0` set to `x0`.
    pub fn set_guess(
        &mut self,
        x: &[State],
        u: &[f64],
        lam: Option<&[Vector4<f64>]>,
    ) -> Result<(), SqpError> {
        let n = self.ocp.n;
        if x.len() != n + 1 {
            return Err(SqpError::GuessSize {
                got: x.len(),
                expected: n + 1,
            });
        }
        if u.len() != n {
            return Err(SqpError::GuessSize {
                got: u.len(),
                expected: n,
            });
        }
        self.x.copy_from_slice(x);
        self.u.copy_from_slice(u);
        match lam {
            Some(l) if l.len() == n + 1 => self.lam.copy_from_slice(l),
            Some(l) => {
                return Err(SqpError::GuessSize {
                    got: l.len(),
                    expected: n + 1,
                })
            }
            None => self.lam.iter_mut().for_each(|l| *l = Vector4::zeros()),
        }
        self.ocp.project_guess(&mut self.x, &mut self.u);
        Ok(())
    }

    /// Evaluate every interval at the current iterate; returns (cost, ||c||_1, ||c||_inf).
    fn evaluate(&mut self) -> (f64, f64, f64) {
        let exact = self.settings.hessian == HessianKind::Exact;
        let ocp = &self.ocp;
        let (mut f, mut c1, mut cinf) = (0.0, 0.0, 0.0f64);
        for k in 0..ocp.n {
            let lam = if exact { Some(&self.lam[k + 1]) } else { None };
            let e = eval_interval(
                &ocp.model,
                &ocp.spec,
                &ocp.stage_cost,
                &self.x[k],
                self.u[k],
                lam,
                &mut self.ws,
            );
            f += e.cost;
            let d = e.x_end - self.x[k + 1];
            c1 += d.abs().sum();
            cinf = cinf.max(d.amax());
            self.evals[k] = e;
        }
        f += ocp.terminal_cost.value(&self.x[ocp.n], 0.0);
        (f, c1, cinf)
    }

    /// KKT residuals at the current iterate (after [`Self::evaluate`]).
    fn kkt(&self, cinf: f64) -> KktResiduals {
        let ocp = &self.ocp;
        let n = ocp.n;
        let (tl, th) = ocp.terminal_bounds();
        let mut stat = 0.0f64;
        let mut comp = 0.0f64;
        let mut feas = cinf;
        let check =
            |g: f64, v: f64, lo: f64, hi: f64, stat: &mut f64, comp: &mut f64, feas: &mut f64| {
                *feas = feas.max(v - hi).max(lo - v);
                if g < 0.0 && hi.is_finite() {
                    *comp = comp.max(-g * (hi - v).max(0.0));
                } else if g > 0.0 && lo.is_finite() {
                    *comp = comp.max(g * (v - lo).max(0.0));
                } else {
                    *stat = stat.max(g.abs());
                }
            };
        let lam_mean = self.lam.iter().map(|l| l.abs().sum()).sum::<f64>() / (4 * (n + 1)) as f64;
        for k in 0..n {
            let e = &self.evals[k];
            let gu = e.grad[4] + e.b.dot(&self.lam[k + 1]);
            check(
                gu, self.u[k], ocp.u_lo, ocp.u_hi, &mut stat, &mut comp, &mut feas,
            );
            if k > 0 {
                let gx = e.grad.fixed_rows::<4>(0) + e.a.tr_mul(&self.lam[k + 1]) - self.lam[k];
                for i in 0..4 {
                    check(
                        gx[i],
                        self.x[k][i],
                        ocp.x_lo[i],
                        ocp.x_hi[i],
                        &mut stat,
                        &mut comp,
                        &mut feas,
                    );
                }
            }
        }
        let gn = ocp.terminal_cost.grad_x(&self.x[n]) - self.lam[n];
        for i in 0..4 {
            check(
                gn[i],
                self.x[n][i],
                tl[i],
                th[i],
                &mut stat,
                &mut comp,
                &mut feas,
            );
        }
        let sd = (lam_mean / 100.0).max(1.0);
        KktResiduals {
            stationarity: stat / sd,
            feasibility: feas,
            complementarity: comp / sd,
        }
    }

    /// Time-varying LQR gains of the current QP (bounds ignored): `du = K dx` around the step.
    fn feedback_gains(&mut self) {
        let n = self.ocp.n;
        let mut p = self.qp.terminal.q;
        for k in (0..n).rev() {
            let st = &self.qp.stages[k];
            let pb = p * st.b;
            let ruu = st.r[0] + st.b.dot(&pb);
            let rux = st.s + pb.transpose() * st.a;
            let kk = -rux / ruu;
            self.gains[k] = kk;
            p = st.q + st.a.transpose() * p * st.a - rux.transpose() * rux / ruu;
            p = (p + p.transpose()) * 0.5;
        }
    }

    /// The nonlinear rollout of the step with feedback: `u = u_k + t du_k + K_k (x~_k - x_k -
    /// t dx_k)`, clamped to the input bounds. Fills `xr`, `ur`; returns the cost and the l1
    /// violation of the state bounds (the defects are zero by construction).
    fn rollout_trial(&mut self, t: f64) -> (f64, f64) {
        let ocp = &self.ocp;
        let n = ocp.n;
        let (tl, th) = ocp.terminal_bounds();
        self.xr[0] = ocp.x0;
        let mut f = 0.0;
        let mut viol = 0.0;
        for k in 0..n {
            let dev = self.xr[k] - self.x[k] - self.qp_sol.x[k] * t;
            let u = (self.u[k] + self.qp_sol.u[k][0] * t + (self.gains[k] * dev)[0])
                .clamp(ocp.u_lo, ocp.u_hi);
            self.ur[k] = u;
            let (xe, c) = simulate_interval(&ocp.model, &ocp.spec, &ocp.stage_cost, &self.xr[k], u);
            f += c;
            self.xr[k + 1] = xe;
            let (lo, hi) = if k + 1 == n {
                (tl, th)
            } else {
                (ocp.x_lo, ocp.x_hi)
            };
            for i in 0..4 {
                viol += (xe[i] - hi[i]).max(lo[i] - xe[i]).max(0.0);
            }
        }
        f += ocp.terminal_cost.value(&self.xr[n], 0.0);
        (f, viol)
    }

    /// Fill the QP in deviation variables from the evaluations.
    fn build_qp(&mut self, rho: f64) {
        let ocp = &self.ocp;
        let n = ocp.n;
        let min_eig = self.settings.min_eig;
        let riccati = self.settings.convexification != Convexification::StageClip;
        let soft_l1 = self.settings.soft_state_l1;
        self.qp.x0 = ocp.x0 - self.x[0];
        for k in 0..n {
            let e = &self.evals[k];
            let hs = (e.hess + e.hess.transpose()) * 0.5 + Matrix5::identity() * rho;
            let h = if riccati { hs } else { convexify(&hs, min_eig) };
            let st = &mut self.qp.stages[k];
            st.a = e.a;
            st.b = e.b;
            st.c = e.x_end - self.x[k + 1];
            st.q = h.fixed_view::<4, 4>(0, 0).into_owned();
            st.s = h.fixed_view::<1, 4>(4, 0).into_owned();
            st.r = Vector1::new(h[(4, 4)]);
            st.qv = e.grad.fixed_rows::<4>(0).into_owned();
            st.rv = Vector1::new(e.grad[4]);
            st.u_lo = Vector1::new(ocp.u_lo - self.u[k]);
            st.u_hi = Vector1::new(ocp.u_hi - self.u[k]);
            soften(
                &mut st.x_lo,
                &mut st.x_hi,
                &mut st.soft,
                &ocp.x_lo,
                &ocp.x_hi,
                &self.x[k],
                soft_l1,
            );
        }
        let (tl, th) = ocp.terminal_bounds();
        let t = &mut self.qp.terminal;
        t.q = Matrix4::from_diagonal(&(ocp.terminal_cost.wx * 2.0)) + Matrix4::identity() * rho;
        t.qv = ocp.terminal_cost.grad_x(&self.x[n]);
        soften(
            &mut t.x_lo,
            &mut t.x_hi,
            &mut t.soft,
            &tl,
            &th,
            &self.x[n],
            soft_l1,
        );
        if riccati {
            self.riccati_convexify();
        } else {
            self.feedback_gains();
            self.pmat.iter_mut().for_each(|p| *p = Matrix4::zeros());
        }
    }

    /// Structure-exploiting convexification (after Verschueren et al., 2017): run the
    /// Riccati recursion of the equality-constrained QP backwards, clip the reduced input
    /// Hessian `R + B'PB` from below where it is not positive, and rewrite every stage cost as
    /// `l_k + 1/2 x_{k+1}'P_{k+1}x_{k+1} - 1/2 x_k'P_k x_k` (with `x_{k+1} = A x + B u + c`).
    /// The added terms telescope to a constant on the dynamics, so the QP is *unchanged* where
    /// the reduced Hessian is positive definite, while each new stage block
    /// `[Rux'Rux/Ruu, Rux'; Rux, Ruu]` is positive semidefinite. Dynamics multipliers of the
    /// rewritten QP are mapped back by `lam_k = lam~_k + P_k dx_k` after the solve.
    fn riccati_convexify(&mut self) {
        let n = self.ocp.n;
        let min_eig = self.settings.min_eig;
        let mut p = self.qp.terminal.q;
        self.pmat[n] = p;
        self.qp.terminal.q = Matrix4::zeros();
        self.n_clipped = 0;
        self.n_projected = 0;
        for k in (0..n).rev() {
            let st = &mut self.qp.stages[k];
            let pb = p * st.b;
            let mut ruu = st.r[0] + st.b.dot(&pb);
            let rux = st.s + pb.transpose() * st.a;
            let qxx = st.q + st.a.transpose() * p * st.a;
            let clipped = ruu < min_eig;
            if clipped {
                self.n_clipped += 1;
                ruu = ruu.abs().max(min_eig);
            }
            let pc = p * st.c;
            st.qv += st.a.transpose() * pc;
            st.rv[0] += st.b.dot(&pc);
            let qt = rux.transpose() * rux / ruu;
            st.q = qt;
            st.s = rux;
            st.r = Vector1::new(ruu);
            self.gains[k] = -rux / ruu;
            p = qxx - qt;
            p = (p + p.transpose()) * 0.5;
            // Keep the cost-to-go convex: an indefinite P would amplify itself backwards.
            if (clipped || self.project_all)
                && (p + Matrix4::identity() * (1e-12 * p.amax()))
                    .cholesky()
                    .is_none()
            {
                self.n_projected += 1;
                let eig = SymmetricEigen::new(p);
                let d = eig.eigenvalues.map(|l| l.max(0.0));
                p = eig.eigenvectors * Matrix4::from_diagonal(&d) * eig.eigenvectors.transpose();
            }
            self.pmat[k] = p;
        }
    }

    /// The equality-constrained QP step (bounds dropped) with the exact Hessian blocks plus
    /// `delta I`, by one Riccati recursion (Newton step of the multiple-shooting KKT system).
    /// Fills `qp_sol` (true multipliers, `lam_k = P_k dx_k + p_k`), `gains`, `pmat`. Returns
    /// false when a pivot `R + B'PB` is not positive: the reduced Hessian is then not
    /// positive definite (with one input per stage the pivots are exactly those of a
    /// Cholesky factorisation of the reduced Hessian in backward stage order).
    fn riccati_newton(&mut self, delta: f64) -> bool {
        let ocp = &self.ocp;
        let n = ocp.n;
        let eye = Matrix4::identity() * delta;
        let mut p = Matrix4::from_diagonal(&(ocp.terminal_cost.wx * 2.0)) + eye;
        let mut pv = ocp.terminal_cost.grad_x(&self.x[n]);
        self.pmat[n] = p;
        self.pvec[n] = pv;
        for k in (0..n).rev() {
            let e = &self.evals[k];
            let h = &e.hess;
            let q = h.fixed_view::<4, 4>(0, 0) + eye;
            let sx = h.fixed_view::<1, 4>(4, 0);
            let pb = p * e.b;
            let bpb = e.b.dot(&pb);
            let ruu = h[(4, 4)] + delta + bpb;
            // (NaN pivots fail too.)
            let floor = 1e-10 * (h[(4, 4)].abs() + bpb.abs()).max(1e-6);
            if ruu.is_nan() || ruu <= floor {
                return false;
            }
            let pa = p * e.a;
            let rux = sx + pb.tr_mul(&e.a);
            let c = e.x_end - self.x[k + 1];
            let pc = p * c + pv;
            let ru = e.grad[4] + e.b.dot(&pc);
            let qx = e.grad.fixed_rows::<4>(0) + e.a.tr_mul(&pc);
            let kk = -rux / ruu;
            let kf = -ru / ruu;
            let pn = q + e.a.tr_mul(&pa) + rux.tr_mul(&kk);
            p = (pn + pn.transpose()) * 0.5;
            pv = qx + rux.transpose() * kf;
            self.gains[k] = kk;
            self.kff[k] = kf;
            self.pmat[k] = p;
            self.pvec[k] = pv;
        }
        let sol = &mut self.qp_sol;
        let mut dx = ocp.x0 - self.x[0];
        for k in 0..n {
            let e = &self.evals[k];
            let (du, lam, dx_next) = kernel::forward(
                &self.gains[k],
                &Vector1::new(self.kff[k]),
                &self.pmat[k],
                &self.pvec[k],
                &e.a,
                &e.b,
                &(e.x_end - self.x[k + 1]),
                &dx,
            );
            sol.x[k] = dx;
            sol.u[k] = du;
            sol.lam[k] = lam;
            dx = dx_next;
        }
        sol.x[n] = dx;
        sol.lam[n] = self.pmat[n] * dx + self.pvec[n];
        !dx.iter().any(|v| !v.is_finite())
    }

    /// True when the step in `qp_sol` keeps every bound of the QP (inputs, node states).
    fn step_within_bounds(&self) -> bool {
        let ocp = &self.ocp;
        let n = ocp.n;
        let (tl, th) = ocp.terminal_bounds();
        let tol = 1e-9;
        for k in 0..n {
            let u = self.u[k] + self.qp_sol.u[k][0];
            if u > ocp.u_hi + tol || u < ocp.u_lo - tol {
                return false;
            }
        }
        for k in 1..=n {
            let x = self.x[k] + self.qp_sol.x[k];
            let (lo, hi) = if k == n {
                (tl, th)
            } else {
                (ocp.x_lo, ocp.x_hi)
            };
            for i in 0..4 {
                if x[i] > hi[i] + tol || x[i] < lo[i] - tol {
                    return false;
                }
            }
        }
        true
    }

    /// Inertia correction (Waechter & Biegler 2006, sec. 3.1): try `delta = 0`, else start
    /// from `max(delta_min, delta_last / 3)` (or `delta_0`) and grow by 8 (100 the first
    /// time) until every Riccati pivot is positive. Returns the `delta` used, leaving the
    /// equality-constrained step in `qp_sol`, or `None` if no finite `delta` worked.
    fn inertia_step(&mut self, base: f64) -> Option<f64> {
        if self.riccati_newton(base) {
            return Some(0.0);
        }
        let (d0, dmin, dmax) = (self.settings.delta_init, 1e-20, 1e40);
        let mut delta = if self.delta_last == 0.0 {
            d0
        } else {
            (self.delta_last / 3.0).max(dmin)
        };
        loop {
            self.n_clipped += 1;
            if self.riccati_newton(base + delta) {
                self.delta_last = delta;
                return Some(delta);
            }
            delta *= if self.delta_last == 0.0 { 100.0 } else { 8.0 };
            if delta > dmax {
                return None;
            }
        }
    }

    /// Run the SQP from the current iterate. `log` receives one line per iteration.
    pub fn solve(&mut self, mut log: impl FnMut(&IterLog)) -> SqpResult {
        let start = Instant::now();
        let n = self.ocp.n;
        let mut penalty: f64 = 0.0;
        let mut rho: f64 = 0.0;
        let mut step = 1.0;
        let mut qp_its = 0usize;
        let (mut f, mut c1, mut cinf) = self.evaluate();
        let mut v1 = self.ocp.bound_violation(&self.x);
        self.filter.clear();
        let theta_max = 1e4 * (c1 + v1).max(1.0);
        let theta_min = 1e-4 * (c1 + v1).max(1.0);
        let mut it = 0usize;
        let (mut last_reg, mut last_full_qp) = (0.0, false);
        let finish = |status, it, qp_its, f, kkt| SqpResult {
            status,
            iterations: it,
            qp_iterations: qp_its,
            solve_time: start.elapsed(),
            cost: f,
            kkt,
        };
        loop {
            let kkt = self.kkt(cinf);
            log(&IterLog {
                iter: it,
                cost: f,
                infeasibility: cinf,
                step,
                kkt,
                qp_iterations: qp_its,
                penalty,
                clipped_stages: self.n_clipped,
                projected_stages: self.n_projected,
                regularization: last_reg,
                full_qp: last_full_qp,
            });
            if !f.is_finite() || !kkt.max().is_finite() {
                return finish(SqpStatus::NumericalError, it, qp_its, f, kkt);
            }
            if kkt.max() <= self.settings.kkt_tol {
                return finish(SqpStatus::Solved, it, qp_its, f, kkt);
            }
            if self.settings.stop_when_feasible && kkt.feasibility <= self.settings.kkt_tol {
                return finish(SqpStatus::Feasible, it, qp_its, f, kkt);
            }
            if it >= self.settings.max_iter {
                return finish(SqpStatus::MaxIterations, it, qp_its, f, kkt);
            }
            if let Some(tl) = self.settings.time_limit {
                if start.elapsed() >= tl {
                    return finish(SqpStatus::TimeLimit, it, qp_its, f, kkt);
                }
            }
            self.project_all =
                self.settings.project_cost_to_go && kkt.max() > self.settings.exact_below_kkt;
            // Inertia mode: the equality-constrained Newton step by one Riccati recursion;
            // the full QP (with the same regularised Hessian) only when it leaves a bound.
            let mut need_qp = true;
            let mut reg = rho;
            if self.settings.convexification == Convexification::Inertia {
                self.n_clipped = 0;
                self.n_projected = 0;
                self.project_all = false;
                match self.inertia_step(rho) {
                    Some(d) => {
                        reg = rho + d;
                        need_qp = !self.step_within_bounds();
                    }
                    None => return finish(SqpStatus::QpFailed, it, qp_its, f, kkt),
                }
            }
            if need_qp {
                // A failed subproblem (numerical trouble) is retried with a stiffer proximal
                // term and the cost-to-go projection, which improve its conditioning; an
                // infeasible one ends the solve.
                let mut attempt = 0;
                let soft_qp =
                    self.settings.soft_state_l1 > 0.0 && self.settings.retry_infeasible_qp;
                loop {
                    self.build_qp(reg);
                    // (Element-wise: the derived `clone_from` would allocate.)
                    self.qp_warm.x.copy_from_slice(&self.qp_sol.x);
                    self.qp_warm.u.copy_from_slice(&self.qp_sol.u);
                    self.qp_warm.lam.copy_from_slice(&self.qp_sol.lam);
                    let info =
                        self.qp_solver
                            .solve(&self.qp, Some(&self.qp_warm), &mut self.qp_sol);
                    qp_its += info.iterations;
                    match info.status {
                        QpStatus::Solved => break,
                        // With every state bound softened the subproblem is feasible (only
                        // the dynamics and the input boxes are hard), so an infeasibility
                        // report is numerical trouble, retried like it.
                        QpStatus::Infeasible if !(soft_qp && attempt < 4) => {
                            return finish(SqpStatus::QpInfeasible, it, qp_its, f, kkt)
                        }
                        _ if attempt < 4 => {
                            attempt += 1;
                            rho = (rho * 10.0).max(self.settings.prox_min.max(1e-2));
                            reg = reg.max(rho);
                            self.project_all = true;
                        }
                        _ => return finish(SqpStatus::QpFailed, it, qp_its, f, kkt),
                    }
                }
                for k in 0..=n {
                    let d = self.pmat[k] * self.qp_sol.x[k];
                    self.qp_sol.lam[k] += d;
                }
            }
            (last_reg, last_full_qp) = (reg, need_qp);
            let use_rollout = self.settings.feedback_rollout
                && c1 + v1 <= self.settings.rollout_below_infeasibility;
            let lam_max = self.qp_sol.lam.iter().map(|l| l.amax()).fold(0.0, f64::max);
            if penalty < 1.1 * lam_max {
                penalty = 1.5 * lam_max + 1e-3;
            }
            // Directional derivative of the merit along the step.
            let mut df = 0.0;
            for k in 0..n {
                let e = &self.evals[k];
                df += e.grad.fixed_rows::<4>(0).dot(&self.qp_sol.x[k])
                    + e.grad[4] * self.qp_sol.u[k][0];
            }
            df += self
                .ocp
                .terminal_cost
                .grad_x(&self.x[n])
                .dot(&self.qp_sol.x[n]);
            for k in 0..=n {
                self.xt[k] = self.x[k] + self.qp_sol.x[k];
            }
            let v1_lin = self.ocp.bound_violation(&self.xt);
            let dphi = df - penalty * c1 - penalty * (v1 - v1_lin);
            let phi0 = f + penalty * (c1 + v1);
            let th0 = c1 + v1;
            let filter_mode = self.settings.globalization == Globalization::Filter;
            // Filter (Waechter & Biegler 2005, without restoration phase): a trial is
            // acceptable if no filter entry dominates it and it improves on the current point
            // in infeasibility or cost; with small infeasibility and a descent direction for
            // the cost (switching condition) the cost must satisfy Armijo instead.
            let (gth, gf) = (1e-5, 1e-5);
            let armijo = self.settings.armijo;
            let switching = df < 0.0 && (-df) > 1e-4 * th0.max(1e-300).powf(1.1);
            let accept = |ft: f64, tht: f64, t: f64, filter: &[(f64, f64)]| -> (bool, bool) {
                if !(ft.is_finite() && tht.is_finite()) {
                    return (false, false);
                }
                if filter_mode {
                    if tht > theta_max {
                        return (false, false);
                    }
                    if filter
                        .iter()
                        .any(|&(tj, fj)| !(tht < (1.0 - gth) * tj || ft < fj - gf * tj))
                    {
                        return (false, false);
                    }
                    if switching && th0 <= theta_min {
                        (ft <= f + armijo * t * df, false)
                    } else {
                        (tht <= (1.0 - gth) * th0 || ft <= f - gf * th0, true)
                    }
                } else {
                    let phit = ft + penalty * tht;
                    (phit <= phi0 + armijo * t * dphi.min(0.0), false)
                }
            };
            let monotone = self.settings.monotone_bounds;
            let bounds_ok = |vt: f64| !monotone || vt <= v1 * (1.0 + 1e-9) + 1e-12;
            let mut t = 1.0;
            let mut augment = false;
            let accepted = loop {
                if use_rollout {
                    let (fr, vr) = self.rollout_trial(t);
                    let (ok, aug) = if bounds_ok(vr) {
                        accept(fr, vr, t, &self.filter)
                    } else {
                        (false, false)
                    };
                    if ok {
                        augment = aug;
                        std::mem::swap(&mut self.xt, &mut self.xr);
                        std::mem::swap(&mut self.ut, &mut self.ur);
                        break true;
                    }
                }
                for k in 0..=n {
                    self.xt[k] = self.x[k] + self.qp_sol.x[k] * t;
                }
                for k in 0..n {
                    self.ut[k] = self.u[k] + self.qp_sol.u[k][0] * t;
                }
                self.xt[0] = self.ocp.x0;
                for uk in self.ut.iter_mut() {
                    *uk = uk.clamp(self.ocp.u_lo, self.ocp.u_hi);
                }
                let (ft, ct1, _) = self.ocp.cost_and_defects(&self.xt, &self.ut);
                let vt = self.ocp.bound_violation(&self.xt);
                let tht = ct1 + vt;
                let (ok, aug) = if bounds_ok(vt) {
                    accept(ft, tht, t, &self.filter)
                } else {
                    (false, false)
                };
                if ok {
                    augment = aug;
                    break true;
                }
                // Accept tiny steps near convergence where rounding dominates.
                let phit = ft + penalty * tht;
                if (phit - phi0).abs() <= 1e-12 * phi0.abs().max(1.0)
                    && dphi.abs() <= 1e-9 * phi0.abs().max(1.0)
                {
                    break true;
                }
                t *= self.settings.backtrack;
                if t < self.settings.min_step {
                    break false;
                }
            };
            if augment {
                self.filter.push(((1.0 - gth) * th0, f - gf * th0));
            }
            if !accepted {
                return finish(SqpStatus::LineSearchFailed, it, qp_its, f, kkt);
            }
            std::mem::swap(&mut self.x, &mut self.xt);
            std::mem::swap(&mut self.u, &mut self.ut);
            for k in 0..=n {
                let l = self.lam[k];
                self.lam[k] = l + (self.qp_sol.lam[k] - l) * t;
            }
            step = t;
            // Proximal (Levenberg-Marquardt) weight: relax after full steps, stiffen after
            // backtracking, only when enabled.
            let pm = self.settings.prox_min;
            if pm > 0.0 {
                rho = if t == 1.0 {
                    rho / 4.0
                } else {
                    (rho * 4.0).max(pm)
                };
                if rho < 1e-3 * pm {
                    rho = 0.0;
                }
            }
            it += 1;
            (f, c1, cinf) = self.evaluate();
            v1 = self.ocp.bound_violation(&self.x);
        }
    }
}

/// State bounds of the QP in deviation variables: hard when `l1` is zero, otherwise soft
/// with an exact l1 penalty (so a QP linearised at an infeasible guess stays feasible).
fn soften(
    x_lo: &mut Vector4<f64>,
    x_hi: &mut Vector4<f64>,
    soft: &mut crate::qp::SoftBounds<4>,
    lo: &Vector4<f64>,
    hi: &Vector4<f64>,
    x: &State,
    l1: f64,
) {
    if l1 > 0.0 {
        *x_lo = Vector4::repeat(f64::NEG_INFINITY);
        *x_hi = Vector4::repeat(f64::INFINITY);
        soft.lo = lo - x;
        soft.hi = hi - x;
        for i in 0..4 {
            soft.l1[i] = if lo[i].is_finite() || hi[i].is_finite() {
                l1
            } else {
                0.0
            };
            soft.l2[i] = 0.0;
        }
    } else {
        *x_lo = lo - x;
        *x_hi = hi - x;
        *soft = crate::qp::SoftBounds::none();
    }
}

/// Make a symmetric 5 x 5 block positive definite with smallest eigenvalue `min_eig`,
/// leaving it untouched when it already is.
pub fn convexify(h: &Matrix5, min_eig: f64) -> Matrix5 {
    let hs = (h + h.transpose()) * 0.5;
    let shifted = hs - Matrix5::identity() * min_eig;
    if shifted.cholesky().is_some() {
        return hs;
    }
    let eig = SymmetricEigen::new(hs);
    let d = eig.eigenvalues.map(|l| l.max(min_eig));
    eig.eigenvectors * Matrix5::from_diagonal(&d) * eig.eigenvectors.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convexify_clips_only_indefinite_blocks() {
        let mut h = Matrix5::identity();
        assert_eq!(convexify(&h, 1e-4), h);
        h[(0, 0)] = -3.0;
        h[(0, 1)] = 0.5;
        h[(1, 0)] = 0.5;
        let c = convexify(&h, 1e-4);
        let e = SymmetricEigen::new(c).eigenvalues;
        assert!(e.min() >= 1e-4 - 1e-12);
        // The positive eigenpairs are kept.
        let e0 = SymmetricEigen::new(h).eigenvalues;
        let mut kept: Vec<f64> = e0.iter().copied().filter(|&l| l > 0.0).collect();
        let mut got: Vec<f64> = e.iter().copied().filter(|&l| l > 1e-3).collect();
        kept.sort_by(f64::total_cmp);
        got.sort_by(f64::total_cmp);
        for (a, b) in kept.iter().zip(&got) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}
