//! Warm re-solves of the FHOCP from any state: the API a planner thread calls with a state
//! estimate, optional new plant parameters, a neighbouring solution and a deadline.
//!
//! # The problem from a non-rest state
//! The report's problem (section 12) goes from rest to upright. From any other state `x0` the
//! re-plan keeps its cost and bounds and changes three things:
//! - **the initial state** is `x0` (alpha unwrapped, as the estimator gives it);
//! - **the target** is the upright the warm start goes to: the current plan's target, or the
//!   library plan's moved onto `x0` by a `2 pi` shift (and the mirror); alpha is unwrapped, so
//!   the nearest upright is `pi + 2 pi k`, and the cost `(alpha - target)^2` is not periodic;
//! - **the horizon** is the [`Replanner`]'s problem's (kept) or shorter
//!   ([`Request::intervals`]); the report's terminal cost has no rate weights, so a horizon
//!   much shorter than a swing-up plus some hold (about 2 s) lets a plan arrive moving.
//!
//! The arm bound from a state at or beyond it: an `x0` with `|theta| > theta_max` is not
//! planned for ([`ReplanStatus::OutsideArmBound`]: on the QUBE the report's 120 deg is also
//! the safety layer's trip, so the loop has stopped there). Within the bound but moving
//! outwards, the plan must stop the arm before the bound: if full braking voltage held from
//! `x0` on the control grid cannot ([`arm_bound_reachable`]), no input can do much better (the
//! voltage is the arm's direct and dominant torque), and the status is
//! [`ReplanStatus::ArmBoundUnavoidable`] without spending the deadline on an infeasible
//! problem. Between the nodes the bound is checked on the re-simulation (the loop's 2 ms
//! grid) and the node bound is backed off as in [`super::solve`].
//!
//! # The algorithm
//! 1. The warm starts ([`Start`]), in order: the current plan shifted by the elapsed time;
//!    the nearest node of the [`PlanLibrary`] (every node of every stored plan, shifted and
//!    mirrored) towards each of the three uprights around `x0`, nearest first, whose tail is
//!    the guess (the target held past its end); for an arm moving outwards faster than
//!    [`ReplanSettings::brake_rate`], full braking ([`brake`]) followed by the library plan
//!    from where braking ends.
//! 2. A direct SQP solve from each (at most [`ReplanSettings::direct_max_iter`] iterations)
//!    until one solves.
//! 3. If none does, a longer direct solve from each ([`ReplanSettings::long_max_iter`]).
//! 4. If none does, a homotopy in the initial state from each library start: from the
//!    start's own state (where the guess is optimal) to `x0` in steps, each warm-started from
//!    the last, the step doubled after a success and halved after a failure.
//!
//! The searches run on a coarser integrator and the plan is polished on the problem's own
//! ([`ReplanSettings::coarse_substep_s`]). A richer library than the seed plan (grown with
//! [`Replanner::extend_library`] from [`super::library::anchor_states`]) makes the first
//! start succeed more often; `docs/benchmarks.md` has the distributions.
//!
//! Every solve is one [`Sqp::solve_from`] in the re-planner's workspace (the warm-start path
//! of [`super::sweep`] too): the direct solves and the homotopy steps from a primal guess, the
//! polish from the coarse solution with its multipliers. Every solve runs under the request's
//! deadline ([`ReplanStatus::DeadlineExceeded`]). After
//! [`Replanner::new`] nothing allocates as long as the horizon stays the same and the native
//! QP solver solves every subproblem (its Clarabel fallback allocates; a changed horizon
//! resizes the native solver's workspace once), which `tests/fhocp_replan_noalloc.rs` checks
//! with a counting allocator.

use super::library::{
    fill_guess, nearest_upright, Frame, LibraryError, Metric, MetricError, PlanLibrary, PlanView,
};
use super::problem::Problem;
use super::trajectory::{Resim, Trajectory};
use super::{back_off, solve_default, FhocpError, Init};
use crate::nlp::{
    IterLog, KktResiduals, Sqp, SqpError, SqpResult, SqpSettings, SqpStatus, WarmStart,
};
use crate::qp::RiccatiIpm;
use nalgebra::Vector4;
use qube_plant::{Model, Params, State};
use std::f64::consts::PI;
use std::path::Path;
use std::time::{Duration, Instant};

