//! Re-planning beside the loop: the FHOCP solved online from the current estimate, handed to
//! a trajectory-tracking LTV-MPC at a tick boundary (the scenario's `[replan]` table).
//!
//! # The pieces
//! - [`Planner`]: the one algorithm. A request carries the estimate projected forward by the
//!   expected latency (`latency_ticks`) and the tick the plan starts at; the planner solves
//!   the 2 s re-planning FHOCP ([`Problem::replanning`]) from that state with
//!   [`Replanner`], warm from the plan being followed (shifted to the start time) when it is
//!   the planner's own last plan, else from the nearest node of its plan library, and turns
//!   the solution's 2 ms re-simulation into an MPC reference (allocating, off the loop).
//! - Two drivers of that planner ([`PlanDriver`]): [`ThreadDriver`], a worker thread off the
//!   loop's CPU ([`crate::rt::placement::spawn_non_loop`]) for real-time runs and hardware,
//!   with a wall-clock deadline; and [`InlineDriver`] for simulation and campaigns, which
//!   solves when asked but releases the result only at the plan's start tick (the modelled
//!   latency), so runs stay bit-reproducible. Both exchange through preallocated
//!   single-slot lock-free queues (rtrb): the loop never waits, never locks, and allocates
//!   nothing on the tick (a plan arrives boxed from the planner; the loop only moves it).
//! - [`ReplanningMpc`]: the recovery controller. While a plan is on its way it holds the
//!   motor off (the projection assumed exactly that) or, tracking a plan, keeps tracking it;
//!   a plan that arrives in time, solved, within the iteration and CPU budgets, replaces the
//!   MPC's reference from its start tick on; any other is discarded and counted, and a
//!   recovery that was waiting for it hands over to the energy law.
//! - [`ReplanTriggers`]: what the supervisor asks to decide *when* to re-plan: a fall, a
//!   tracking error beyond `[replan]`'s bounds, a start away from hanging rest, a requested
//!   time.
//!
//! Every handled plan is a [`ReplanEvent`] (the `/replan` channel) and counted in the run
//! summary.

use crate::control::mpc::{ArtefactReceiver, MpcController};
use crate::control::{ControlInput, Controller, ControllerStats, Outcome, Plan, TickInfo};
use qube_mpc::ltv::{LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference};
use qube_ocp::fhocp::library::anchor_states;
use qube_ocp::fhocp::{
    Problem, ReplanError, ReplanOutcome, ReplanSettings, ReplanStatus, Replanner, Request, Start,
    StartUsed, Trajectory,
};
use qube_plant::integrate::step;
use qube_plant::{Method, Model, Params, State};
use rtrb::{Consumer, Producer, RingBuffer};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Errors of the re-planning set-up (the loop side never fails: a bad plan is discarded).
#[derive(Debug, thiserror::Error)]
pub enum ReplanSetupError {
    /// A `[replan]` key is out of range (the message names the key).
    #[error("[replan] key `{key}`: {problem}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// What is wrong with its value.
        problem: String,
    },
    /// The stack cannot re-plan (e.g. no trajectory MPC swing-up to share its settings).
    #[error("[replan] {0}")]
    Stack(String),
    /// The re-planner could not be built (its seed plan did not solve, ...).
    #[error("[replan] re-planner: {0}")]
    Replanner(#[from] ReplanError),
    /// The planner thread could not be started.
    #[error("[replan] cannot start the planner thread: {0}")]
    Thread(String),
}

/// Which driver runs the planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriverKind {
    /// The thread in real time, inline in simulated time (default).
    #[default]
    Auto,
    /// A worker thread beside the loop.
    Thread,
    /// Inline with a modelled latency (reproducible).
    Inline,
}

/// The scenario's `[replan]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplanConfig {
    /// Re-plan at all (TOML `enabled`, default true when the table is there).
    pub enabled: bool,
    /// `auto` (default), `thread` or `inline`.
    pub driver: DriverKind,
    /// Expected latency of a plan \[ticks\]: the estimate is projected this far forward, the
    /// plan starts this many ticks after the request, and the inline driver releases it then
    /// (default 25, 50 ms: above the cold re-plan's p99).
    pub latency_ticks: u32,
    /// A plan that arrives this many ticks after its start tick is still applied (its
    /// reference is entered at the current time); later ones are discarded as late
    /// (default 2).
    pub late_ticks: u32,
    /// SQP iterations a plan may take (over every attempt); more: discarded (default 400).
    pub max_iterations: usize,
    /// CPU time a plan may take \[ms\]; more: discarded (default 200). The thread driver's
    /// deadline is `latency_ticks` on the wall clock as well.
    pub budget_ms: f64,
    /// Re-plan when the tracked plan's arm error exceeds this \[deg\] (default 25).
    pub tracking_theta_deg: f64,
    /// Re-plan when the tracked plan's pendulum error exceeds this \[deg\] (default 30).
    pub tracking_alpha_deg: f64,
    /// Least time between two tracking-error re-plans \[s\] (default 0.3).
    pub min_interval_s: f64,
    /// A start within this of hanging rest (each angle) is a rest start \[deg\] (default 3).
    pub rest_angle_deg: f64,
    /// ... and with both rates below this [rad/s] (default 0.5).
    pub rest_rate: f64,
    /// Arm bound of the plans \[deg\] (default 90): below the safety layer's trip (120), so
    /// that the MPC's tracking error on a plan at its bound does not trip the loop.
    pub theta_max_deg: f64,
    /// Plans from sampled anchor states added to the library at set-up (default 0: the seed
    /// plan from rest only; each costs tens of ms at set-up).
    pub anchors: usize,
    /// Times at which a re-plan is requested \[s\] (the scenario's request events; default
    /// none). A request during a swing-up re-plans from the current state.
    pub request_at_s: Vec<f64>,
    /// While the fallback swings up (a plan was discarded), ask again this often \[s\]
    /// (default 0.2; 0: never): the energy law brakes a spinning pendulum, and a state the
    /// planner could not handle within its budget becomes one it does.
    pub retry_interval_s: f64,
    /// ... when both rates are below this \[rad/s\] (default 15: the re-planner's cold
    /// solves are measured from rates up to 10 rad/s, much faster ones overrun the budget).
    pub retry_max_rate: f64,
}

