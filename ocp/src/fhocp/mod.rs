//! The report's finite-horizon swing-up problem (section 12) and its variants, solved by the
//! multiple-shooting SQP of [`crate::nlp`].
//!
//! - [`Problem`]: the problem as data (TOML, validated; defaults = the report's problem).
//! - [`solve`]: one SQP solve from an [`Init`] (zero, alpha ramp, or a saved trajectory)
//!   with any QP backend, cold starts through a horizon continuation
//!   ([`continuation_intervals`]); [`solve_default`] uses [`NativeWithFallback`].
//! - [`multistart`]: several initial guesses solved in parallel (rayon), best kept.
//! - [`min_time`](min_time()): the free-final-time variant by a square-root-law search on the
//!   horizon ([`mod@min_time`]); [`min_time_bisection`], the plain bisection, is its
//!   independent check.
//! - [`Replanner`]: warm re-solves from any state with a deadline, from the current plan
//!   shifted or the nearest node of a [`PlanLibrary`] ([`replan`], [`library`]): the API of a
//!   planner beside the loop.
//! - [`sweep`]: families over plant parameters and problem keys, solved in parallel, each
//!   point warm-started from a solved neighbour ([`sweep::solve_grid`]).
//! - [`Trajectory`]: the output file (schema in [`trajectory`]; exports to CSV, NumPy and
//!   MATLAB in [`export`]), with [`Trajectory::load`], [`Trajectory::voltage_at`], [`Trajectory::state_at`] for replay
//!   and tracking.
//!
//! Substep bounds: the QP carries box bounds on the nodes only (its state bounds are per
//! stage and cannot express a constraint on an RK4 substep state, which is a nonlinear
//! function of `(x_k, u_k)`). `|theta| <= theta_max` is therefore imposed at the nodes,
//! checked on the re-simulation ([`Trajectory::resim`]`.max_abs_theta`), and when that
//! exceeds it, [`solve`] tightens the node bound by 1.2 x the excess and continues (a
//! back-off; the reported KKT residuals are then those of the tightened problem). On the
//! report's problem no bound is active and the back-off never runs.
//!
//! **Speed.** The cold solves are dominated by the interval sensitivities
//! (`eval_interval`) and the line search's simulations, not by the QP. Two changes cut the
//! cost of every iteration and were adopted: one `sin_cos` per RK4 substep
//! ([`crate::nlp::kernel::sin_cos_shift`]) with structured stage products, and the
//! continuation's short problem on a coarse integrator ([`continuation_problem`]). The SQP's
//! path from these cold starts is sensitive to small changes (iteration counts move by about
//! 10 % with any of them), so changes that only moved the path (tolerances, inertia and
//! line-search constants, the active set first) were not adopted. The figures, the profile
//! and what was tried, from an earlier state: `docs/benchmarks.md`, "Figures from the code
//! comments".

pub mod export;
pub mod library;
pub mod min_time;
pub mod problem;
pub mod replan;
pub mod sweep;
pub mod trajectory;

pub use crate::qp::NativeWithFallback;
pub use export::Format;
pub use library::{Frame, LibraryError, Metric, MetricError, Neighbour, PlanLibrary};
pub use min_time::{min_time, min_time_search, SearchStep};
pub use problem::{MinTime, Problem, ProblemError, TerminalWeights, Weights, REPORT_THETA_MAX_DEG};
pub use replan::{
    ReplanError, ReplanOutcome, ReplanSettings, ReplanStatus, Replanner, Request, Start, StartUsed,
};
pub use trajectory::{Resim, Trajectory, TrajectoryError, TrajectoryProblem};

use crate::nlp::{IterLog, MsOcp, Sqp, SqpError, SqpSettings, SqpStatus};
use crate::qp::QpSolver;
use nalgebra::Vector4;
use qube_plant::{Params, State};
use rayon::prelude::*;
use std::time::Instant;