/// Errors of the re-planner (bad input or setup; a failed solve is a [`ReplanStatus`]).
#[derive(Debug, thiserror::Error)]
pub enum ReplanError {
    /// The problem is invalid.
    #[error(transparent)]
    Problem(#[from] super::ProblemError),
    /// The SQP problem or settings are invalid.
    #[error(transparent)]
    Sqp(#[from] SqpError),
    /// The FHOCP setup failed.
    #[error(transparent)]
    Fhocp(#[from] FhocpError),
    /// The plan library could not be read or is inconsistent.
    #[error(transparent)]
    Library(#[from] LibraryError),
    /// A re-plan setting is out of range (the message names it).
    #[error("re-plan settings: {0}")]
    Settings(String),
    /// The re-plan's library metric is invalid.
    #[error("re-plan settings: {0}")]
    Metric(#[from] MetricError),
    /// A request is malformed (the message says how).
    #[error("re-plan request: {0}")]
    Request(String),
    /// The seed plan, from the problem's own `x0`, did not solve: there is nothing to re-plan
    /// from.
    #[error("the plan from the problem's own x0 did not solve (status {0:?})")]
    Seed(SqpStatus),
}

/// Settings of a [`Replanner`] (validated by [`Replanner::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplanSettings {
    /// SQP settings of every solve (`time_limit` and `max_iter` are set per solve from the
    /// request's deadline and the caps below).
    pub sqp: SqpSettings,
    /// Iteration cap of the direct solve from the warm start.
    pub direct_max_iter: usize,
    /// Iteration cap of the second, longer direct solve from each warm start, after every
    /// direct solve failed. Why: the slow cases are mostly arms moving fast towards their
    /// bound, where the SQP's steps stay cut by the active soft bound for tens of
    /// iterations but do converge; a homotopy from such a start rarely does better.
    pub long_max_iter: usize,
    /// Iteration cap of each homotopy step.
    pub homotopy_max_iter: usize,
    /// Smallest homotopy step (fraction of the way from the start's state to `x0`).
    pub homotopy_min_step: f64,
    /// Re-simulation step of the output and of the bound check \[s\] (the loop's sample time;
    /// it must divide the control interval).
    pub resim_dt: f64,
    /// Nearest-node metric of the plan library.
    pub metric: Metric,
    /// Longest RK4 substep of the search \[s\]: the warm starts and the homotopy are solved
    /// on this coarser integrator ([`super::coarsened`]), then the plan is polished on the
    /// problem's own (at most [`ReplanSettings::polish_max_iter`] iterations). Why: a coarse
    /// iteration costs about 40 % of an exact one and the coarse optimum is the exact one
    /// to about six digits, so the polish takes one to three iterations.
    pub coarse_substep_s: f64,
    /// SQP iteration cap of the polish on the problem's own integrator (default 60).
    pub polish_max_iter: usize,
    /// Outward arm rate [rad/s] from which full braking ([`brake`]) is a warm start (after
    /// the library's).
    pub brake_rate: f64,
}

impl Default for ReplanSettings {
    fn default() -> Self {
        Self {
            sqp: SqpSettings {
                monotone_bounds: true,
                retry_infeasible_qp: true,
                ..SqpSettings::default()
            },
            direct_max_iter: 40,
            long_max_iter: 250,
            homotopy_max_iter: 25,
            homotopy_min_step: 1.0 / 64.0,
            resim_dt: 2e-3,
            metric: Metric::default(),
            coarse_substep_s: 5e-3,
            polish_max_iter: 60,
            brake_rate: 3.0,
        }
    }
}

impl ReplanSettings {
    /// Check the settings against the control interval `dt` \[s\] (`resim_dt` must divide it).
    pub fn validate(&self, dt: f64) -> Result<(), ReplanError> {
        self.sqp.validate()?;
        let bad = |s: String| Err(ReplanError::Settings(s));
        if !(self.coarse_substep_s > 0.0 && self.coarse_substep_s.is_finite()) {
            return bad(format!(
                "coarse_substep_s must be finite and > 0, got {}",
                self.coarse_substep_s
            ));
        }
        if self.brake_rate.is_nan() || self.brake_rate < 0.0 {
            return bad(format!("brake_rate must be >= 0, got {}", self.brake_rate));
        }
        if [
            self.direct_max_iter,
            self.long_max_iter,
            self.homotopy_max_iter,
            self.polish_max_iter,
        ]
        .contains(&0)
        {
            return bad("iteration caps must be >= 1".into());
        }
        if !(self.homotopy_min_step > 0.0 && self.homotopy_min_step <= 1.0) {
            return bad(format!(
                "homotopy_min_step must be in (0, 1], got {}",
                self.homotopy_min_step
            ));
        }
        let m = dt / self.resim_dt;
        if !(self.resim_dt > 0.0 && m >= 1.0 && (m - m.round()).abs() < 1e-6) {
            return bad(format!(
                "resim_dt {} s must divide the control interval {dt} s",
                self.resim_dt
            ));
        }
        self.metric.check()?;
        Ok(())
    }
}

/// Where the warm start of a re-plan comes from.
#[derive(Debug, Clone, Copy)]
pub enum Start<'a> {
    /// The current plan shifted in time: node `k` of the guess is the plan at
    /// `elapsed + k dt` (`elapsed`: time since the plan's start at which `x0` holds, i.e.
    /// including the expected solve time when `x0` is a prediction), its target held past its
    /// end; the new plan goes to the same upright.
    Shifted {
        /// The plan being followed.
        plan: &'a Trajectory,
        /// Time since the plan's start at which `x0` holds \[s\].
        elapsed: f64,
    },
    /// The nearest node of the library ([`PlanLibrary::nearest`]).
    Library,
}

/// One re-plan request.
#[derive(Debug, Clone, Copy)]
pub struct Request<'a> {
    /// Initial state of the new plan (an estimate, projected to the time the plan starts).
    pub x0: State,
    /// New plant parameters (`None`: the replanner's).
    pub params: Option<&'a Params>,
    /// Where the warm start comes from.
    pub start: Start<'a>,
    /// Horizon in control intervals (`None`: the problem's; at most that).
    pub intervals: Option<usize>,
    /// Wall-clock deadline of the whole re-plan.
    pub deadline: Option<Instant>,
}

impl<'a> Request<'a> {
    /// From `x0` with `start`, the problem's horizon and parameters, no deadline.
    pub fn new(x0: State, start: Start<'a>) -> Self {
        Self {
            x0,
            params: None,
            start,
            intervals: None,
            deadline: None,
        }
    }
}

/// How a re-plan ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum ReplanStatus {
    /// KKT tolerance reached, and the bounds hold on the re-simulation.
    Solved,
    /// The deadline passed first; the output is not a plan.
    DeadlineExceeded,
    /// Every start and homotopy failed; the last SQP status.
    Failed(SqpStatus),
    /// `|theta0| > theta_max`: nothing planned.
    OutsideArmBound,
    /// Full braking from `x0` cannot keep `|theta| <= theta_max`: nothing planned.
    ArmBoundUnavoidable,
    /// Non-finite `x0` or a horizon outside `1..=` the problem's
    /// ([`Replanner::check_request`] gives the reason): nothing planned.
    InvalidRequest,
}

/// Which start the returned plan came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StartUsed {
    /// Nothing planned (the request was refused before any solve).
    None,
    /// The shifted current plan ([`Start::Shifted`]).
    Shifted,
    /// A library node ([`Start::Library`]).
    Library {
        /// Index of the library plan.
        plan: usize,
        /// Index of its node the plan started from.
        node: usize,
        /// Distance of that node from `x0` in the library metric.
        distance: f64,
    },
    /// Full braking for `intervals`, then library `plan` from `node` (the arm was moving
    /// outwards fast: see [`brake`]).
    Brake {
        /// Control intervals of full braking before the library plan.
        intervals: usize,
        /// Index of the library plan.
        plan: usize,
        /// Index of its node the plan continued from.
        node: usize,
    },
}