impl Default for ReplanConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            driver: DriverKind::Auto,
            latency_ticks: 25,
            late_ticks: 2,
            max_iterations: 400,
            budget_ms: 200.0,
            tracking_theta_deg: 25.0,
            tracking_alpha_deg: 30.0,
            min_interval_s: 0.3,
            rest_angle_deg: 3.0,
            rest_rate: 0.5,
            theta_max_deg: 90.0,
            anchors: 0,
            request_at_s: Vec::new(),
            retry_interval_s: 0.2,
            retry_max_rate: 15.0,
        }
    }
}

impl ReplanConfig {
    /// Check every value; the error names the key.
    pub fn validate(&self) -> Result<(), ReplanSetupError> {
        let bad =
            |key: &'static str, problem: String| Err(ReplanSetupError::Invalid { key, problem });
        let s = qube_plant::limits::short;
        if !(1..=1000).contains(&self.latency_ticks) {
            return bad(
                "latency_ticks",
                format!("must be in 1..=1000, got {}", self.latency_ticks),
            );
        }
        if self.late_ticks > 100 {
            return bad(
                "late_ticks",
                format!("must be <= 100, got {}", self.late_ticks),
            );
        }
        if !(1..=100_000).contains(&self.max_iterations) {
            return bad(
                "max_iterations",
                format!("must be in 1..=100000, got {}", self.max_iterations),
            );
        }
        if !(self.budget_ms > 0.0 && self.budget_ms <= 10_000.0) {
            return bad(
                "budget_ms",
                format!("must be in (0, 10000], got {}", s(self.budget_ms)),
            );
        }
        for (key, v) in [
            ("tracking_theta_deg", self.tracking_theta_deg),
            ("tracking_alpha_deg", self.tracking_alpha_deg),
            ("rest_angle_deg", self.rest_angle_deg),
        ] {
            if !(v > 0.0 && v <= 180.0) {
                return bad(key, format!("must be in (0, 180], got {}", s(v)));
            }
        }
        for (key, v) in [
            ("min_interval_s", self.min_interval_s),
            ("rest_rate", self.rest_rate),
            ("retry_interval_s", self.retry_interval_s),
            ("retry_max_rate", self.retry_max_rate),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, format!("must be finite and >= 0, got {}", s(v)));
            }
        }
        if !(self.theta_max_deg >= 10.0 && self.theta_max_deg <= 120.0) {
            return bad(
                "theta_max_deg",
                format!("must be in [10, 120], got {}", s(self.theta_max_deg)),
            );
        }
        if self.anchors > 500 {
            return bad("anchors", format!("must be <= 500, got {}", self.anchors));
        }
        for (i, t) in self.request_at_s.iter().enumerate() {
            if !(*t >= 0.0 && t.is_finite()) {
                return bad(
                    "request_at_s",
                    format!("entry {i} must be finite and >= 0, got {}", s(*t)),
                );
            }
        }
        Ok(())
    }

    /// The triggers the supervisor checks.
    pub fn triggers(&self) -> ReplanTriggers {
        let mut req = [f64::INFINITY; MAX_REQUESTS];
        let mut times = self.request_at_s.clone();
        times.sort_by(f64::total_cmp);
        for (slot, t) in req.iter_mut().zip(times) {
            *slot = t;
        }
        ReplanTriggers {
            rest_angle: self.rest_angle_deg.to_radians(),
            rest_rate: self.rest_rate,
            tracking: [
                self.tracking_theta_deg.to_radians(),
                self.tracking_alpha_deg.to_radians(),
            ],
            min_interval_s: self.min_interval_s,
            last_tracking_t: f64::NEG_INFINITY,
            requests: req,
            next_request: 0,
            retry_interval_s: self.retry_interval_s,
            retry_max_rate: self.retry_max_rate,
            last_retry_t: f64::NEG_INFINITY,
        }
    }
}

/// The re-planned MPC's soft arm bound is the plans' bound plus this \[deg\] (at most the
/// swing-up MPC's own).
pub const MPC_THETA_MARGIN_DEG: f64 = 15.0;

/// Requested re-plans a scenario may list (later ones are ignored).
pub const MAX_REQUESTS: usize = 32;

/// Why a re-plan was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplanReason {
    /// The pendulum fell (left the catch set after a catch); the recovery re-plans.
    Fall,
    /// The tracked plan's error exceeded `[replan]`'s bounds.
    Tracking,
    /// The run started away from hanging rest.
    Start,
    /// Requested (a scenario event or the live command).
    Request,
    /// The fallback is swinging up after a discarded plan; asked again
    /// (`retry_interval_s`), or again at once after a plan whose projection no longer held.
    Retry,
}

impl ReplanReason {
    /// The reason's name in the log.
    pub fn as_str(self) -> &'static str {
        match self {
            ReplanReason::Fall => "fall",
            ReplanReason::Tracking => "tracking",
            ReplanReason::Start => "start",
            ReplanReason::Request => "request",
            ReplanReason::Retry => "retry",
        }
    }
}

/// What became of a handled plan (the `/replan` channel's `verdict`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplanVerdict {
    /// Solved, in time and within budget: the MPC tracks it.
    Applied,
    /// Solved, but it arrived past its start tick by more than `late_ticks`.
    Late,
    /// Not solved (or solved without a reference), or solved but refused by the MPC.
    Failed,
    /// Solved, but over the iteration or CPU budget.
    OverBudget,
    /// Projected along a plan that is no longer tracked.
    Stale,
}