/// Errors of the FHOCP layer (bad input; non-convergence is a status in the trajectory).
#[derive(Debug, thiserror::Error)]
pub enum FhocpError {
    /// The SQP problem or settings are invalid.
    #[error(transparent)]
    Sqp(#[from] SqpError),
    /// The initial guess cannot be used (wrong size, unreadable trajectory file).
    #[error("initial-guess trajectory: {0}")]
    Guess(String),
    /// The minimum-time search cannot start (bad bracket, infeasible `t_hi`).
    #[error("minimum time: {0}")]
    MinTime(String),
}

/// Initial guess of a solve.
#[derive(Debug, Clone, PartialEq)]
pub enum Init {
    /// All nodes at `x0`, zero voltage.
    Zero,
    /// `alpha` ramping linearly from `x0` to the target over the horizon (with the matching
    /// constant `alpha_dot`), zero voltage: an infeasible but informative multiple-shooting
    /// guess.
    Ramp,
    /// Nodes and inputs from a saved trajectory (resampled in time when the grids differ).
    Trajectory(Box<Trajectory>),
    /// Explicit nodes and inputs.
    Guess {
        /// Shooting nodes, `intervals + 1` of them.
        x: Vec<State>,
        /// Voltages \[V\], `intervals` of them.
        u: Vec<f64>,
    },
}

impl Init {
    /// The `init` label written into the trajectory file (`zero`, `ramp`, `file:<path>`, ...).
    pub fn label(&self) -> String {
        match self {
            Init::Zero => "zero".into(),
            Init::Ramp => "ramp".into(),
            Init::Trajectory(_) => "file".into(),
            Init::Guess { .. } => "guess".into(),
        }
    }
}

/// Nodes and inputs of an initial guess for `problem`.
pub fn initial_guess(problem: &Problem, init: &Init) -> Result<(Vec<State>, Vec<f64>), FhocpError> {
    let n = problem.intervals;
    let x0 = Vector4::from(problem.x0);
    let target = Vector4::from(problem.target);
    let tnode = |k: usize| k as f64 * problem.dt();
    Ok(match init {
        Init::Zero => (vec![x0; n + 1], vec![0.0; n]),
        Init::Ramp => {
            let rate = (target[1] - x0[1]) / problem.horizon;
            let x = (0..=n)
                .map(|k| {
                    let mut xk = x0;
                    xk[1] = x0[1] + rate * tnode(k);
                    xk[3] = rate;
                    xk
                })
                .collect();
            (x, vec![0.0; n])
        }
        Init::Trajectory(tr) => {
            tr.check().map_err(|e| FhocpError::Guess(e.to_string()))?;
            if tr.u.len() == n && (tr.dt - problem.dt()).abs() <= 1e-12 * problem.dt() {
                (
                    tr.x.iter().map(|v| Vector4::from(*v)).collect(),
                    tr.u.clone(),
                )
            } else {
                let scale = tr.horizon() / problem.horizon;
                let x = (0..=n)
                    .map(|k| Vector4::from(tr.state_at(tnode(k) * scale)))
                    .collect();
                let u = (0..n)
                    .map(|k| tr.voltage_at((tnode(k) + 0.5 * problem.dt()) * scale))
                    .collect();
                (x, u)
            }
        }
        Init::Guess { x, u } => {
            if x.len() != n + 1 || u.len() != n {
                return Err(FhocpError::Guess(format!(
                    "{} nodes and {} inputs, expected {} and {}",
                    x.len(),
                    u.len(),
                    n + 1,
                    n
                )));
            }
            (x.clone(), u.clone())
        }
    })
}

/// Re-simulate `u` from `x0` on the substep grid.
pub fn resimulate(ocp: &MsOcp, u: &[f64]) -> Resim {
    let m = ocp.spec.substeps;
    let mut r = Resim {
        dt: ocp.spec.h,
        t: Vec::with_capacity(u.len() * m + 1),
        u: Vec::with_capacity(u.len() * m),
        x: Vec::with_capacity(u.len() * m + 1),
        max_abs_theta: 0.0,
        max_abs_voltage: 0.0,
    };
    resimulate_into(ocp, u, m, None, &mut r);
    r
}

/// Re-simulate `u` from `x0` with `substeps` RK4 steps per control interval into `out`
/// (its vectors are refilled in place: no allocation within their capacity). With
/// `nodes = Some(x)` every interval starts from its node `x_k` instead of where the previous
/// one ended (the plan's fine grid without the open-loop drift: see
/// [`replan`]).
pub fn resimulate_into(
    ocp: &MsOcp,
    u: &[f64],
    substeps: usize,
    nodes: Option<&[State]>,
    out: &mut Resim,
) {
    let m = substeps.max(1);
    let h = ocp.spec.h * ocp.spec.substeps as f64 / m as f64;
    let mut x = ocp.x0;
    out.dt = h;
    out.t.clear();
    out.u.clear();
    out.x.clear();
    out.t.push(0.0);
    out.x.push([x[0], x[1], x[2], x[3]]);
    let (mut th, mut v) = (x[0].abs(), 0.0f64);
    for (k, &uk) in u.iter().enumerate() {
        if let Some(nodes) = nodes {
            x = nodes[k];
        }
        for _ in 0..m {
            x = crate::nlp::shooting::rk4(&ocp.model, &x, uk, h);
            out.t.push(out.x.len() as f64 * h);
            out.x.push([x[0], x[1], x[2], x[3]]);
            out.u.push(uk);
            th = th.max(x[0].abs());
        }
        v = v.max(uk.abs());
    }
    out.max_abs_theta = th;
    out.max_abs_voltage = v;
}

/// Substep back-off: the QP bounds theta at the nodes only; while the re-simulation (with
/// `substeps` RK4 steps per interval, into `resim`; from the nodes when `from_nodes`, see
/// [`resimulate_into`]) exceeds `theta_max` between nodes, tighten the node bound by 1.2 x
/// the excess and continue from the current iterate (at most 4 times). `res` is the last
/// solve's result, updated; `iterations` counts the extra ones.
#[allow(clippy::too_many_arguments)]
pub fn back_off<S: QpSolver<4, 1>>(
    sqp: &mut Sqp<S>,
    theta_max: f64,
    substeps: usize,
    from_nodes: bool,
    resim: &mut Resim,
    res: &mut crate::nlp::SqpResult,
    iterations: &mut usize,
    log: &mut impl FnMut(&IterLog),
) {
    let th = theta_max;
    let resim_of = |sqp: &Sqp<S>, resim: &mut Resim| {
        let nodes = from_nodes.then(|| sqp.x());
        resimulate_into(&sqp.ocp, sqp.u(), substeps, nodes, resim);
    };
    resim_of(sqp, resim);
    for _ in 0..4 {
        let excess = resim.max_abs_theta - th;
        let converged = matches!(res.status, SqpStatus::Solved | SqpStatus::Feasible);
        if !(excess > 1e-9 && th.is_finite() && converged) {
            break;
        }
        let tight = (sqp.ocp.x_hi[0] - 1.2 * excess).max(0.5 * th);
        sqp.ocp.x_hi[0] = tight;
        sqp.ocp.x_lo[0] = -tight;
        *res = sqp.solve(&mut *log);
        *iterations += res.iterations;
        resim_of(sqp, resim);
    }
}

/// Fraction of the horizon solved first by the horizon continuation of [`solve`]
/// (see [`continuation_intervals`]).
pub const CONTINUATION_FRACTION: f64 = 0.38;

/// Intervals of the short-horizon problem the continuation of [`solve`] solves first, or
/// `None` when it does not apply: only for the uninformative cold starts ([`Init::Zero`],
/// [`Init::Ramp`]), and when the target is an equilibrium with zero voltage (so the short
/// solution followed by the target held is a defect-free full-horizon guess, which also
/// meets a terminal equality `x_N = target`: the short problem keeps the terminal cost and
/// drops the equality, [`continuation_problem`]). With the terminal equality on the
/// report's problem the continuation gives about the same optimum (ramp and zero alike)
/// where the full horizon from the ramp ends in a many-swing local optimum.
///
/// Why: on the report's problem the optimal swing-up arrives after ~1.8 s and then holds the
/// equilibrium; solved on the whole 5 s horizon from a zero or ramp guess, a local method has
/// room to pump slowly and lands in many-swing local optima (the reference IPOPT too).
/// Solving the first `0.38 T` (1.9 s) first forces an early arrival; the final cost is flat
/// in the short horizon on a plateau around that fraction and worse on either side (the
/// figures: `docs/benchmarks.md`, "Figures from the code comments").
pub fn continuation_intervals(problem: &Problem, params: &Params, init: &Init) -> Option<usize> {
    if !matches!(init, Init::Zero | Init::Ramp) {
        return None;
    }
    let target = Vector4::from(problem.target);
    let model = qube_plant::Model::new(params);
    if model.f(&target, 0.0).amax() > 1e-9 || target == Vector4::from(problem.x0) {
        return None;
    }
    let n1 = (CONTINUATION_FRACTION * problem.intervals as f64).round() as usize;
    (n1 >= 10 && n1 < problem.intervals).then_some(n1)
}

/// Longest RK4 substep of the continuation's short problem ([`continuation_problem`]).
pub const CONTINUATION_SUBSTEP_S: f64 = 5e-3;

/// The short problem the horizon continuation of [`solve`] solves first: the first `n1`
/// intervals of `problem` (same node cost, terminal cost at `t = n1 dt`, no terminal
/// equality, an arm bound no tighter than the report's 120 deg), integrated with
/// the fewest RK4 substeps per interval that keep each substep within
/// [`CONTINUATION_SUBSTEP_S`] (never more than `problem.substeps`). With the cost summed on
/// the substeps, its running weights are scaled by `substeps / coarse substeps` so that the
/// sum approximates the same integral.
///
/// Why coarse: the short solution is only the initial guess of the full problem, which is
/// then solved on its own exact integrator; it needs the right swing-up, not the last digit.
/// On the report's problem (20 ms intervals: 4 substeps of 5 ms instead of 10 of 2 ms) the
/// short problem's optimum moves in its fifth digit and the full solve from it converges in
/// the same iterations to the same optimum, while each short iteration costs about 40 % of
/// an exact one; 3 substeps are little faster, 2 take many more iterations from zero, 1
/// finds a worse optimum.
///
/// Why the arm bound is relaxed to 120 deg: a tighter bound active along the short
/// problem's early iterates (from the ramp, the first feedback rollouts swing the arm far
/// out) is left to the full problem, which then starts from a swing-up that already exists.
/// Kept, a tight bound (30 or 50 deg) gave worse optima or a failed line search; dropped
/// altogether, a tight voltage bound let the short optimum swing the arm past 120 deg, which
/// the full problem must undo. The figures of both: `docs/benchmarks.md`, "Figures from the
/// code comments".
pub fn continuation_problem(problem: &Problem, n1: usize) -> Problem {
    let dt = problem.dt();
    Problem {
        intervals: n1,
        horizon: n1 as f64 * dt,
        terminal_constraint: false,
        theta_max_deg: problem.theta_max_deg.max(REPORT_THETA_MAX_DEG),
        ..coarsened(problem, CONTINUATION_SUBSTEP_S)
    }
}

/// `problem` on the fewest RK4 substeps per interval that keep each within `max_substep`
/// seconds (never more than `problem.substeps`, at least one); a cost summed on the
/// substeps has its running weights scaled by `substeps / coarse substeps` so that the sum
/// approximates the same integral.
pub fn coarsened(problem: &Problem, max_substep: f64) -> Problem {
    let dt = problem.dt();
    let coarse = ((dt / max_substep) * (1.0 - 1e-9))
        .ceil()
        .clamp(1.0, problem.substeps as f64) as usize;
    let mut p = Problem {
        substeps: coarse,
        ..problem.clone()
    };
    if problem.cost_on_substeps && coarse != problem.substeps {
        let r = problem.substeps as f64 / coarse as f64;
        let w = &mut p.weights;
        for v in [
            &mut w.theta,
            &mut w.alpha,
            &mut w.theta_dot,
            &mut w.alpha_dot,
            &mut w.voltage,
        ] {
            *v *= r;
        }
    }
    p
}

/// Solve `problem` from `init` with the QP backend `qp`. `log` receives every SQP iteration
/// (of the continuation's short problem first, if any).
///
/// Cold starts go through a horizon continuation when [`continuation_intervals`] applies
/// and `continuation` is true: the first `n1` intervals are solved from the first `n1`
/// nodes of the guess on a coarser integrator ([`continuation_problem`]), then the full
/// problem from that solution followed by the target held with zero voltage. The reported iterations
/// and time cover both solves.
pub fn solve<S: QpSolver<4, 1>>(
    problem: &Problem,
    params: &Params,
    init: &Init,
    settings: SqpSettings,
    qp: S,
    log: impl FnMut(&IterLog),
) -> Result<Trajectory, FhocpError> {
    solve_with(problem, params, init, settings, true, qp, log)
}

/// [`solve`] with the horizon continuation switchable.
pub fn solve_with<S: QpSolver<4, 1>>(
    problem: &Problem,
    params: &Params,
    init: &Init,
    settings: SqpSettings,
    continuation: bool,
    qp: S,
    log: impl FnMut(&IterLog),
) -> Result<Trajectory, FhocpError> {
    solve_keeping(problem, params, init, settings, continuation, qp, log).map(|(tr, _)| tr)
}

/// [`solve_with`], returning the solver too: its multipliers ([`Sqp::lam`]) and workspace
/// start the solves of neighbouring problems ([`Sqp::solve_from`], [`sweep`]).
pub fn solve_keeping<S: QpSolver<4, 1>>(
    problem: &Problem,
    params: &Params,
    init: &Init,
    settings: SqpSettings,
    continuation: bool,
    mut qp: S,
    mut log: impl FnMut(&IterLog),
) -> Result<(Trajectory, Sqp<S>), FhocpError> {
    let t0 = Instant::now();
    let (mut x, mut u) = initial_guess(problem, init)?;
    let mut iterations = 0;
    let n1 = if continuation {
        continuation_intervals(problem, params, init)
    } else {
        None
    };
    if let Some(n1) = n1 {
        let short = continuation_problem(problem, n1);
        let mut sqp = Sqp::new(short.ocp(params), settings, qp)?;
        sqp.set_guess(&x[..=n1], &u[..n1], None)?;
        let res = sqp.solve(&mut log);
        iterations += res.iterations;
        if res.cost.is_finite() && sqp.x().iter().all(|v| v.iter().all(|c| c.is_finite())) {
            let target = Vector4::from(problem.target);
            x[..=n1].copy_from_slice(sqp.x());
            u[..n1].copy_from_slice(sqp.u());
            x[n1 + 1..].iter_mut().for_each(|v| *v = target);
            u[n1..].iter_mut().for_each(|v| *v = 0.0);
        }
        qp = sqp.into_qp_solver();
    }
    let ocp = problem.ocp(params);
    let mut sqp = Sqp::new(ocp, settings, qp)?;
    sqp.set_guess(&x, &u, None)?;
    let res = sqp.solve(&mut log);
    iterations += res.iterations;
    let mut tr = finish_solve(&mut sqp, res, problem, params, iterations, t0, log);
    tr.init = init.label();
    Ok((tr, sqp))
}

/// The trajectory of a solve that ended in `sqp` with `res`: the substep back-off
/// ([`back_off`], on the problem's own integrator), then [`trajectory_of`] with the
/// iterations (`iterations` before the back-off's are added) and the wall time since `t0`
/// (`init` to be set by the caller). The tail every FHOCP solve shares, cold
/// ([`solve_keeping`]) or warm from a neighbour ([`sweep`]).
pub fn finish_solve<S: QpSolver<4, 1>>(
    sqp: &mut Sqp<S>,
    mut res: crate::nlp::SqpResult,
    problem: &Problem,
    params: &Params,
    mut iterations: usize,
    t0: Instant,
    mut log: impl FnMut(&IterLog),
) -> Trajectory {
    let th = problem.theta_max_deg.to_radians();
    let m = sqp.ocp.spec.substeps;
    let mut resim = resimulate(&sqp.ocp, sqp.u());
    back_off(
        sqp,
        th,
        m,
        false,
        &mut resim,
        &mut res,
        &mut iterations,
        &mut log,
    );
    let mut tr = trajectory_of(sqp, &res, resim, problem, params);
    tr.iterations = iterations;
    tr.solve_time_s = t0.elapsed().as_secs_f64();
    tr
}

/// The trajectory of the solver's current iterate (`iterations`, `solve_time_s`, `init` to
/// be set by the caller).
pub fn trajectory_of<S: QpSolver<4, 1>>(
    sqp: &Sqp<S>,
    res: &crate::nlp::SqpResult,
    resim: Resim,
    problem: &Problem,
    params: &Params,
) -> Trajectory {
    Trajectory {
        status: res.status,
        iterations: res.iterations,
        solve_time_s: res.solve_time.as_secs_f64(),
        cost: res.cost,
        kkt: res.kkt,
        init: String::new(),
        qp_solver: sqp.qp_solver.name().to_string(),
        min_time_s: None,
        dt: problem.dt(),
        t: (0..=problem.intervals)
            .map(|k| k as f64 * problem.dt())
            .collect(),
        u: sqp.u().to_vec(),
        x: sqp.x().iter().map(|v| [v[0], v[1], v[2], v[3]]).collect(),
        resim,
        params: *params,
        problem: problem.clone(),
    }
}

/// [`solve`] with the default QP backend, [`NativeWithFallback`]: the native Riccati IPM
/// (solves every subproblem of the report's problem from the cold starts, and is the fast
/// one), with Clarabel re-solving any subproblem the native solver does not report `Solved`.
///
/// The report's swing-up (section 12) on a 3 s horizon of 100 intervals, from hanging at rest
/// to upright under `|V| <= 10 V`, `|theta| <= 120 deg`:
///
/// ```
/// use qube_ocp::fhocp::{solve_default, Init, Problem};
/// use qube_ocp::nlp::{SqpSettings, SqpStatus};
/// use std::f64::consts::PI;
/// let problem = Problem { horizon: 3.0, intervals: 100, ..Problem::default() };
/// let params = qube_plant::Params::default();
/// let tr = solve_default(&problem, &params, &Init::Ramp, SqpSettings::default(), |_| {})
///     .unwrap();
/// assert_eq!(tr.status, SqpStatus::Solved);
/// assert!(tr.kkt.max() <= SqpSettings::default().kkt_tol);
/// // The re-simulation with the inputs held keeps the bounds and ends upright.
/// assert!(tr.resim.max_abs_voltage <= 10.0 + 1e-9);
/// assert!(tr.resim.max_abs_theta.to_degrees() <= 120.0 + 0.5);
/// let x_end = tr.resim.x.last().unwrap();
/// assert!((x_end[1] - PI).abs() < 0.1, "alpha(T) = {}", x_end[1]);
/// ```
pub fn solve_default(
    problem: &Problem,
    params: &Params,
    init: &Init,
    settings: SqpSettings,
    log: impl FnMut(&IterLog),
) -> Result<Trajectory, FhocpError> {
    solve(
        problem,
        params,
        init,
        settings,
        NativeWithFallback::new(problem.intervals),
        log,
    )
}

/// The `i`-th guess of a multi-start, deterministic: 0 = zero, 1 = ramp, 2..=7 = alpha
/// ramps that reach the target early (at 70, 50, 60, 80, 40, 30 % of the horizon) and hold
/// it, from 8 on pumping-voltage rollouts at frequencies around the pendulum's natural one.
/// On the report's problem the 70 % ramp (i = 2) reaches a better local optimum (2680.1)
/// than the reference's 2753.55.
pub fn multistart_guess(problem: &Problem, params: &Params, i: usize) -> Result<Init, FhocpError> {
    const FRACS: [f64; 6] = [0.7, 0.5, 0.6, 0.8, 0.4, 0.3];
    const FREQS: [f64; 6] = [2.5, 2.2, 2.8, 2.0, 3.0, 2.4];
    let n = problem.intervals;
    Ok(match i {
        0 => Init::Zero,
        1 => Init::Ramp,
        2..=7 => {
            let frac = FRACS[i - 2];
            let x0 = Vector4::from(problem.x0);
            let target = Vector4::from(problem.target);
            let tr = frac * problem.horizon;
            let rate = (target[1] - x0[1]) / tr;
            let x = (0..=n)
                .map(|k| {
                    let t = k as f64 * problem.dt();
                    let mut xk = x0;
                    if t < tr {
                        xk[1] = x0[1] + rate * t;
                        xk[3] = rate;
                    } else {
                        xk[1] = target[1];
                    }
                    xk
                })
                .collect();
            Init::Guess { x, u: vec![0.0; n] }
        }
        _ => {
            // A pumping voltage rolled out through the model (a feasible guess).
            let ocp = problem.ocp(params);
            let f = FREQS[(i - 8) % 6];
            let amp = 0.5 * problem.voltage_max;
            let u: Vec<f64> = (0..n)
                .map(|k| amp * (2.0 * std::f64::consts::PI * f * k as f64 * problem.dt()).sin())
                .collect();
            let x = ocp.rollout(&u);
            Init::Guess { x, u }
        }
    })
}

/// Solve from `starts` guesses in parallel and keep the best (solved first, then lowest cost).
/// The returned trajectory's `solve_time_s` is the wall time of the whole multi-start.
pub fn multistart(
    problem: &Problem,
    params: &Params,
    starts: usize,
    settings: SqpSettings,
) -> Result<Trajectory, FhocpError> {
    let t0 = Instant::now();
    let starts = starts.max(1);
    let results: Vec<Result<Trajectory, FhocpError>> = (0..starts)
        .into_par_iter()
        .map(|i| {
            let init = multistart_guess(problem, params, i)?;
            let mut tr = solve_default(problem, params, &init, settings, |_| {})?;
            tr.init = format!("multistart:{i}");
            Ok(tr)
        })
        .collect();
    let mut best: Option<Trajectory> = None;
    for r in results {
        let tr = r?;
        let better = match &best {
            None => true,
            Some(b) => {
                let (sa, sb) = (
                    tr.status == SqpStatus::Solved,
                    b.status == SqpStatus::Solved,
                );
                (sa && !sb) || (sa == sb && tr.cost < b.cost)
            }
        };
        if better {
            best = Some(tr);
        }
    }
    let mut best = best.expect("at least one start");
    best.solve_time_s = t0.elapsed().as_secs_f64();
    Ok(best)
}

/// A fixed-horizon terminal-constrained solve counts as feasible when its defects, bounds
/// and terminal equality hold to tolerance (optimality is irrelevant for minimum time).
fn feasible(tr: &Trajectory, tol: f64) -> bool {
    matches!(tr.status, SqpStatus::Solved | SqpStatus::Feasible)
        && tr.kkt.feasibility <= tol
        && tr.resim.max_abs_theta <= tr.problem.theta_max_deg.to_radians() + 1e-6
}

/// Minimum time: bisection on the horizon `T` in `[min_time.t_lo, min_time.t_hi]` with the
/// feasibility of the terminal-constrained problem (`x_N = target`). Each solve is warm
/// started from the last feasible solution (time-scaled). Returns the trajectory at the
/// smallest feasible `T` found, with `min_time_s` set.
///
/// On the report's problem (50 intervals of 4 RK4 substeps) it returns 0.4031 s (bisection
/// tolerance 2 ms) in ~0.8 s, against ~0.403 s from an independent solver; every horizon
/// is warm started from the time-scaled best feasible solution, and the inertia-corrected
/// Newton step makes each feasibility solve converge in 5-15 iterations.
///
/// Feasibility is decided by the SQP converging (and the re-simulation keeping the bounds); a failure at a `T` above the true minimum
/// (a local failure, not infeasibility) makes the bracket conservative, never optimistic:
/// every reported `T` has a verified trajectory.
pub fn min_time_bisection(
    problem: &Problem,
    params: &Params,
    settings: SqpSettings,
    mut log: impl FnMut(f64, &Trajectory),
) -> Result<Trajectory, FhocpError> {
    let t0 = Instant::now();
    let m = problem.min_time;
    let mut lo = m.t_lo;
    let mut hi = m.t_hi;
    let tol = settings.kkt_tol.max(1e-9);
    let settings = SqpSettings {
        stop_when_feasible: true,
        max_iter: settings.max_iter.min(300),
        ..settings
    };
    let solve_at = |t: f64, init: &Init| -> Result<Trajectory, FhocpError> {
        // (No horizon continuation: each solve only has to be feasible.)
        let p = problem.min_time_problem(t);
        let qp = NativeWithFallback::new(p.intervals);
        solve_with(&p, params, init, settings, false, qp, |_| {})
    };
    let mut best = solve_at(hi, &Init::Ramp)?;
    log(hi, &best);
    if !feasible(&best, tol) {
        return Err(FhocpError::MinTime(format!(
            "no feasible trajectory at the upper bracket t_hi = {hi} s (status {:?}); raise min_time.t_hi",
            best.status
        )));
    }
    while hi - lo > m.tol {
        let mid = 0.5 * (lo + hi);
        let tr = solve_at(mid, &Init::Trajectory(Box::new(best.clone())))?;
        log(mid, &tr);
        if feasible(&tr, tol) {
            hi = mid;
            best = tr;
        } else {
            lo = mid;
        }
    }
    best.min_time_s = Some(hi);
    best.solve_time_s = t0.elapsed().as_secs_f64();
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn continuation_problem_is_the_short_horizon_on_5_ms_substeps() {
        let p = Problem::default();
        let s = continuation_problem(&p, 95);
        assert_eq!((s.intervals, s.substeps), (95, 4));
        assert!((s.dt() - p.dt()).abs() < 1e-15);
        assert_eq!(s.weights, p.weights);
        // Never finer than the problem itself, never below one substep.
        let few = Problem {
            substeps: 3,
            ..p.clone()
        };
        assert_eq!(continuation_problem(&few, 95).substeps, 3);
        let fine = Problem {
            intervals: 2500,
            ..p.clone()
        };
        assert_eq!(continuation_problem(&fine, 950).substeps, 1);
        // A cost summed on the substeps keeps its scale: weights x 10 / 4.
        let sub = Problem {
            cost_on_substeps: true,
            ..p.clone()
        };
        let s = continuation_problem(&sub, 95);
        assert!((s.weights.voltage - 25.0).abs() < 1e-12);
        assert!((s.weights.alpha - 2.5).abs() < 1e-12);
        assert_eq!(s.terminal_weights, p.terminal_weights);
        let tc = Problem {
            terminal_constraint: true,
            ..p.clone()
        };
        assert!(!continuation_problem(&tc, 95).terminal_constraint);
        // The arm bound: no tighter than the report's, a looser one kept.
        for (th, short) in [(50.0, 120.0), (120.0, 120.0), (150.0, 150.0)] {
            let q = Problem {
                theta_max_deg: th,
                ..p.clone()
            };
            assert_eq!(continuation_problem(&q, 95).theta_max_deg, short);
        }
    }
}