/// What a re-plan did (the plan itself is written into the caller's [`Trajectory`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplanOutcome {
    /// How the re-plan ended.
    pub status: ReplanStatus,
    /// Which warm start the plan came from.
    pub start: StartUsed,
    /// Direct solves tried (one per warm start until one solved).
    pub attempts: usize,
    /// Homotopy steps solved (0: a direct solve succeeded).
    pub homotopy_steps: usize,
    /// SQP iterations over every solve.
    pub iterations: usize,
    /// Wall time of the whole re-plan (every attempt).
    pub solve_time: Duration,
    /// FHOCP cost of the plan (NaN when none).
    pub cost: f64,
    /// KKT residuals of the last solve.
    pub kkt: KktResiduals,
    /// On the re-simulation.
    pub max_abs_theta: f64,
}

/// True when holding full braking voltage (`-voltage_max sign(theta_dot(x0))`, decided at
/// each node of the grid `dt` while the arm still moves in its initial direction, for at
/// most 1 s) stops the arm within `|theta| <= theta_max`, checked on `substeps` RK4 steps per
/// interval.
pub fn arm_bound_reachable(
    model: &Model,
    x0: &State,
    theta_max: f64,
    voltage_max: f64,
    dt: f64,
    substeps: usize,
) -> bool {
    let h = dt / substeps as f64;
    let dir = x0[2].signum();
    let mut x = *x0;
    if x[0].abs() > theta_max {
        return false;
    }
    for _ in 0..(1.0 / dt).ceil() as usize {
        if x[2] * dir <= 0.0 {
            break;
        }
        for _ in 0..substeps {
            x = crate::nlp::shooting::rk4(model, &x, -voltage_max * dir, h);
            if x[0].abs() > theta_max {
                return false;
            }
        }
    }
    true
}