impl ReplanVerdict {
    /// The verdict's name in the log and on the live channel.
    pub fn as_str(self) -> &'static str {
        match self {
            ReplanVerdict::Applied => "applied",
            ReplanVerdict::Late => "late",
            ReplanVerdict::Failed => "failed",
            ReplanVerdict::OverBudget => "over_budget",
            ReplanVerdict::Stale => "stale",
        }
    }
}

/// What the supervisor consults to decide when to re-plan (allocation-free, `Copy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplanTriggers {
    rest_angle: f64,
    rest_rate: f64,
    tracking: [f64; 2],
    min_interval_s: f64,
    last_tracking_t: f64,
    requests: [f64; MAX_REQUESTS],
    next_request: usize,
    retry_interval_s: f64,
    retry_max_rate: f64,
    last_retry_t: f64,
}

impl ReplanTriggers {
    /// True when `x` is hanging rest within the `rest_*` bounds.
    pub fn at_rest(&self, x: &State) -> bool {
        let a = qube_plant::angle::wrap_pi(x[1]);
        x[0].abs() <= self.rest_angle
            && a.abs() <= self.rest_angle
            && x[2].abs() <= self.rest_rate
            && x[3].abs() <= self.rest_rate
    }

    /// True when the tracking error `e` (`[theta, alpha]` \[rad\]) exceeds a bound and no
    /// tracking re-plan was asked for within `min_interval_s` before `t` (records `t` then).
    pub fn tracking_exceeded(&mut self, t: f64, e: [f64; 2]) -> bool {
        let over = e[0].abs() > self.tracking[0] || e[1].abs() > self.tracking[1];
        if over && t - self.last_tracking_t >= self.min_interval_s {
            self.last_tracking_t = t;
            return true;
        }
        false
    }

    /// True when the fallback has run for `retry_interval_s` since `since` (its engagement or
    /// the last retry) and the state `x` is slow enough for the planner
    /// (`retry_max_rate`); records `t` then.
    pub fn retry_due(&mut self, t: f64, since: f64, x: &State) -> bool {
        let due = self.retry_interval_s > 0.0
            && t - since.max(self.last_retry_t) >= self.retry_interval_s
            && x[2].abs() < self.retry_max_rate
            && x[3].abs() < self.retry_max_rate;
        if due {
            self.last_retry_t = t;
        }
        due
    }

    /// True once for each requested time at or before `t`.
    pub fn request_due(&mut self, t: f64) -> bool {
        if self.next_request < MAX_REQUESTS && self.requests[self.next_request] <= t {
            self.next_request += 1;
            return true;
        }
        false
    }
}

/// A loop-side hand-over for the supervisor: request plans, read the tracking error, drain
/// the events. Implemented by [`ReplanningMpc`]; allocation-free.
pub trait Replanning {
    /// Ask for a plan from `input`'s state (refused while one is in flight).
    fn request(&mut self, reason: ReplanReason, input: &ControlInput) -> Result<(), &'static str>;
    /// `[theta, alpha]` error from the tracked plan \[rad\] on the last tick (None when no
    /// plan is tracked).
    fn tracking_error(&self) -> Option<[f64; 2]>;
    /// The oldest plan event not taken yet.
    fn take_event(&mut self) -> Option<ReplanEvent>;
    /// A plan is tracked and its reference has reached its end (the upright it goes to): the
    /// MPC is holding the pendulum there.
    fn plan_ended(&self) -> bool;
    /// Plans handled so far.
    fn counts(&self) -> ReplanCounts;
    /// The fallback is running (no plan tracked, none in flight) since the returned time
    /// \[s\], after a plan discarded for its state (failed, over budget), not for being late
    /// (None otherwise): the supervisor's retries (`retry_interval_s`).
    fn fallback_since(&self) -> Option<f64>;
}

/// Plans handled: applied and discarded (late, failed, over budget), and requests refused
/// while one was in flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct ReplanCounts {
    /// Requests that reached the planner.
    pub requested: u64,
    /// Plans applied.
    pub applied: u64,
    /// Plans discarded.
    pub discarded: u64,
    /// Requests refused (one in flight).
    pub refused: u64,
}

/// One handled plan, for the `/replan` channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplanEvent {
    /// Time the plan was handled \[s\].
    pub t: f64,
    /// Tick the plan was handled.
    pub k: u64,
    /// Tick of the request.
    pub k_request: u64,
    /// Tick the plan starts at.
    pub k_start: u64,
    /// Why it was asked for.
    pub reason: ReplanReason,
    /// What became of the plan.
    pub verdict: ReplanVerdict,
    /// The re-planner's status.
    pub status: &'static str,
    /// Warm start used: `shifted`, `library`, `brake` or `none`.
    pub start: &'static str,
    /// SQP iterations over every attempt.
    pub iterations: u32,
    /// Wall time of the solve \[us\].
    pub solve_us: f64,
    /// CPU time of the solve \[us\].
    pub cpu_us: f64,
    /// FHOCP cost (NaN: none).
    pub cost: f64,
}

fn status_str(s: ReplanStatus) -> &'static str {
    use qube_ocp::nlp::SqpStatus as S;
    match s {
        ReplanStatus::Solved => "solved",
        ReplanStatus::DeadlineExceeded => "deadline_exceeded",
        ReplanStatus::OutsideArmBound => "outside_arm_bound",
        ReplanStatus::ArmBoundUnavoidable => "arm_bound_unavoidable",
        ReplanStatus::InvalidRequest => "invalid_request",
        ReplanStatus::Failed(f) => match f {
            S::Solved | S::Feasible => "failed_feasible",
            S::MaxIterations => "failed_max_iterations",
            S::TimeLimit => "failed_time_limit",
            S::LineSearchFailed => "failed_line_search",
            S::QpInfeasible => "failed_qp_infeasible",
            S::QpFailed => "failed_qp",
            S::NumericalError => "failed_numerical",
        },
    }
}

fn start_str(s: StartUsed) -> &'static str {
    match s {
        StartUsed::None => "none",
        StartUsed::Shifted => "shifted",
        StartUsed::Library { .. } => "library",
        StartUsed::Brake { .. } => "brake",
    }
}

/// This thread's CPU time.
fn thread_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec for the call to write.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(
        ts.tv_sec.max(0) as u64,
        ts.tv_nsec.clamp(0, 999_999_999) as u32,
    )
}

/// One request to the planner (`Copy`: it crosses to the worker without allocating).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanRequest {
    /// Tick of the request.
    pub k: u64,
    /// Tick the plan starts at (its state `x0` is the prediction for it).
    pub k_start: u64,
    /// Initial state of the plan (the estimate projected to `k_start`).
    pub x0: State,
    /// Why.
    pub reason: ReplanReason,
    /// The plan being followed: its id and the time since its start at `k_start` \[s\] (a
    /// warm start when it is the planner's last plan).
    pub follow: Option<(u64, f64)>,
    /// Wall-clock budget of the solve (the thread driver's; None inline).
    pub deadline: Option<Duration>,
}

/// The planner's answer: the request, the solve's report and, when solved, the reference.
#[derive(Debug)]
pub struct PlanResult {
    /// The request it answers.
    pub request: PlanRequest,
    /// Id of the plan (for shifted warm starts).
    pub id: u64,
    /// What the re-planner did.
    pub outcome: ReplanOutcome,
    /// CPU time of the solve.
    pub cpu: Duration,
    /// The plan on the loop's grid (None unless solved).
    pub reference: Option<RefTrajectory>,
}

/// The one planning algorithm both drivers run (see the module docs).
pub struct Planner {
    rp: Replanner,
    model: Model,
    out: Trajectory,
    last: Trajectory,
    last_id: u64,
    next_id: u64,
}

impl Planner {
    /// The re-planner on the 2 s re-planning problem for the design parameters `p`, its
    /// library seeded with the plan from rest and `anchors` plans from sampled states.
    pub fn new(p: &Params, theta_max_deg: f64, anchors: usize) -> Result<Self, ReplanError> {
        let problem = Problem {
            theta_max_deg,
            ..Problem::replanning()
        };
        let mut rp = Replanner::new(&problem, p, ReplanSettings::default())?;
        if anchors > 0 {
            let theta_max = 0.75 * problem.theta_max_deg.to_radians();
            rp.extend_library(&anchor_states(anchors, theta_max, 8.0));
        }
        let out = rp.new_plan();
        let last = rp.new_plan();
        Ok(Self {
            rp,
            model: Model::new(p),
            out,
            last,
            last_id: 0,
            next_id: 1,
        })
    }

    /// Solve `req` (allocates the reference; off the loop, or inline in simulation).
    pub fn solve(&mut self, req: &PlanRequest) -> PlanResult {
        let c0 = thread_cpu();
        let deadline = req.deadline.map(|d| Instant::now() + d);
        let start = match req.follow {
            Some((id, elapsed)) if id == self.last_id && id != 0 => Start::Shifted {
                plan: &self.last,
                elapsed,
            },
            _ => Start::Library,
        };
        let mut r = Request::new(req.x0, start);
        r.deadline = deadline;
        let outcome = self.rp.replan(&r, &mut self.out);
        let cpu = thread_cpu().saturating_sub(c0);
        let id = self.next_id;
        self.next_id += 1;
        let reference = if outcome.status == ReplanStatus::Solved {
            let rs = &self.out.resim;
            let xs: Vec<State> = rs.x.iter().map(|x| State::from(*x)).collect();
            RefTrajectory::new(&self.model, &rs.t, &xs, &rs.u).ok()
        } else {
            None
        };
        if reference.is_some() {
            std::mem::swap(&mut self.out, &mut self.last);
            self.last_id = id;
        }
        PlanResult {
            request: *req,
            id,
            outcome,
            cpu,
            reference,
        }
    }
}

/// Runs the planner for the loop: never blocks the loop.
pub trait PlanDriver: Send {
    /// Hand `req` to the planner; false when one is in flight (nothing sent).
    fn request(&mut self, req: PlanRequest) -> bool;
    /// The answer to the request in flight if it is there for tick `k` (the inline driver
    /// holds it back until its start tick).
    fn poll(&mut self, k: u64) -> Option<Box<PlanResult>>;
    /// A request is in flight.
    fn in_flight(&self) -> bool;
}

/// The deterministic driver: solves when asked, releases the result at the plan's start tick
/// (the modelled latency).
pub struct InlineDriver {
    planner: Planner,
    pending: Option<Box<PlanResult>>,
}

impl InlineDriver {
    /// Around `planner`.
    pub fn new(planner: Planner) -> Self {
        Self {
            planner,
            pending: None,
        }
    }
}

impl PlanDriver for InlineDriver {
    fn request(&mut self, req: PlanRequest) -> bool {
        if self.pending.is_some() {
            return false;
        }
        // No wall-clock deadline: the budgets are judged on the result (reproducible).
        let req = PlanRequest {
            deadline: None,
            ..req
        };
        self.pending = Some(Box::new(self.planner.solve(&req)));
        true
    }
    fn poll(&mut self, k: u64) -> Option<Box<PlanResult>> {
        match &self.pending {
            Some(p) if p.request.k_start <= k => self.pending.take(),
            _ => None,
        }
    }
    fn in_flight(&self) -> bool {
        self.pending.is_some()
    }
}

/// The worker-thread driver: requests and answers cross through single-slot lock-free queues;
/// the worker parks between requests and is woken by the loop (`unpark`: no lock, no
/// allocation).
pub struct ThreadDriver {
    req_tx: Producer<PlanRequest>,
    res_rx: Consumer<Box<PlanResult>>,
    worker: std::thread::Thread,
    join: Option<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    in_flight: bool,
    held: Option<Box<PlanResult>>,
}