/// Full braking from `x0` on the control grid: `x[k + 1]` from `x[k]` with
/// `u[k] = -voltage_max sign(theta_dot(x0))` on `substeps` RK4 steps, `x[0] = x0`, until the
/// arm has stopped (its rate changed sign) or `u` is full; returns the intervals braked.
///
/// Why a warm start: from a state with the arm moving outwards fast, the arm bound is the
/// whole problem for the first few tenths of a second and every library plan (all planned
/// from slow arms) violates it at once; the SQP then spends hundreds of iterations with its
/// steps cut by the violated soft bounds. Braking first is feasible by construction (the
/// check of [`arm_bound_reachable`] passed), and the library plan from where braking ends
/// supplies the swing-up.
pub fn brake(
    model: &Model,
    x0: &State,
    voltage_max: f64,
    dt: f64,
    substeps: usize,
    x: &mut [State],
    u: &mut [f64],
) -> usize {
    let h = dt / substeps as f64;
    let dir = x0[2].signum();
    let v = -voltage_max * dir;
    x[0] = *x0;
    let mut k = 0;
    while k < u.len() && k + 1 < x.len() && x[k][2] * dir > 0.0 {
        let mut y = x[k];
        for _ in 0..substeps {
            y = crate::nlp::shooting::rk4(model, &y, v, h);
        }
        u[k] = v;
        x[k + 1] = y;
        k += 1;
    }
    k
}

/// A warm start of a re-plan: where its guess comes from, the upright it goes to, its own
/// initial state (in x0's frame) and its library distance.
#[derive(Clone, Copy)]
struct Candidate<'a> {
    source: Source<'a>,
    target: State,
    xs: State,
    distance: f64,
}

#[derive(Clone, Copy)]
enum Source<'a> {
    Shifted {
        plan: &'a Trajectory,
        elapsed: f64,
    },
    Library(super::library::Neighbour),
    /// Full braking for `intervals` control intervals (the arm moving outwards), then the
    /// library plan from the neighbour of the state braking ends in.
    Brake {
        intervals: usize,
        then: super::library::Neighbour,
    },
}

impl Candidate<'_> {
    fn used(&self) -> StartUsed {
        match self.source {
            Source::Shifted { .. } => StartUsed::Shifted,
            Source::Brake { intervals, then } => StartUsed::Brake {
                intervals,
                plan: then.plan,
                node: then.node,
            },
            Source::Library(nb) => StartUsed::Library {
                plan: nb.plan,
                node: nb.node,
                distance: nb.distance,
            },
        }
    }
}

/// The re-planner: the problem, its SQP workspace, the guess buffers and the plan library,
/// all sized once (see the module docs).
pub struct Replanner {
    problem: Problem,
    params: Params,
    settings: ReplanSettings,
    sqp: Sqp<RiccatiIpm<4, 1>>,
    library: PlanLibrary,
    xg: Vec<State>,
    ug: Vec<f64>,
    xb: Vec<State>,
    ub: Vec<f64>,
    lb: Vec<Vector4<f64>>,
}

impl Replanner {
    /// Build the workspace for `problem` (its horizon is the longest a request may ask for)
    /// and seed the library with the plan from the problem's own `x0` (solved cold, through
    /// the horizon continuation of [`super::solve`]).
    pub fn new(
        problem: &Problem,
        params: &Params,
        settings: ReplanSettings,
    ) -> Result<Self, ReplanError> {
        problem.validate(Path::new("<re-plan problem>"))?;
        settings.validate(problem.dt())?;
        let seed = solve_default(problem, params, &Init::Zero, settings.sqp, |_| {})?;
        if seed.status != SqpStatus::Solved {
            return Err(ReplanError::Seed(seed.status));
        }
        let mut library = PlanLibrary::new(
            problem.dt(),
            settings.metric,
            Self::mirror_symmetric(problem),
        );
        library.push(&seed)?;
        Self::with_library(problem, params, settings, library)
    }

    /// [`Self::new`] with a given library (built earlier, loaded from a file, or one
    /// trajectory) instead of the seed solve.
    pub fn with_library(
        problem: &Problem,
        params: &Params,
        settings: ReplanSettings,
        library: PlanLibrary,
    ) -> Result<Self, ReplanError> {
        problem.validate(Path::new("<re-plan problem>"))?;
        settings.validate(problem.dt())?;
        let n = problem.intervals;
        let sqp = Sqp::new(problem.ocp(params), settings.sqp, RiccatiIpm::new(n))?;
        let mut r = Self {
            problem: problem.clone(),
            params: *params,
            settings,
            sqp,
            library: PlanLibrary::new(problem.dt(), settings.metric, false),
            xg: vec![State::zeros(); n + 1],
            ug: vec![0.0; n],
            xb: vec![State::zeros(); n + 1],
            ub: vec![0.0; n],
            lb: vec![Vector4::zeros(); n + 1],
        };
        r.set_library(library)?;
        Ok(r)
    }

    /// Whether the plan library may use mirrored plans for `problem` (its target must be
    /// mirror-symmetric: `theta = 0`, zero rates).
    pub fn mirror_symmetric(problem: &Problem) -> bool {
        let t = problem.target;
        t[0] == 0.0 && t[2] == 0.0 && t[3] == 0.0
    }

    /// The problem every plan solves (its `x0` replaced per request).
    pub fn problem(&self) -> &Problem {
        &self.problem
    }
    /// The library of warm starts.
    pub fn library(&self) -> &PlanLibrary {
        &self.library
    }

    /// Replace the library (one built earlier or loaded from a file); it must be on the
    /// problem's control grid.
    pub fn set_library(&mut self, library: PlanLibrary) -> Result<(), ReplanError> {
        library.check()?;
        if (library.dt - self.problem.dt()).abs() > 1e-9 * self.problem.dt() {
            return Err(ReplanError::Library(LibraryError::Invalid(format!(
                "library interval {} s differs from the problem's {} s",
                library.dt,
                self.problem.dt()
            ))));
        }
        self.library = library;
        Ok(())
    }

    /// Grow the library by re-planning from each of `states` (in order, each from the library
    /// so far) and storing every solved plan; returns how many were solved. For setup: it
    /// allocates, and takes tens of milliseconds per state.
    pub fn extend_library(&mut self, states: &[State]) -> usize {
        let mut out = self.new_plan();
        let mut solved = 0;
        for x0 in states {
            let o = self.replan(&Request::new(*x0, Start::Library), &mut out);
            if o.status == ReplanStatus::Solved && self.library.push(&out).is_ok() {
                solved += 1;
            }
        }
        solved
    }

    /// An output trajectory with its buffers sized for the problem's horizon (pass it to
    /// every [`Self::replan`]; reusing it keeps re-plans allocation-free).
    pub fn new_plan(&self) -> Trajectory {
        let n = self.problem.intervals;
        let m = self.resim_substeps();
        Trajectory {
            status: SqpStatus::MaxIterations,
            iterations: 0,
            solve_time_s: 0.0,
            cost: f64::NAN,
            kkt: KktResiduals::default(),
            init: String::with_capacity(64),
            qp_solver: String::with_capacity(32),
            min_time_s: None,
            dt: self.problem.dt(),
            t: Vec::with_capacity(n + 1),
            u: Vec::with_capacity(n),
            x: Vec::with_capacity(n + 1),
            resim: Resim {
                dt: self.settings.resim_dt,
                t: Vec::with_capacity(n * m + 1),
                u: Vec::with_capacity(n * m),
                x: Vec::with_capacity(n * m + 1),
                max_abs_theta: 0.0,
                max_abs_voltage: 0.0,
            },
            params: self.params,
            problem: self.problem.clone(),
        }
    }

    /// RK4 substeps per interval of the search's coarse integrator.
    fn coarse_substeps(&self) -> usize {
        super::coarsened(&self.problem, self.settings.coarse_substep_s).substeps
    }

    fn resim_substeps(&self) -> usize {
        (self.problem.dt() / self.settings.resim_dt).round() as usize
    }

    /// Re-plan (see the module docs); the plan is written into `out` (from
    /// [`Self::new_plan`]) whatever the status, but is a plan only when the status is
    /// [`ReplanStatus::Solved`].
    pub fn replan(&mut self, req: &Request, out: &mut Trajectory) -> ReplanOutcome {
        self.replan_logged(req, out, |_| {})
    }