impl ThreadDriver {
    /// Start the worker around `planner`.
    pub fn spawn(planner: Planner) -> Result<Self, ReplanSetupError> {
        Self::spawn_with_delay(planner, Duration::ZERO)
    }

    /// [`Self::spawn`] with `delay` of sleep added to every solve: a planner forced slow
    /// (tests of the loop's independence).
    pub fn spawn_with_delay(
        mut planner: Planner,
        delay: Duration,
    ) -> Result<Self, ReplanSetupError> {
        let (req_tx, mut req_rx) = RingBuffer::<PlanRequest>::new(1);
        let (mut res_tx, res_rx) = RingBuffer::<Box<PlanResult>>::new(1);
        let stop = Arc::new(AtomicBool::new(false));
        let stop_w = stop.clone();
        let join = crate::rt::placement::spawn_non_loop("qube-planner", move || {
            while !stop_w.load(Ordering::Acquire) {
                match req_rx.pop() {
                    Ok(req) => {
                        let r = Box::new(planner.solve(&req));
                        if !delay.is_zero() {
                            std::thread::sleep(delay);
                        }
                        // The loop takes every answer before it sends the next request, so
                        // the slot is free; if not, the answer is dropped (never waited for).
                        let _ = res_tx.push(r);
                    }
                    Err(_) => std::thread::park_timeout(Duration::from_millis(20)),
                }
            }
        })
        .map_err(|e| ReplanSetupError::Thread(e.to_string()))?;
        Ok(Self {
            req_tx,
            res_rx,
            worker: join.thread().clone(),
            join: Some(join),
            stop,
            in_flight: false,
            held: None,
        })
    }
}

impl PlanDriver for ThreadDriver {
    fn request(&mut self, req: PlanRequest) -> bool {
        if self.in_flight || self.held.is_some() {
            return false;
        }
        if self.req_tx.push(req).is_err() {
            return false;
        }
        self.in_flight = true;
        self.worker.unpark();
        true
    }
    fn poll(&mut self, k: u64) -> Option<Box<PlanResult>> {
        if self.held.is_none() {
            if let Ok(r) = self.res_rx.pop() {
                self.in_flight = false;
                self.held = Some(r);
            }
        }
        match &self.held {
            Some(p) if p.request.k_start <= k => self.held.take(),
            _ => None,
        }
    }
    fn in_flight(&self) -> bool {
        self.in_flight || self.held.is_some()
    }
}

impl Drop for ThreadDriver {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        self.worker.unpark();
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// What the re-planning controller is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// A plan is on its way; the motor is off (the projection's assumption).
    Waiting,
    /// Tracking plan `id`, which started at tick `k_start`.
    Tracking { id: u64, k_start: u64 },
    /// No plan: the fallback (the energy law) swings up.
    Fallback,
}

/// Events kept until the engine takes them (a burst beyond is counted, not stored).
const EVENT_SLOTS: usize = 8;

/// The recovery controller of a re-planning stack (see the module docs).
pub struct ReplanningMpc {
    mpc: MpcController<NativeWithRescue>,
    fallback: Box<dyn Controller>,
    driver: Box<dyn PlanDriver>,
    model: Model,
    ts: f64,
    latency: u32,
    late: u32,
    max_iterations: usize,
    budget: Duration,
    phase: Phase,
    events: [Option<ReplanEvent>; EVENT_SLOTS],
    counts: ReplanCounts,
    tracking_error: Option<[f64; 2]>,
    /// The fallback ran on the last tick (for `after_write`).
    fallback_ran: bool,
    mpc_ran: bool,
    /// When the fallback was engaged \[s\].
    fallback_t: f64,
    /// The last plan was discarded for being late: the machine, not the state, is the
    /// problem, and a retry would only stop the fallback's motor again for nothing.
    last_late: bool,
    /// The last tick a plan in flight is waited for (its start tick plus `late_ticks`).
    wait_until: u64,
}

impl ReplanningMpc {
    /// A re-planning recovery: the trajectory MPC with `settings` on the design parameters
    /// `p` (its reference replaced by every applied plan),
    /// `fallback` when no plan is there, plans from `driver`.
    pub fn new(
        p: &Params,
        settings: LtvSettings,
        cfg: &ReplanConfig,
        fallback: Box<dyn Controller>,
        driver: Box<dyn PlanDriver>,
    ) -> Result<(Self, ArtefactReceiver), ReplanSetupError> {
        cfg.validate()?;
        let model = Model::new(p);
        // Until the first plan the MPC holds the upright set point, which it never tracks:
        // the controller waits for a plan or runs the fallback.
        let upright = Reference::set_point(&model, 0.0)
            .map_err(|e| ReplanSetupError::Stack(e.to_string()))?;
        let mpc = LtvMpc::new(
            model,
            settings,
            upright,
            NativeWithRescue::new(settings.horizon),
        )
        .map_err(|e| ReplanSetupError::Stack(e.to_string()))?;
        let (mpc, rx) = MpcController::new("mpc-replan", mpc);
        Ok((
            Self {
                mpc,
                fallback,
                driver,
                model,
                ts: p.Ts,
                latency: cfg.latency_ticks,
                late: cfg.late_ticks,
                max_iterations: cfg.max_iterations,
                budget: Duration::from_secs_f64(cfg.budget_ms * 1e-3),
                phase: Phase::Fallback,
                events: [None; EVENT_SLOTS],
                counts: ReplanCounts::default(),
                tracking_error: None,
                fallback_ran: false,
                mpc_ran: false,
                fallback_t: 0.0,
                last_late: false,
                wait_until: 0,
            },
            rx,
        ))
    }

    fn engage_fallback(&mut self, x: &State, t: f64) {
        self.phase = Phase::Fallback;
        self.fallback_t = t;
        self.fallback.engage(x, t);
    }

    /// Re-plan from `input` at once with the motor held off meanwhile (the tracked plan is
    /// given up); the fallback when the request cannot be made.
    fn replan_now(&mut self, reason: ReplanReason, input: &ControlInput) {
        self.phase = Phase::Waiting;
        if self.request(reason, input).is_err() {
            self.engage_fallback(&input.x, input.t);
        }
    }

    fn push_event(&mut self, e: ReplanEvent) {
        if let Some(slot) = self.events.iter_mut().find(|s| s.is_none()) {
            *slot = Some(e);
        }
    }

    /// Take the planner's answer if it is due at `input`'s tick: apply it or discard it.
    fn receive(&mut self, input: &ControlInput) {
        let Some(mut res) = self.driver.poll(input.k) else {
            return;
        };
        let o = res.outcome;
        let req = res.request;
        // A plan projected along the plan being tracked is stale when that plan is no longer
        // tracked (its MPC failed, or the recovery was switched out and in again).
        let stale = req.follow.is_some_and(
            |(id, _)| !matches!(self.phase, Phase::Tracking { id: now, .. } if now == id),
        );
        let mut verdict = if o.status != ReplanStatus::Solved || res.reference.is_none() {
            ReplanVerdict::Failed
        } else if stale {
            ReplanVerdict::Stale
        } else if o.iterations > self.max_iterations || res.cpu > self.budget {
            ReplanVerdict::OverBudget
        } else if input.k > req.k_start + self.late as u64 {
            ReplanVerdict::Late
        } else {
            ReplanVerdict::Applied
        };
        let mut applied = false;
        if verdict == ReplanVerdict::Applied {
            let r = res.reference.take().expect("checked");
            let m = self.mpc.mpc_mut();
            let tau = (input.k - req.k_start) as f64 * self.ts;
            if m.set_reference(Reference::Trajectory(r)).is_ok() && m.reset(tau, &input.x).is_ok() {
                self.phase = Phase::Tracking {
                    id: res.id,
                    k_start: req.k_start,
                };
                applied = true;
            } else {
                // The MPC refused the reference or the reset.
                verdict = ReplanVerdict::Failed;
            }
        }
        self.last_late = verdict == ReplanVerdict::Late;
        if applied {
            self.counts.applied += 1;
        } else {
            self.counts.discarded += 1;
        }
        self.push_event(ReplanEvent {
            t: input.t,
            k: input.k,
            k_request: req.k,
            k_start: req.k_start,
            reason: req.reason,
            verdict,
            status: status_str(o.status),
            start: start_str(o.start),
            iterations: o.iterations.min(u32::MAX as usize) as u32,
            solve_us: o.solve_time.as_secs_f64() * 1e6,
            cpu_us: res.cpu.as_secs_f64() * 1e6,
            cost: o.cost,
        });
        if !applied && self.phase == Phase::Waiting {
            if verdict == ReplanVerdict::Stale {
                // Solved for a state that will not come: again from here, at once.
                self.replan_now(ReplanReason::Retry, input);
            } else {
                self.engage_fallback(&input.x, input.t);
            }
        }
        // `res` (and an unused reference) is freed here: a free, no allocation.
    }
}

impl Controller for ReplanningMpc {
    fn name(&self) -> &'static str {
        match self.phase {
            Phase::Tracking { .. } => "mpc-replan",
            Phase::Waiting => "replan-wait",
            Phase::Fallback => self.fallback.name(),
        }
    }

    fn engage(&mut self, x: &State, t: f64) {
        // A plan still in flight is for this engagement (requested at the start or at the
        // fall): wait for it; otherwise the fallback until one is requested.
        self.tracking_error = None;
        if self.driver.in_flight() {
            self.phase = Phase::Waiting;
        } else {
            self.engage_fallback(x, t);
        }
    }

    fn update(&mut self, input: &ControlInput) -> Outcome {
        self.receive(input);
        self.fallback_ran = false;
        self.mpc_ran = false;
        match self.phase {
            // A plan that has not come by the last tick it could still be applied on will be
            // discarded as late: the fallback from here instead of the motor off.
            Phase::Waiting if input.k > self.wait_until => {
                self.engage_fallback(&input.x, input.t);
                self.tracking_error = None;
                self.fallback_ran = true;
                self.fallback.update(input)
            }
            Phase::Waiting => {
                self.tracking_error = None;
                Outcome::Command(0.0)
            }
            Phase::Tracking { .. } => {
                self.mpc_ran = true;
                let o = self.mpc.update(input);
                self.tracking_error = self.mpc.tracking_error();
                match o {
                    // The plan's MPC gave up (the pendulum outside its catch set, a failed
                    // solve): a plan from where the pendulum is, the motor off until it comes
                    // (a plan in flight was projected along the given-up plan: it is stale).
                    Outcome::Failed(_) => {
                        self.tracking_error = None;
                        if self.driver.in_flight() {
                            self.phase = Phase::Waiting;
                        } else {
                            self.replan_now(ReplanReason::Tracking, input);
                        }
                        Outcome::Command(0.0)
                    }
                    o => o,
                }
            }
            Phase::Fallback => {
                self.tracking_error = None;
                self.fallback_ran = true;
                self.fallback.update(input)
            }
        }
    }

    fn after_write(&mut self) {
        if self.mpc_ran {
            self.mpc.after_write();
        }
        if self.fallback_ran {
            self.fallback.after_write();
        }
    }

    fn stats(&self) -> Option<ControllerStats> {
        self.mpc.stats()
    }

    fn tick_info(&self) -> Option<TickInfo> {
        match self.phase {
            Phase::Tracking { .. } if self.mpc_ran => self.mpc.tick_info(),
            _ => None,
        }
    }

    fn plan(&self, out: &mut Plan) -> bool {
        match self.phase {
            Phase::Tracking { .. } => self.mpc.plan(out),
            _ => false,
        }
    }

    fn replanning(&mut self) -> Option<&mut dyn Replanning> {
        Some(self)
    }

    fn replanning_ref(&self) -> Option<&dyn Replanning> {
        Some(self)
    }
}