    /// [`Self::replan`] with every SQP iteration logged.
    pub fn replan_logged(
        &mut self,
        req: &Request,
        out: &mut Trajectory,
        mut log: impl FnMut(&IterLog),
    ) -> ReplanOutcome {
        let t0 = Instant::now();
        let mut outcome = ReplanOutcome {
            status: ReplanStatus::Failed(SqpStatus::NumericalError),
            start: StartUsed::None,
            attempts: 0,
            homotopy_steps: 0,
            iterations: 0,
            solve_time: Duration::ZERO,
            cost: f64::NAN,
            kkt: KktResiduals::default(),
            max_abs_theta: f64::NAN,
        };
        let finish = |mut o: ReplanOutcome| {
            o.solve_time = t0.elapsed();
            o
        };
        let n = req.intervals.unwrap_or(self.problem.intervals);
        if self.check_request(req).is_some() {
            // A status too: a planner thread has no one to return an error to.
            outcome.status = ReplanStatus::InvalidRequest;
            return finish(outcome);
        }
        let params = *req.params.unwrap_or(&self.params);
        let model = Model::new(&params);
        let th = self.problem.theta_max_deg.to_radians();
        if req.x0[0].abs() > th {
            outcome.status = ReplanStatus::OutsideArmBound;
            return finish(outcome);
        }
        let dt = self.problem.dt();
        if !arm_bound_reachable(
            &model,
            &req.x0,
            th,
            self.problem.voltage_max,
            dt,
            self.resim_substeps(),
        ) {
            outcome.status = ReplanStatus::ArmBoundUnavoidable;
            return finish(outcome);
        }
        // The candidates: the shifted plan first, then the library's nearest node towards
        // each of the three uprights around x0 (nearest first), then braking (an arm moving
        // outwards fast).
        let mut cands: [Option<Candidate>; 5] = [None; 5];
        let mut nc = 0;
        if let Start::Shifted { plan, elapsed } = req.start {
            let mut x = State::zeros();
            let target = Vector4::from(plan.problem.target);
            fill_guess(
                plan,
                elapsed,
                Frame::IDENTITY,
                &target,
                dt,
                std::slice::from_mut(&mut x),
                &mut [],
            );
            cands[0] = Some(Candidate {
                source: Source::Shifted { plan, elapsed },
                target,
                xs: x,
                distance: 0.0,
            });
            nc = 1;
        }
        let first_lib = nc;
        for t in Self::uprights(req.x0[1]) {
            if let Some(nb) = self.library.nearest(&req.x0, Some(t), |_| false) {
                cands[nc] = Some(Candidate {
                    source: Source::Library(nb),
                    target: self.library.target(&nb),
                    xs: self.library.state(&nb),
                    distance: nb.distance,
                });
                nc += 1;
            }
        }
        cands[first_lib..nc].sort_by(|a, b| {
            let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
            a.distance.total_cmp(&b.distance)
        });
        if req.x0[0] * req.x0[2] > 0.0 && req.x0[2].abs() >= self.settings.brake_rate {
            let (h, m) = (self.coarse_substeps(), n);
            let v = self.problem.voltage_max;
            let kb = brake(
                &model,
                &req.x0,
                v,
                dt,
                h,
                &mut self.xg[..=m],
                &mut self.ug[..m],
            );
            let end = self.xg[kb];
            if let Some(then) = self.library.nearest(&end, None, |_| false) {
                cands[nc] = Some(Candidate {
                    source: Source::Brake {
                        intervals: kb,
                        then,
                    },
                    target: self.library.target(&then),
                    xs: req.x0,
                    distance: 0.0,
                });
                nc += 1;
            }
        }
        let (direct, long) = (self.settings.direct_max_iter, self.settings.long_max_iter);
        for (cap, homotopy) in [(direct, false), (long, false), (0, true)] {
            for c in cands[..nc].iter().flatten() {
                // Braking starts at x0 itself: no homotopy to run.
                if homotopy && matches!(c.source, Source::Brake { .. }) {
                    continue;
                }
                self.xg[0] = req.x0;
                self.fill(&model, c, n);
                outcome.start = c.used();
                outcome.attempts += usize::from(!homotopy);
                let cap = if homotopy {
                    self.settings.homotopy_max_iter
                } else {
                    cap
                };
                let r = self.solve_from_guess(
                    req,
                    &params,
                    n,
                    c,
                    cap,
                    homotopy,
                    &mut outcome,
                    out,
                    &mut log,
                );
                match r {
                    Some(ReplanStatus::Solved) => {
                        outcome.status = ReplanStatus::Solved;
                        let o = finish(outcome);
                        out.solve_time_s = o.solve_time.as_secs_f64();
                        return o;
                    }
                    Some(ReplanStatus::DeadlineExceeded) => {
                        outcome.status = ReplanStatus::DeadlineExceeded;
                        return finish(outcome);
                    }
                    Some(s) => outcome.status = s,
                    None => {}
                }
            }
        }
        finish(outcome)
    }

    /// The three uprights around `alpha`: the nearest and its neighbours.
    fn uprights(alpha: f64) -> [f64; 3] {
        let u0 = nearest_upright(alpha);
        [u0, u0 - 2.0 * PI, u0 + 2.0 * PI]
    }

    /// Write a candidate's guess into `xg`, `ug` (`n` intervals).
    fn fill(&mut self, model: &Model, c: &Candidate, n: usize) {
        let dt = self.problem.dt();
        match c.source {
            Source::Brake { intervals, then } => {
                let (h, v) = (self.coarse_substeps(), self.problem.voltage_max);
                let x0 = self.xg[0];
                let kb = brake(model, &x0, v, dt, h, &mut self.xg[..=n], &mut self.ug[..n]);
                debug_assert_eq!(kb, intervals);
                let end = self.xg[kb];
                self.fill_from_library(&then, &c.target, kb, n);
                self.xg[kb] = end;
            }
            Source::Shifted { plan, elapsed } => fill_guess(
                plan,
                elapsed,
                Frame::IDENTITY,
                &c.target,
                dt,
                &mut self.xg[..=n],
                &mut self.ug[..n],
            ),
            Source::Library(nb) => self.fill_from_library(&nb, &c.target, 0, n),
        }
    }