impl Replanning for ReplanningMpc {
    fn request(&mut self, reason: ReplanReason, input: &ControlInput) -> Result<(), &'static str> {
        if self.driver.in_flight() {
            self.counts.refused += 1;
            return Err("a re-plan is in flight");
        }
        if !input.x.iter().all(|v| v.is_finite()) {
            self.counts.refused += 1;
            return Err("non-finite estimate");
        }
        let l = self.latency as u64;
        let k_start = input.k + l;
        let (x0, follow) = match self.phase {
            // Tracking: the MPC's own prediction of the state at the start tick (it goes on
            // tracking the current plan meanwhile), and that plan as the warm start.
            Phase::Tracking { id, k_start: k0 } => {
                let xs = self.mpc.mpc().nominal_states();
                let x0 = xs[(l as usize).min(xs.len() - 1)];
                (x0, Some((id, (k_start - k0) as f64 * self.ts)))
            }
            // Otherwise the motor is held off until the plan starts: free motion on the model.
            Phase::Waiting | Phase::Fallback => {
                let mut x = input.x;
                for _ in 0..l {
                    x = step(&self.model, Method::Rk4, &x, 0.0, self.ts);
                }
                self.phase = Phase::Waiting;
                (x, None)
            }
        };
        let req = PlanRequest {
            k: input.k,
            k_start,
            x0,
            reason,
            follow,
            deadline: Some(Duration::from_secs_f64(l as f64 * self.ts)),
        };
        if !self.driver.request(req) {
            self.counts.refused += 1;
            return Err("the planner is busy");
        }
        self.wait_until = k_start + self.late as u64;
        self.counts.requested += 1;
        Ok(())
    }

    fn tracking_error(&self) -> Option<[f64; 2]> {
        self.tracking_error
    }

    fn take_event(&mut self) -> Option<ReplanEvent> {
        let e = self.events[0].take();
        if e.is_some() {
            self.events.rotate_left(1);
        }
        e
    }

    fn counts(&self) -> ReplanCounts {
        self.counts
    }

    fn plan_ended(&self) -> bool {
        let m = self.mpc.mpc();
        matches!(self.phase, Phase::Tracking { .. }) && m.reference().at_end(m.time())
    }

    fn fallback_since(&self) -> Option<f64> {
        let idle = self.phase == Phase::Fallback && !self.driver.in_flight() && !self.last_late;
        idle.then_some(self.fallback_t)
    }
}

/// The driver `cfg` asks for on a run on the real-time clock (`realtime`) or not.
pub fn driver_for(
    cfg: &ReplanConfig,
    planner: Planner,
    realtime: bool,
) -> Result<Box<dyn PlanDriver>, ReplanSetupError> {
    let thread = match cfg.driver {
        DriverKind::Auto => realtime,
        DriverKind::Thread => true,
        DriverKind::Inline => false,
    };
    Ok(if thread {
        Box::new(ThreadDriver::spawn(planner)?)
    } else {
        Box::new(InlineDriver::new(planner))
    })
}

/// Check `[replan]` against the stack: valid keys, and a trajectory MPC swing-up whose
/// settings the re-planned MPC takes.
pub fn check_stack(
    cfg: &ReplanConfig,
    swingup: Option<&crate::scenario::SwingUpSpec>,
) -> Result<(), ReplanSetupError> {
    cfg.validate()?;
    match swingup {
        Some(crate::scenario::SwingUpSpec::Mpc(_)) => Ok(()),
        _ if !cfg.enabled => Ok(()),
        _ => Err(ReplanSetupError::Stack(
            "needs [controller.swingup] kind = \"mpc\" (the re-planned plans are tracked with its settings)"
                .into(),
        )),
    }
}