    /// Nodes `from..=n` and inputs `from..n` of the guess from the library plan's tail at
    /// `nb`, seen through its frame.
    fn fill_from_library(
        &mut self,
        nb: &super::library::Neighbour,
        target: &State,
        from: usize,
        n: usize,
    ) {
        let view = PlanView {
            plan: &self.library.plans[nb.plan],
            dt: self.library.dt,
        };
        fill_guess(
            &view,
            nb.node as f64 * self.library.dt,
            nb.frame,
            target,
            self.problem.dt(),
            &mut self.xg[from..=n],
            &mut self.ug[from..n],
        );
    }

    /// Why a request is refused without a solve (`None`: it is well-formed).
    pub fn check_request(&self, req: &Request) -> Option<ReplanError> {
        let n = req.intervals.unwrap_or(self.problem.intervals);
        if n == 0 || n > self.problem.intervals {
            return Some(ReplanError::Request(format!(
                "{n} intervals: must be in 1..={}",
                self.problem.intervals
            )));
        }
        if !req.x0.iter().all(|v| v.is_finite()) {
            return Some(ReplanError::Request("x0 must be finite".into()));
        }
        None
    }

    /// The problem of a request: the replanner's cost and bounds from `x0` to `target` on
    /// `n` intervals, on the search's coarse integrator or the problem's own.
    fn request_problem(&self, x0: &State, target: &State, n: usize, coarse: bool) -> Problem {
        let p = Problem {
            x0: [x0[0], x0[1], x0[2], x0[3]],
            target: [target[0], target[1], target[2], target[3]],
            intervals: n,
            horizon: n as f64 * self.problem.dt(),
            ..self.problem.clone()
        };
        if coarse {
            super::coarsened(&p, self.settings.coarse_substep_s)
        } else {
            p
        }
    }

    /// Time left before the deadline (`None`: no deadline; `Some(0)`: passed).
    fn remaining(deadline: Option<Instant>) -> Option<Duration> {
        deadline.map(|d| d.saturating_duration_since(Instant::now()))
    }

    /// One SQP solve of the request's problem from `x0` (the guess already in the solver),
    /// with the iteration cap and the time left; adds the iterations to `outcome`.
    #[allow(clippy::too_many_arguments)]
    fn solve_once(
        &mut self,
        problem: &Problem,
        params: &Params,
        max_iter: usize,
        deadline: Option<Instant>,
        outcome: &mut ReplanOutcome,
        log: &mut impl FnMut(&IterLog),
    ) -> Result<SqpResult, ReplanStatus> {
        self.sqp.settings.max_iter = max_iter;
        self.sqp.settings.time_limit = Self::remaining(deadline);
        if self.sqp.settings.time_limit == Some(Duration::ZERO) {
            return Err(ReplanStatus::DeadlineExceeded);
        }
        let n = problem.intervals;
        let from = WarmStart {
            x: &self.xg[..=n],
            u: &self.ug[..n],
            lam: None,
        };
        let res = self
            .sqp
            .solve_from(problem.ocp(params), from, &mut *log)
            .map_err(|_| ReplanStatus::Failed(SqpStatus::NumericalError))?;
        outcome.iterations += res.iterations;
        if res.status == SqpStatus::TimeLimit {
            return Err(ReplanStatus::DeadlineExceeded);
        }
        Ok(res)
    }

    /// The direct solve from the guess in `xg`, `ug`, then the homotopy from `xs` (the
    /// guess's own initial state) to `x0`. Writes `out` on success.
    #[allow(clippy::too_many_arguments)]
    fn solve_from_guess(
        &mut self,
        req: &Request,
        params: &Params,
        n: usize,
        c: &Candidate,
        cap: usize,
        homotopy: bool,
        outcome: &mut ReplanOutcome,
        out: &mut Trajectory,
        log: &mut impl FnMut(&IterLog),
    ) -> Option<ReplanStatus> {
        let (x0, xs, target) = (req.x0, c.xs, &c.target);
        let problem = self.request_problem(&x0, target, n, true);
        if !homotopy {
            return match self.solve_once(&problem, params, cap, req.deadline, outcome, log) {
                Err(s) => Some(s),
                Ok(res) if res.status == SqpStatus::Solved => {
                    self.finish_plan(&problem, params, res, req.deadline, outcome, out, log)
                }
                Ok(res) => Some(ReplanStatus::Failed(res.status)),
            };
        }
        // Keep the guess for the homotopy.
        self.xb[..=n].copy_from_slice(&self.xg[..=n]);
        self.ub[..n].copy_from_slice(&self.ug[..n]);
        // Homotopy x0(s) = xs + s (x0 - xs), s: 0 -> 1, from the guess (optimal at s = 0).
        let (mut s_done, mut step) = (0.0f64, 0.5f64);
        loop {
            let s = (s_done + step).min(1.0);
            let xh = xs + (x0 - xs) * s;
            let ps = self.request_problem(&xh, target, n, true);
            self.xg[..=n].copy_from_slice(&self.xb[..=n]);
            self.ug[..n].copy_from_slice(&self.ub[..n]);
            match self.solve_once(&ps, params, cap, req.deadline, outcome, log) {
                Err(st) => return Some(st),
                Ok(res) if res.status == SqpStatus::Solved => {
                    outcome.homotopy_steps += 1;
                    s_done = s;
                    self.xb[..=n].copy_from_slice(self.sqp.x());
                    self.ub[..n].copy_from_slice(self.sqp.u());
                    if s >= 1.0 {
                        return self.finish_plan(
                            &problem,
                            params,
                            res,
                            req.deadline,
                            outcome,
                            out,
                            log,
                        );
                    }
                    step = (2.0 * step).min(1.0 - s_done);
                }
                Ok(res) => {
                    outcome.status = ReplanStatus::Failed(res.status);
                    step *= 0.5;
                    if step < self.settings.homotopy_min_step {
                        return None;
                    }
                }
            }
        }
    }

    /// The substep back-off on the re-simulation, then the output.
    #[allow(clippy::too_many_arguments)]
    fn finish_plan(
        &mut self,
        problem: &Problem,
        params: &Params,
        res: SqpResult,
        deadline: Option<Instant>,
        outcome: &mut ReplanOutcome,
        out: &mut Trajectory,
        log: &mut impl FnMut(&IterLog),
    ) -> Option<ReplanStatus> {
        let m = self.resim_substeps();
        let th = problem.theta_max_deg.to_radians();
        let mut res = res;
        let mut its = 0;
        // Polish on the problem's own integrator from the coarse solution (multipliers kept).
        let x0 = Vector4::from(problem.x0);
        let exact = self.request_problem(
            &x0,
            &Vector4::from(problem.target),
            problem.intervals,
            false,
        );
        if exact.substeps != problem.substeps {
            let n = exact.intervals;
            self.lb[..=n].copy_from_slice(self.sqp.lam());
            self.xg[..=n].copy_from_slice(self.sqp.x());
            self.ug[..n].copy_from_slice(self.sqp.u());
            self.sqp.settings.max_iter = self.settings.polish_max_iter;
            self.sqp.settings.time_limit = Self::remaining(deadline);
            if self.sqp.settings.time_limit == Some(Duration::ZERO) {
                return Some(ReplanStatus::DeadlineExceeded);
            }
            let from = WarmStart {
                x: &self.xg[..=n],
                u: &self.ug[..n],
                lam: Some(&self.lb[..=n]),
            };
            res = match self.sqp.solve_from(exact.ocp(params), from, &mut *log) {
                Ok(r) => r,
                Err(_) => return Some(ReplanStatus::Failed(SqpStatus::NumericalError)),
            };
            outcome.iterations += res.iterations;
            if res.status == SqpStatus::TimeLimit {
                return Some(ReplanStatus::DeadlineExceeded);
            }
        }
        let problem = &exact;
        self.sqp.settings.time_limit = Self::remaining(deadline);
        back_off(
            &mut self.sqp,
            th,
            m,
            true,
            &mut out.resim,
            &mut res,
            &mut its,
            log,
        );
        outcome.iterations += its;
        if res.status == SqpStatus::TimeLimit {
            return Some(ReplanStatus::DeadlineExceeded);
        }
        outcome.cost = res.cost;
        outcome.kkt = res.kkt;
        outcome.max_abs_theta = out.resim.max_abs_theta;
        self.write_plan(problem, params, &res, outcome, out);
        let within = out.resim.max_abs_theta <= th + 1e-9
            && out.resim.max_abs_voltage <= problem.voltage_max + 1e-9;
        Some(if res.status == SqpStatus::Solved && within {
            ReplanStatus::Solved
        } else {
            ReplanStatus::Failed(res.status)
        })
    }

    /// Copy the solver's iterate into `out` (within its capacity).
    fn write_plan(
        &self,
        problem: &Problem,
        params: &Params,
        res: &SqpResult,
        outcome: &ReplanOutcome,
        out: &mut Trajectory,
    ) {
        let n = problem.intervals;
        let dt = problem.dt();
        out.status = res.status;
        out.iterations = outcome.iterations;
        out.cost = res.cost;
        out.kkt = res.kkt;
        out.init.clear();
        out.init.push_str(match outcome.start {
            StartUsed::Shifted => "replan:shifted",
            StartUsed::Library { .. } => "replan:library",
            StartUsed::Brake { .. } => "replan:brake",
            StartUsed::None => "replan",
        });
        out.qp_solver.clear();
        out.qp_solver.push_str("riccati-ipm");
        out.min_time_s = None;
        out.dt = dt;
        out.t.clear();
        out.t.extend((0..=n).map(|k| k as f64 * dt));
        out.u.clear();
        out.u.extend_from_slice(self.sqp.u());
        out.x.clear();
        out.x
            .extend(self.sqp.x().iter().map(|v| [v[0], v[1], v[2], v[3]]));
        out.params = *params;
        out.problem = problem.clone();
    }
}