/// The re-planning recovery of a scenario: the planner on the design parameters `p`, its
/// driver for the clock, the MPC with the swing-up MPC's settings, `fallback` (the stack's
/// recovery, the energy law by default) when no plan is there; with the supervisor's
/// triggers.
pub fn build_recovery(
    cfg: &ReplanConfig,
    p: &Params,
    swingup: Option<&crate::scenario::SwingUpSpec>,
    fallback: Option<Box<dyn Controller>>,
    realtime: bool,
) -> Result<(Box<dyn Controller>, ArtefactReceiver, ReplanTriggers), ReplanSetupError> {
    check_stack(cfg, swingup)?;
    let Some(crate::scenario::SwingUpSpec::Mpc(spec)) = swingup else {
        return Err(ReplanSetupError::Stack("needs an MPC swing-up".into()));
    };
    let fallback = fallback.ok_or_else(|| {
        ReplanSetupError::Stack("needs a recovery swing-up to fall back on".into())
    })?;
    let mut settings = crate::scenario_mpc::settings(spec, realtime)
        .map_err(|e| ReplanSetupError::Stack(format!("[controller.swingup] {e}")))?;
    // The MPC's soft arm bound a little beyond the plans': it pushes back before the trip.
    settings.theta_max = settings
        .theta_max
        .min((cfg.theta_max_deg + MPC_THETA_MARGIN_DEG).to_radians());
    let planner = Planner::new(p, cfg.theta_max_deg, cfg.anchors)?;
    let driver = driver_for(cfg, planner, realtime)?;
    let (c, rx) = ReplanningMpc::new(p, settings, cfg, fallback, driver)?;
    Ok((Box::new(c), rx, cfg.triggers()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{EnergySwingUp, EnergySwingUpConfig};
    use std::f64::consts::PI;

    fn input(x: State, k: u64) -> ControlInput {
        ControlInput {
            t: k as f64 * 2e-3,
            k,
            x,
            theta_meas: x[0],
            alpha_meas: x[1],
            theta_ref: 0.0,
            theta_ref_dot: 0.0,
            u_prev: 0.0,
            vsat: 10.0,
            u_dist: 0.0,
        }
    }

    fn controller(driver: Box<dyn PlanDriver>, p: &Params) -> ReplanningMpc {
        let fallback = Box::new(EnergySwingUp::new(EnergySwingUpConfig::design(p), p));
        let s = LtvSettings {
            realtime: false,
            ..Default::default()
        };
        ReplanningMpc::new(p, s, &ReplanConfig::default(), fallback, driver)
            .unwrap()
            .0
    }

    /// A planner forced slow (300 ms per plan, the budget is 25 + 2 ticks): the loop's ticks
    /// never wait for it (each returns at once, the motor held off, then the energy law), and
    /// the plan, when it comes, is discarded as late and counted.
    #[test]
    fn a_slow_planner_is_not_waited_for_and_its_late_plan_is_discarded() {
        let p = Params::default();
        let planner = Planner::new(&p, 90.0, 0).unwrap();
        let driver = ThreadDriver::spawn_with_delay(planner, Duration::from_millis(300)).unwrap();
        let mut c = controller(Box::new(driver), &p);
        let m = Model::new(&p);
        let mut x = State::new(0.0, 0.3, 0.0, 0.0);
        c.engage(&x, 0.0);
        assert_eq!(c.name(), "energy");
        c.request(ReplanReason::Request, &input(x, 0)).unwrap();
        assert_eq!(
            c.request(ReplanReason::Request, &input(x, 0)),
            Err("a re-plan is in flight")
        );
        let mut worst = Duration::ZERO;
        let mut names = Vec::new();
        for k in 0..300 {
            let t0 = Instant::now();
            let o = c.update(&input(x, k));
            worst = worst.max(t0.elapsed());
            let Outcome::Command(u) = o else {
                panic!("tick {k}: {o:?}")
            };
            c.after_write();
            names.push(c.name());
            x = step(&m, Method::Rk4, &x, u, 2e-3);
            std::thread::sleep(Duration::from_millis(2));
        }
        // Far below the planner's 300 ms: no tick waited for it.
        assert!(worst < Duration::from_millis(50), "{worst:?}");
        assert_eq!(names[0], "replan-wait");
        assert_eq!(names[299], "energy");
        let e = c.take_event().expect("the late plan was handled");
        assert_eq!(
            (e.verdict, e.reason),
            (ReplanVerdict::Late, ReplanReason::Request)
        );
        assert!(e.k > e.k_start + 2, "{e:?}");
        assert!(c.take_event().is_none());
        let n = c.counts();
        assert_eq!(
            (n.requested, n.applied, n.discarded, n.refused),
            (1, 0, 1, 1)
        );
    }

    /// The inline driver releases a plan exactly at its start tick; solved from a displaced
    /// hanging state it is applied, and the MPC tracks it from there.
    #[test]
    fn an_inline_plan_is_applied_at_its_start_tick() {
        let p = Params::default();
        let planner = Planner::new(&p, 90.0, 0).unwrap();
        let mut c = controller(Box::new(InlineDriver::new(planner)), &p);
        let m = Model::new(&p);
        let mut x = State::new(0.2, 0.5, 0.0, 1.0);
        c.engage(&x, 0.0);
        c.request(ReplanReason::Start, &input(x, 0)).unwrap();
        let mut max_up = f64::INFINITY;
        for k in 0..1200u64 {
            let Outcome::Command(u) = c.update(&input(x, k)) else {
                panic!("tick {k}")
            };
            if k < 25 {
                assert_eq!((u, c.name()), (0.0, "replan-wait"), "tick {k}");
            } else {
                assert_eq!(c.name(), "mpc-replan", "tick {k}");
            }
            c.after_write();
            x = step(&m, Method::Rk4, &x, u, 2e-3);
            if k > 1100 {
                max_up = max_up.min(crate::types::alpha_up(x[1]).abs());
            }
        }
        let e = c.take_event().unwrap();
        assert_eq!(
            (e.verdict, e.status, e.k, e.k_start),
            (ReplanVerdict::Applied, "solved", 25, 25)
        );
        assert!(c.plan_ended());
        // On the design model the plan is tracked up: upright at the end.
        assert!(crate::types::alpha_up(x[1]).abs() < 0.05, "{x:?}");
        assert!(max_up < 0.05);
    }

    #[test]
    fn config_errors_name_the_key() {
        let bad = |f: fn(&mut ReplanConfig), key: &str| {
            let mut c = ReplanConfig::default();
            f(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("key `{key}`")), "{e}");
        };
        bad(|c| c.latency_ticks = 0, "latency_ticks");
        bad(|c| c.max_iterations = 0, "max_iterations");
        bad(|c| c.tracking_alpha_deg = f64::NAN, "tracking_alpha_deg");
        bad(|c| c.request_at_s = vec![1.0, -2.0], "request_at_s");
        assert!(ReplanConfig::default().validate().is_ok());
    }

    #[test]
    fn triggers_rate_limit_and_fire_requests_once() {
        let cfg = ReplanConfig {
            request_at_s: vec![2.0, 1.0],
            ..Default::default()
        };
        let mut t = cfg.triggers();
        assert!(t.at_rest(&State::new(0.01, 2.0 * PI + 0.01, 0.1, 0.0)));
        assert!(!t.at_rest(&State::new(0.0, 0.2, 0.0, 0.0)));
        let big = [0.0, 40f64.to_radians()];
        assert!(!t.tracking_exceeded(0.0, [0.1, 0.1]));
        assert!(t.tracking_exceeded(0.0, big));
        assert!(!t.tracking_exceeded(0.1, big));
        assert!(t.tracking_exceeded(0.31, big));
        assert!(!t.request_due(0.5));
        assert!(t.request_due(1.0) && !t.request_due(1.5));
        assert!(t.request_due(3.0) && !t.request_due(4.0));
    }
}
