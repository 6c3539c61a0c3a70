//! The supervisor: a state machine over the controllers.
//!
//! `Idle -> SwingUp -> Catch -> Balance -> (Fall -> SwingUp)`, `Track` for arm control with the
//! pendulum hanging, and `Fault` (entered when the safety layer latches).
//!
//! * Hand-over to the stabiliser when the pendulum enters the catch window
//!   (`|alpha_up| < catch_angle` and `|alpha_dot| < catch_rate`, with the arm-rate and
//!   receding-rate bounds) and the stabiliser predicts its catch keeps the arm within
//!   `catch_theta_max_deg` ([`Controller::predicted_excursion`]); a refused pass stays
//!   refused until the pendulum leaves the window.
//! * `Catch` becomes `Balance` once the stabiliser has held the pendulum for `settle_s`; in
//!   `Balance` the balance controller runs (an MPC, say), or the stabiliser if there is none.
//! * Fall back to the stabiliser whenever the active controller fails, finishes or misses its
//!   budget (typed [`Outcome`]); the stabiliser runs on that same tick, so no sample is lost.
//!   A balance controller that failed is not re-engaged until the next swing-up.
//! * The stabiliser is trusted only in its catch set: a swing-up controller that *fails* (or
//!   misses its budget) while the pendulum is outside the catch window gets the safe input
//!   instead: the motor off (`Fall`, with the failure as the logged reason), then a new
//!   swing-up after `fall_hold_s`. (A swing-up that *finishes*, e.g. the end of a replayed
//!   sequence, hands over to the stabiliser as designed.)
//! * A deadline miss charged to the decide or prepare phase of the swing-up or balance
//!   controller ([`Supervisor::deadline_missed`]) is a budget overrun seen by the loop: on the
//!   next tick the supervisor falls back as above (reason `deadline miss in <phase>`); misses
//!   charged to other phases, or to the stabiliser or tracker, change nothing (`crate::rt::miss`).
//! * [`Supervisor::after_write`] forwards the loop's post-write hook to the controllers whose
//!   `update` ran on the tick (the MPC prepares its next sample there).
//! * Detect a fall (`|alpha_up| > fall_angle` while upright) and swing up again after
//!   `fall_hold_s`, with the *recovery* swing-up when the stack has one: an open-loop replay
//!   or a trajectory-tracking MPC is planned from rest hanging down, which a fallen pendulum
//!   is not, so those stacks swing up again with the energy law (any state), and the primary
//!   swing-up runs again only after a start or a reset.
//!
//! Every transition is recorded with its reason into a buffer preallocated at construction;
//! nothing here allocates per tick.

use crate::control::{ControlInput, Controller, Outcome, Plan, Tuning};
use crate::types::{alpha_up, Fault, Mode, Phase, Reason, Transition};
use qube_plant::files::KeyError;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Which mode the supervisor starts in after the start-up hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StartMode {
    /// Swing up from hanging, then catch and balance.
    #[default]
    SwingUp,
    /// Start balancing as soon as the pendulum is in the catch window (starts near upright).
    Balance,
    /// Arm position control, pendulum hanging.
    Track,
}

/// Supervisor settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    /// What the run starts with (TOML `[supervisor] start`: `swing_up`, default, `balance` or
    /// `track`).
    pub start: StartMode,
    /// Motor-off hold at start-up \[s\] (lets the estimator settle).
    pub idle_s: f64,
    /// Catch window half-width around upright \[deg\].
    pub catch_angle_deg: f64,
    /// Catch window bound on |alpha_dot| [rad/s].
    pub catch_rate: f64,
    /// Catch window bound on |theta_dot| [rad/s]: an arm swinging out fast when the pendulum
    /// passes the top would carry the soft stabiliser past the travel limit, so that pass is
    /// skipped and the swing-up brings the pendulum round again.
    pub catch_arm_rate: f64,
    /// Catch window bound on |alpha_dot| [rad/s] for a pendulum moving *away* from upright
    /// (`alpha_up alpha_dot > 0`, it has passed the top): catching it takes the stabiliser's
    /// full voltage to turn it round, which on a heavy arm runs the arm out of travel, so such
    /// a pass is left to the swing-up unless it is this slow.
    pub catch_receding_rate: f64,
    /// A swing is handed to the stabiliser only when the stabiliser predicts (on its model of
    /// the closed loop, [`Controller::predicted_excursion`]) that the arm stays within this
    /// `|theta|` \[deg\] while it catches: a pendulum that arrives at the top with the arm far
    /// out and still moving outward would carry the catch into the travel limit, so that pass
    /// is left to the swing-up, which brings the arm back and the pendulum round again.
    /// Stabilisers without a model are not asked.
    pub catch_theta_max_deg: f64,
    /// Time in `Catch` before `Balance` \[s\].
    pub settle_s: f64,
    /// A pendulum further than this from upright while balancing has fallen \[deg\].
    pub fall_angle_deg: f64,
    /// Motor-off hold after a fall before swinging up again \[s\].
    pub fall_hold_s: f64,
    /// Time budget of the non-stabiliser controllers \[us\]; enforced in real time only (in
    /// simulated time it would make runs depend on the host's speed).
    pub budget_us: Option<f64>,
    /// Ticks in a row the running stabiliser may fail (a late or failed solve) while its last
    /// good command is held; one more latches `stabiliser_failed`. A single late answer of a
    /// balancing stabiliser is a transient a real loop rides through (20 ms of a held command
    /// do not drop a balanced pendulum); 0 latches on the first failure.
    pub stabiliser_hold_ticks: u32,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            start: StartMode::SwingUp,
            idle_s: 0.01,
            catch_angle_deg: 10.0,
            catch_rate: 8.0,
            catch_arm_rate: 20.0,
            catch_receding_rate: 3.0,
            catch_theta_max_deg: 90.0,
            settle_s: 0.5,
            fall_angle_deg: 30.0,
            fall_hold_s: 0.1,
            budget_us: None,
            stabiliser_hold_ticks: 10,
        }
    }
}

impl SupervisorConfig {
    /// Whether a state (pendulum angle `alpha` \[rad\], arm rate `theta_dot` and pendulum rate
    /// `alpha_dot` \[rad/s\]) is in the catch window: the pendulum within `catch_angle_deg` of
    /// upright and slower than `catch_rate` (than `catch_receding_rate` when it moves away from
    /// the top), the arm slower than `catch_arm_rate`. The supervisor hands a swing-up to the
    /// stabiliser only here; offline tools ask the same of a planned trajectory.
    pub fn in_catch_window(&self, alpha: f64, theta_dot: f64, alpha_dot: f64) -> bool {
        let au = alpha_up(alpha);
        let receding = au * alpha_dot > 0.0;
        au.abs() < self.catch_angle_deg.to_radians()
            && alpha_dot.abs() < self.catch_rate
            && (!receding || alpha_dot.abs() < self.catch_receding_rate)
            && theta_dot.abs() < self.catch_arm_rate
    }

    /// Check the values (finite, non-negative durations and thresholds; the message names the
    /// key).
    pub fn validate(&self) -> Result<(), KeyError> {
        let nonneg = [
            ("idle_s", self.idle_s),
            ("settle_s", self.settle_s),
            ("fall_hold_s", self.fall_hold_s),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(KeyError::new(
                    k,
                    format!(
                        "must be finite and >= 0, got {}",
                        qube_plant::limits::short(v)
                    ),
                ));
            }
        }
        if !(self.catch_angle_deg > 0.0 && self.catch_angle_deg < 90.0) {
            return Err(KeyError::new(
                "catch_angle_deg",
                format!(
                    "must be in (0, 90), got {}",
                    qube_plant::limits::short(self.catch_angle_deg)
                ),
            ));
        }
        if !(self.catch_receding_rate >= 0.0 && self.catch_receding_rate.is_finite()) {
            return Err(KeyError::new(
                "catch_receding_rate",
                format!(
                    "must be finite and >= 0, got {}",
                    qube_plant::limits::short(self.catch_receding_rate)
                ),
            ));
        }
        if !(self.catch_theta_max_deg > 0.0 && self.catch_theta_max_deg <= 180.0) {
            return Err(KeyError::new(
                "catch_theta_max_deg",
                format!(
                    "must be in (0, 180], got {}",
                    qube_plant::limits::short(self.catch_theta_max_deg)
                ),
            ));
        }
        if !(self.catch_rate > 0.0 && self.catch_rate.is_finite()) {
            return Err(KeyError::new(
                "catch_rate",
                format!(
                    "must be > 0, got {}",
                    qube_plant::limits::short(self.catch_rate)
                ),
            ));
        }
        if !(self.fall_angle_deg > self.catch_angle_deg && self.fall_angle_deg <= 180.0) {
            return Err(KeyError::new(
                "fall_angle_deg",
                format!(
                    "must be in (catch_angle_deg, 180], got {}",
                    qube_plant::limits::short(self.fall_angle_deg)
                ),
            ));
        }
        if let Some(b) = self.budget_us {
            if !(b > 0.0 && b.is_finite()) {
                return Err(KeyError::new(
                    "budget_us",
                    format!("must be > 0, got {}", qube_plant::limits::short(b)),
                ));
            }
        }
        if self.stabiliser_hold_ticks > 500 {
            return Err(KeyError::new(
                "stabiliser_hold_ticks",
                format!("must be <= 500, got {}", self.stabiliser_hold_ticks),
            ));
        }
        Ok(())
    }
}

/// The controllers the supervisor switches between. All optional except that a stack must
/// be able to do something in its start mode (checked by [`Supervisor::new`]).
#[derive(Default)]
pub struct Controllers {
    /// Swing-up: energy law, open-loop replay, or an MPC.
    pub swingup: Option<Box<dyn Controller>>,
    /// The stabiliser (LQR / pole placement): catches, and is the fallback of everything.
    pub stabiliser: Option<Box<dyn Controller>>,
    /// Balance controller after the catch has settled (e.g. an MPC); the stabiliser if None.
    pub balance: Option<Box<dyn Controller>>,
    /// Arm position control with the pendulum hanging (PID).
    pub tracker: Option<Box<dyn Controller>>,
    /// Swing-up after a fall (or after the swing-up failed outside the catch set); the
    /// swing-up itself if None.
    pub recovery: Option<Box<dyn Controller>>,
    /// When to re-plan (`[replan]`): the recovery then re-plans after a fall, on a large
    /// tracking error, at a start away from rest and on request ([`crate::replan`]).
    pub replan: Option<crate::replan::ReplanTriggers>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    SwingUp,
    Recovery,
    Stabiliser,
    Balance,
    Tracker,
}

/// Capacity of the transition record; later transitions are counted, not stored.
pub const MAX_TRANSITIONS: usize = 4096;

/// Result of one supervisor step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The requested voltage (before the safety layer).
    pub v: f64,
    /// The mode after this step.
    pub mode: Mode,
    /// The name of the controller that produced `v` ("none" when the motor is off).
    pub controller: &'static str,
    /// A fault the supervisor asks the safety layer to latch (stabiliser failure).
    pub fault: Option<Fault>,
    /// Number of transitions recorded during this step (0, 1 or 2).
    pub transitions: u8,
    /// The tick report of the controller that ran first on this step (the MPC's outcome,
    /// QP iterations and solve time, also when it failed and the stabiliser took over), with
    /// its name.
    pub info: Option<(&'static str, crate::control::TickInfo)>,
}

/// The supervisor state machine.
pub struct Supervisor {
    cfg: SupervisorConfig,
    ctl: Controllers,
    mode: Mode,
    t_enter: f64,
    catch_angle: f64,
    catch_theta_max: f64,
    /// The current pass through the catch window was refused (see `admit_catch`).
    pass_refused: bool,
    fall_angle: f64,
    balance_failed: bool,
    /// In `SwingUp` after a fall: the recovery swing-up runs.
    recovering: bool,
    transitions: Vec<Transition>,
    dropped_transitions: u64,
    first_catch: Option<f64>,
    check_budget: bool,
    /// The controllers whose `update` ran on the current tick (for `after_write`).
    ran: [Option<Role>; 2],
    /// Stay in `Idle` until released (a live run that waits for the operator's start).
    hold: bool,
    /// The controller that ran first on the last tick (what a deadline miss is charged to).
    last_active: Option<Role>,
    /// A deadline miss of `Role`'s decide or prepare phase, acted on at the next step.
    pending_miss: Option<(Role, Phase)>,
    /// The running stabiliser's last good command and its failed ticks since (see
    /// `stabiliser_hold_ticks`).
    stab_last_v: f64,
    stab_failed_run: u32,
    /// Ticks on which a failed stabiliser's last command was held.
    stabiliser_holds: u64,
    /// When to re-plan (None: the stack does not).
    triggers: Option<crate::replan::ReplanTriggers>,
    /// An operator's re-plan request ([`Self::request_replan`]), acted on at the next step.
    replan_requested: bool,
}

/// A supervisor that cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SupervisorError {
    /// A `[supervisor]` value out of range.
    #[error(transparent)]
    Config(#[from] KeyError),
    /// The start mode swings up but there is no swing-up controller.
    #[error("start = \"swing_up\" needs a swing-up controller")]
    NoSwingUp,
    /// The start mode catches or balances but there is no stabiliser.
    #[error("a stabiliser (balance controller) is required to catch and balance")]
    NoStabiliser,
    /// The start mode tracks but there is no tracker.
    #[error("start = \"track\" needs a tracker (PID) controller")]
    NoTracker,
}

impl Supervisor {
    /// `check_budget`: enforce `budget_us` (real-time runs only).
    pub fn new(
        cfg: SupervisorConfig,
        ctl: Controllers,
        check_budget: bool,
    ) -> Result<Self, SupervisorError> {
        cfg.validate()?;
        let triggers = ctl.replan;
        match cfg.start {
            StartMode::SwingUp if ctl.swingup.is_none() => return Err(SupervisorError::NoSwingUp),
            StartMode::SwingUp | StartMode::Balance if ctl.stabiliser.is_none() => {
                return Err(SupervisorError::NoStabiliser)
            }
            StartMode::Track if ctl.tracker.is_none() => return Err(SupervisorError::NoTracker),
            _ => {}
        }
        Ok(Self {
            catch_angle: cfg.catch_angle_deg.to_radians(),
            catch_theta_max: cfg.catch_theta_max_deg.to_radians(),
            pass_refused: false,
            fall_angle: cfg.fall_angle_deg.to_radians(),
            cfg,
            ctl,
            mode: Mode::Idle,
            t_enter: 0.0,
            balance_failed: false,
            recovering: false,
            transitions: Vec::with_capacity(MAX_TRANSITIONS),
            dropped_transitions: 0,
            first_catch: None,
            check_budget,
            ran: [None, None],
            hold: false,
            last_active: None,
            pending_miss: None,
            stab_last_v: 0.0,
            stab_failed_run: 0,
            stabiliser_holds: 0,
            triggers,
            replan_requested: false,
        })
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The settings.
    pub fn config(&self) -> &SupervisorConfig {
        &self.cfg
    }

    /// Every recorded transition, in order.
    pub fn transitions(&self) -> &[Transition] {
        &self.transitions
    }

    /// Transitions that did not fit in the preallocated record.
    pub fn dropped_transitions(&self) -> u64 {
        self.dropped_transitions
    }

    /// Ticks on which the running stabiliser failed and its last good command was held
    /// (`stabiliser_hold_ticks`).
    pub fn stabiliser_holds(&self) -> u64 {
        self.stabiliser_holds
    }

    /// Time of the first hand-over to the stabiliser from a swing-up.
    pub fn first_catch(&self) -> Option<f64> {
        self.first_catch
    }

    fn record(&mut self, t: f64, k: u64, to: Mode, reason: Reason) {
        let tr = Transition {
            t,
            k,
            from: self.mode,
            to,
            reason,
        };
        if self.transitions.len() < self.transitions.capacity() {
            self.transitions.push(tr);
        } else {
            self.dropped_transitions += 1;
        }
        self.mode = to;
        self.t_enter = t;
    }

    fn role(&self, mode: Mode) -> Option<Role> {
        match mode {
            Mode::SwingUp if self.recovering && self.ctl.recovery.is_some() => Some(Role::Recovery),
            Mode::SwingUp => Some(Role::SwingUp),
            Mode::Catch => Some(Role::Stabiliser),
            Mode::Balance if self.ctl.balance.is_some() && !self.balance_failed => {
                Some(Role::Balance)
            }
            Mode::Balance => Some(Role::Stabiliser),
            Mode::Track => Some(Role::Tracker),
            Mode::Idle | Mode::Fall | Mode::Fault => None,
        }
    }

    fn ctrl_ref(&self, r: Role) -> Option<&dyn Controller> {
        match r {
            Role::SwingUp => self.ctl.swingup.as_deref(),
            Role::Recovery => self.ctl.recovery.as_deref(),
            Role::Stabiliser => self.ctl.stabiliser.as_deref(),
            Role::Balance => self.ctl.balance.as_deref(),
            Role::Tracker => self.ctl.tracker.as_deref(),
        }
    }

    /// The statistics of every controller that reports some, in slot order (swing-up,
    /// stabiliser, balance, tracker, recovery). For the run summary; not for the tick.
    pub fn controller_stats(&self) -> Vec<crate::control::ControllerStats> {
        [
            Role::SwingUp,
            Role::Stabiliser,
            Role::Balance,
            Role::Tracker,
            Role::Recovery,
        ]
        .into_iter()
        .filter_map(|r| self.ctrl_ref(r).and_then(|c| c.stats()))
        .collect()
    }

    /// The loop's post-write hook: `after_write` of each controller whose `update` ran on this
    /// tick (the failing one and the stabiliser on a fallback tick). Call once per tick, right
    /// after the device write.
    pub fn after_write(&mut self) {
        let ran = std::mem::take(&mut self.ran);
        for r in ran.into_iter().flatten() {
            if let Some(c) = self.ctrl(r) {
                c.after_write();
            }
        }
    }

    fn ctrl(&mut self, r: Role) -> Option<&mut Box<dyn Controller>> {
        match r {
            Role::SwingUp => self.ctl.swingup.as_mut(),
            Role::Recovery => self.ctl.recovery.as_mut(),
            Role::Stabiliser => self.ctl.stabiliser.as_mut(),
            Role::Balance => self.ctl.balance.as_mut(),
            Role::Tracker => self.ctl.tracker.as_mut(),
        }
    }

    /// Enter `to`, engaging its controller (bumpless start) when the controller changes.
    fn go(&mut self, inp: &ControlInput, to: Mode, reason: Reason) {
        let before = self.role(self.mode);
        if to == Mode::Catch && self.mode == Mode::SwingUp && self.first_catch.is_none() {
            self.first_catch = Some(inp.t);
        }
        if to == Mode::SwingUp {
            self.balance_failed = false;
            // After a fall the recovery swing-up; after a start or a reset the primary one,
            // unless the stack re-plans and the start is away from rest.
            self.recovering = self.mode == Mode::Fall
                || (reason == Reason::Start
                    && self.triggers.is_some_and(|tr| !tr.at_rest(&inp.x))
                    && self.replanner().is_some());
        }
        self.record(inp.t, inp.k, to, reason);
        let after = self.role(to);
        if after != before {
            // A newly engaged stabiliser has no good command to hold yet.
            self.stab_failed_run = self.cfg.stabiliser_hold_ticks;
            if let Some(r) = after {
                if let Some(c) = self.ctrl(r) {
                    c.engage(&inp.x, inp.t);
                }
            }
        }
        if to == Mode::SwingUp && self.recovering && self.triggers.is_some() {
            let why = if reason == Reason::Start {
                crate::replan::ReplanReason::Start
            } else {
                crate::replan::ReplanReason::Fall
            };
            if let Some(p) = self.replanner() {
                let _ = p.request(why, inp);
            }
        }
    }

    /// The recovery's re-planning hand-over, if it re-plans.
    fn replanner(&mut self) -> Option<&mut dyn crate::replan::Replanning> {
        self.ctl.recovery.as_mut().and_then(|c| c.replanning())
    }

    /// During a swing-up the recovery takes over (engaged here unless it already runs) and
    /// re-plans from `inp` for `why`. The mode stays `SwingUp`: only the role changes.
    fn take_over_and_replan(&mut self, why: crate::replan::ReplanReason, inp: &ControlInput) {
        if !self.recovering {
            self.recovering = true;
            if let Some(c) = self.ctl.recovery.as_mut() {
                c.engage(&inp.x, inp.t);
            }
        }
        if let Some(p) = self.replanner() {
            let _ = p.request(why, inp);
        }
    }

    /// The re-plan triggers that are not a transition: a requested time (during a swing-up
    /// the recovery takes over and re-plans from here) and the recovery's tracking error.
    fn replan_checks(&mut self, inp: &ControlInput) {
        let Some(mut tr) = self.triggers else {
            return;
        };
        use crate::replan::ReplanReason;
        let operator = std::mem::take(&mut self.replan_requested);
        let requested = tr.request_due(inp.t) || operator;
        if requested && self.mode == Mode::SwingUp && self.replanner().is_some() {
            self.take_over_and_replan(ReplanReason::Request, inp);
        }
        // The primary swing-up tracks its offline plan; past the tracking bounds the recovery
        // takes over and re-plans from here.
        if self.role(self.mode) == Some(Role::SwingUp) && self.replanner().is_some() {
            let off = self.ctl.swingup.as_ref().and_then(|c| c.tracking_error());
            if off.is_some_and(|e| tr.tracking_exceeded(inp.t, e)) {
                self.take_over_and_replan(ReplanReason::Tracking, inp);
            }
        }
        if self.role(self.mode) == Some(Role::Recovery) {
            // A plan tracked to its end holds the pendulum upright: a pass refused on the way
            // (the arm far out) would stay refused for as long as it is held there, so the
            // stabiliser is asked again.
            if self.replanner().is_some_and(|p| p.plan_ended()) {
                self.pass_refused = false;
            }
            if let Some(p) = self.replanner() {
                if p.tracking_error()
                    .is_some_and(|e| tr.tracking_exceeded(inp.t, e))
                {
                    let _ = p.request(ReplanReason::Tracking, inp);
                }
                // The fallback swings up after a discarded plan: ask again once the state
                // is one the planner handles.
                if p.fallback_since()
                    .is_some_and(|since| tr.retry_due(inp.t, since, &inp.x))
                {
                    let _ = p.request(ReplanReason::Retry, inp);
                }
            }
        }
        self.triggers = Some(tr);
    }

    /// The oldest re-plan event not taken yet (the engine logs them). Allocation-free.
    pub fn take_replan_event(&mut self) -> Option<crate::replan::ReplanEvent> {
        self.replanner().and_then(|p| p.take_event())
    }

    /// The re-plans handled so far (None: the stack does not re-plan).
    pub fn replan_counts(&self) -> Option<crate::replan::ReplanCounts> {
        self.triggers?;
        self.ctl
            .recovery
            .as_ref()
            .and_then(|c| c.replanning_ref())
            .map(|p| p.counts())
    }

    /// The loop's last tick missed its deadline, charged to `phase` (`crate::rt::miss`). A
    /// miss in the decide or prepare phase of the swing-up or balance controller makes the
    /// next step fall back from it (as for a budget overrun); anything else holds.
    pub fn deadline_missed(&mut self, phase: Phase) {
        if matches!(phase, Phase::Decide | Phase::Prepare) {
            if let Some(r @ (Role::SwingUp | Role::Balance)) = self.last_active {
                self.pending_miss = Some((r, phase));
            }
        }
    }

    /// The safety layer latched a fault: record it and stop commanding.
    pub fn enter_fault(&mut self, t: f64, k: u64, f: Fault) {
        if self.mode != Mode::Fault {
            self.record(t, k, Mode::Fault, Reason::Fault(f));
        }
    }

    /// An explicit reset after a fault: back to `Idle`, the start sequence runs again.
    pub fn reset(&mut self, t: f64, k: u64) {
        if self.mode == Mode::Fault {
            self.record(t, k, Mode::Idle, Reason::Reset);
        }
    }

    /// Hold in `Idle` (the motor off) until [`Self::release`]: a live run that waits for the
    /// operator's start. Takes effect at the next step.
    pub fn hold(&mut self) {
        self.hold = true;
    }

    /// End a [`Self::hold`]: the start sequence runs at the next step. `Err` when not held.
    pub fn release(&mut self) -> Result<(), &'static str> {
        if !self.hold {
            return Err("already started");
        }
        self.hold = false;
        Ok(())
    }

    /// True while held in `Idle`.
    pub fn is_held(&self) -> bool {
        self.hold
    }

    /// The operator's re-swing: the motor off (`Fall`, reason `operator: re-swing`) and, after
    /// `fall_hold_s`, a new swing-up, as after a fall. Refused in a latched fault, while held,
    /// and without a swing-up controller. Between ticks; allocation-free.
    pub fn reswing(&mut self, t: f64, k: u64) -> Result<(), &'static str> {
        if self.ctl.swingup.is_none() {
            return Err("no swing-up controller in this stack");
        }
        match self.mode {
            Mode::Fault => Err("a fault is latched"),
            Mode::Idle if self.hold => Err("not started"),
            _ => {
                self.record(t, k, Mode::Fall, Reason::Operator("re-swing"));
                Ok(())
            }
        }
    }

    /// The operator's re-plan (the live `replan` command): at the next step the re-planning
    /// recovery takes the swing-up over and re-plans from the estimate, as at a scenario's
    /// `request_at_s`. Refused without `[replan]` and outside a swing-up. Between ticks;
    /// allocation-free.
    pub fn request_replan(&mut self) -> Result<(), &'static str> {
        if self.triggers.is_none() || self.replanner().is_none() {
            return Err("this stack does not re-plan ([replan])");
        }
        match self.mode {
            Mode::Fault => Err("a fault is latched"),
            Mode::SwingUp => {
                self.replan_requested = true;
                Ok(())
            }
            _ => Err("re-plans only during a swing-up"),
        }
    }

    /// The plan of the controller of the current mode (the 3D scene's ghosts); `false` when it
    /// has none. At the scene's rate, on the tick: allocation-free.
    pub fn plan(&self, out: &mut Plan) -> bool {
        self.role(self.mode)
            .and_then(|r| self.ctrl_ref(r))
            .is_some_and(|c| c.plan(out))
    }

    /// Retune the controllers named `name` (every slot whose controller has that name; all
    /// slots that accept `t` when `name` is None). Returns how many accepted, or the first
    /// refusal when none did. Between ticks; allocation-free.
    pub fn tune(&mut self, name: Option<&str>, t: Tuning) -> Result<usize, &'static str> {
        let mut n = 0;
        let mut err = "no controller of that name";
        for r in [
            Role::SwingUp,
            Role::Stabiliser,
            Role::Balance,
            Role::Tracker,
        ] {
            if let Some(c) = self.ctrl(r) {
                if name.is_some_and(|x| x != c.name()) {
                    continue;
                }
                match c.tune(t) {
                    Ok(()) => n += 1,
                    Err(e) => err = e,
                }
            }
        }
        if n == 0 {
            Err(err)
        } else {
            Ok(n)
        }
    }

    /// The stabiliser's name ("none" without one).
    pub fn stabiliser_name(&self) -> &'static str {
        self.ctl.stabiliser.as_ref().map_or("none", |c| c.name())
    }

    /// Put `c` in the stabiliser's slot and return the one it replaces. When the stabiliser
    /// is the active controller, `c` is engaged at `x`, `t` (bumpless start) and runs from
    /// the next step. Between ticks; moves boxes, allocates nothing.
    pub fn replace_stabiliser(
        &mut self,
        c: Box<dyn Controller>,
        x: &qube_plant::State,
        t: f64,
    ) -> Option<Box<dyn Controller>> {
        let old = self.ctl.stabiliser.replace(c);
        if self.role(self.mode) == Some(Role::Stabiliser) {
            if let Some(s) = self.ctl.stabiliser.as_mut() {
                s.engage(x, t);
            }
        }
        old
    }

    /// In the catch window while swinging up: hand over if there is a stabiliser and it
    /// predicts a catch at `inp` within `catch_theta_max_deg` (or has no model to predict
    /// with). A pass refused once stays refused until the pendulum leaves the window: the
    /// prediction runs on the estimate, whose rates jitter by a count per filter period, so
    /// a pass at the edge would otherwise be caught on its luckiest tick.
    fn admit_catch(&mut self, inp: &ControlInput) -> bool {
        if self.pass_refused {
            return false;
        }
        let Some(s) = self.ctl.stabiliser.as_ref() else {
            return false;
        };
        let ok = s
            .predicted_excursion(inp)
            .is_none_or(|peak| peak <= self.catch_theta_max);
        self.pass_refused = !ok;
        ok
    }

    /// A stack that re-plans gives a pendulum up before it leaves the fall window when the
    /// running stabiliser predicts ([`Controller::predicted_excursion`]) that holding it takes
    /// the arm past `catch_theta_max_deg`: a push the linear law answers by running the arm
    /// out at full voltage while the pendulum hangs 20 deg off upright ends in the travel trip
    /// without ever being a fall, whereas a plan from here keeps the arm in its bounds. Asked
    /// only off the balance point (the pendulum beyond half the catch angle, or the arm fast),
    /// so a quiet balance costs nothing.
    fn stabiliser_gives_up(&self, inp: &ControlInput, au: f64) -> bool {
        if self.triggers.is_none() || self.role(self.mode) != Some(Role::Stabiliser) {
            return false;
        }
        let quiet = au.abs() < 0.5 * self.catch_angle && inp.x[2].abs() < self.cfg.catch_arm_rate;
        if quiet {
            return false;
        }
        let replans = self
            .ctl
            .recovery
            .as_ref()
            .is_some_and(|c| c.replanning_ref().is_some());
        replans
            && self
                .ctl
                .stabiliser
                .as_ref()
                .and_then(|s| s.predicted_excursion(inp))
                .is_some_and(|peak| peak > self.catch_theta_max)
    }

    /// One tick: mode logic, then the active controller, with fallback.
    pub fn step(&mut self, inp: &ControlInput) -> Decision {
        let n0 = self.transitions.len() as u64 + self.dropped_transitions;
        self.ran = [None, None];
        self.last_active = None;
        let au = alpha_up(inp.x[1]);
        let in_catch = self.cfg.in_catch_window(inp.x[1], inp.x[2], inp.x[3]);
        if au.abs() >= self.catch_angle {
            self.pass_refused = false;
        }
        let catch_now = self.mode == Mode::SwingUp && in_catch && self.admit_catch(inp);
        let t_in = inp.t - self.t_enter;
        // 1. Mode logic.
        match self.mode {
            Mode::Idle if inp.t >= self.cfg.idle_s && !self.hold => match self.cfg.start {
                StartMode::SwingUp => self.go(inp, Mode::SwingUp, Reason::Start),
                StartMode::Balance if in_catch => self.go(inp, Mode::Catch, Reason::CatchWindow),
                StartMode::Balance => {}
                StartMode::Track => self.go(inp, Mode::Track, Reason::Start),
            },
            Mode::SwingUp if catch_now => self.go(inp, Mode::Catch, Reason::CatchWindow),
            Mode::Catch | Mode::Balance if au.abs() > self.fall_angle => {
                self.go(inp, Mode::Fall, Reason::Fell)
            }
            Mode::Catch | Mode::Balance if self.stabiliser_gives_up(inp, au) => {
                self.go(inp, Mode::Fall, Reason::ArmTravel)
            }
            Mode::Catch if t_in >= self.cfg.settle_s => {
                self.go(inp, Mode::Balance, Reason::Settled)
            }
            Mode::Fall if t_in >= self.cfg.fall_hold_s => {
                if self.ctl.swingup.is_some() {
                    self.go(inp, Mode::SwingUp, Reason::Retry)
                } else {
                    self.go(inp, Mode::Idle, Reason::Retry)
                }
            }
            _ => {}
        }
        self.replan_checks(inp);
        // A deadline miss of the controller that is still active: fall back before it runs.
        if let Some((r, phase)) = self.pending_miss.take() {
            if self.role(self.mode) == Some(r) {
                let reason = Reason::DeadlineMiss(phase);
                match r {
                    Role::Balance => {
                        self.balance_failed = true;
                        self.go(inp, Mode::Catch, reason);
                    }
                    Role::SwingUp if in_catch => self.go(inp, Mode::Catch, reason),
                    _ => self.go(inp, Mode::Fall, reason),
                }
            }
        }
        // 2. The active controller, with fallback to the stabiliser.
        let mut fault = None;
        let mut v = 0.0;
        let mut name = "none";
        let mut info = None;
        if let Some(role) = self.role(self.mode) {
            let budget = if self.check_budget && role != Role::Stabiliser {
                self.cfg.budget_us
            } else {
                None
            };
            let t0 = budget.map(|_| Instant::now());
            let c = self.ctrl(role).expect("role implies controller");
            name = c.name();
            let out = c.update(inp);
            info = c.tick_info().map(|i| (name, i));
            self.ran[0] = Some(role);
            self.last_active = Some(role);
            let late = match (t0, budget) {
                (Some(t0), Some(b)) => t0.elapsed().as_secs_f64() * 1e6 > b,
                _ => false,
            };
            let fallback = match out {
                Outcome::Command(u) if !late => {
                    v = u;
                    None
                }
                Outcome::Command(u) | Outcome::OverBudget(u) => {
                    v = u;
                    Some(Reason::OverBudget)
                }
                Outcome::Failed(s) => Some(Reason::ControllerFailed(s)),
                Outcome::Finished => Some(Reason::Finished),
            };
            if role == Role::Stabiliser && fallback.is_none() {
                self.stab_last_v = v;
                self.stab_failed_run = 0;
            }
            if let Some(reason) = fallback {
                let is_failure = !matches!(reason, Reason::Finished);
                match role {
                    Role::Stabiliser => {
                        if is_failure && !matches!(reason, Reason::OverBudget) {
                            // Hold the last good command through a short failure.
                            self.stab_failed_run = self.stab_failed_run.saturating_add(1);
                            if self.stab_failed_run <= self.cfg.stabiliser_hold_ticks {
                                v = self.stab_last_v;
                                self.stabiliser_holds += 1;
                            } else {
                                fault = Some(Fault::StabiliserFailed);
                                v = 0.0;
                            }
                        }
                    }
                    Role::Tracker => {
                        self.go(inp, Mode::Idle, reason);
                        v = 0.0;
                        name = "none";
                    }
                    Role::SwingUp | Role::Recovery if is_failure && !in_catch => {
                        // Outside the stabiliser's catch set: the safe input (motor off).
                        self.go(inp, Mode::Fall, reason);
                        v = 0.0;
                        name = "none";
                    }
                    Role::SwingUp | Role::Recovery | Role::Balance => {
                        if role == Role::Balance {
                            self.balance_failed = true;
                        }
                        self.go(inp, Mode::Catch, reason);
                        self.ran[1] = Some(Role::Stabiliser);
                        let s = self
                            .ctl
                            .stabiliser
                            .as_mut()
                            .expect("checked at construction");
                        name = s.name();
                        match s.update(inp) {
                            Outcome::Command(u) | Outcome::OverBudget(u) => {
                                // The late command of the failing controller is replaced too.
                                v = u;
                            }
                            Outcome::Failed(_) | Outcome::Finished => {
                                fault = Some(Fault::StabiliserFailed);
                                v = 0.0;
                            }
                        }
                    }
                }
            }
        }
        let n1 = self.transitions.len() as u64 + self.dropped_transitions;
        Decision {
            v,
            mode: self.mode,
            controller: name,
            fault,
            transitions: (n1 - n0) as u8,
            info,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;
    use qube_plant::State;
    use std::f64::consts::PI;

    struct Const(
        &'static str,
        Outcome,
        std::sync::Arc<std::sync::atomic::AtomicU32>,
    );
    impl Controller for Const {
        fn name(&self) -> &'static str {
            self.0
        }
        fn engage(&mut self, _x: &State, _t: f64) {
            self.2.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        fn update(&mut self, _i: &ControlInput) -> Outcome {
            self.1
        }
    }

    fn inp(t: f64, alpha: f64, ad: f64) -> ControlInput {
        ControlInput {
            t,
            k: (t / 0.002) as u64,
            x: Vector4::new(0.0, alpha, 0.0, ad),
            theta_meas: 0.0,
            alpha_meas: alpha,
            theta_ref: 0.0,
            theta_ref_dot: 0.0,
            u_prev: 0.0,
            vsat: 10.0,
            u_dist: 0.0,
        }
    }

    fn stack(swing: Outcome) -> (Controllers, std::sync::Arc<std::sync::atomic::AtomicU32>) {
        let n = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        (
            Controllers {
                swingup: Some(Box::new(Const("swing", swing, n.clone()))),
                stabiliser: Some(Box::new(Const("stab", Outcome::Command(-1.0), n.clone()))),
                ..Default::default()
            },
            n,
        )
    }

    #[test]
    fn full_cycle_with_reasons() {
        let (c, engaged) = stack(Outcome::Command(3.0));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        assert_eq!(s.step(&inp(0.0, 0.01, 0.0)).mode, Mode::Idle);
        let d = s.step(&inp(0.02, 0.01, 0.0));
        assert_eq!((d.mode, d.v, d.controller), (Mode::SwingUp, 3.0, "swing"));
        // Near upright but too fast: no catch.
        assert_eq!(s.step(&inp(1.0, PI + 0.05, 20.0)).mode, Mode::SwingUp);
        let d = s.step(&inp(1.002, PI + 0.05, 1.0));
        assert_eq!((d.mode, d.v), (Mode::Catch, -1.0));
        assert_eq!(s.first_catch(), Some(1.002));
        assert_eq!(s.step(&inp(1.6, PI + 0.02, 0.0)).mode, Mode::Balance);
        assert_eq!(s.step(&inp(2.0, PI + 0.7, 0.0)).mode, Mode::Fall);
        assert_eq!(s.step(&inp(2.05, PI + 1.0, 0.0)).v, 0.0);
        assert_eq!(s.step(&inp(2.2, 1.0, 0.0)).mode, Mode::SwingUp);
        let modes: Vec<(Mode, Mode, Reason)> = s
            .transitions()
            .iter()
            .map(|t| (t.from, t.to, t.reason))
            .collect();
        use Mode::*;
        assert_eq!(
            modes,
            vec![
                (Idle, SwingUp, Reason::Start),
                (SwingUp, Catch, Reason::CatchWindow),
                (Catch, Balance, Reason::Settled),
                (Balance, Fall, Reason::Fell),
                (Fall, SwingUp, Reason::Retry),
            ]
        );
        // Engaged: swing, stab (catch), swing again. Balance reuses the stabiliser: no re-engage.
        assert_eq!(engaged.load(std::sync::atomic::Ordering::Relaxed), 3);
    }

    /// A stabiliser that predicts `|theta|` = the state's own `|theta| * 2` (a stand-in
    /// model: the catch doubles the arm's offset).
    struct Predicts(std::sync::Arc<std::sync::atomic::AtomicU32>);
    impl Controller for Predicts {
        fn name(&self) -> &'static str {
            "stab"
        }
        fn engage(&mut self, _x: &State, _t: f64) {}
        fn update(&mut self, _i: &ControlInput) -> Outcome {
            Outcome::Command(-1.0)
        }
        fn predicted_excursion(&self, i: &ControlInput) -> Option<f64> {
            self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            Some(2.0 * i.x[0].abs())
        }
    }

    /// A pass whose predicted catch leaves `catch_theta_max_deg` is left to the swing-up, and
    /// stays refused while the pendulum is in the window even when a later tick's estimate
    /// would pass; the next pass is caught.
    #[test]
    fn a_catch_predicted_past_the_arm_limit_skips_the_pass() {
        let asked = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let n = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let c = Controllers {
            swingup: Some(Box::new(Const("swing", Outcome::Command(3.0), n.clone()))),
            stabiliser: Some(Box::new(Predicts(asked.clone()))),
            ..Default::default()
        };
        let cfg = SupervisorConfig::default();
        let max = cfg.catch_theta_max_deg.to_radians();
        let mut s = Supervisor::new(cfg, c, false).unwrap();
        let at = |t: f64, theta: f64, alpha: f64| {
            let mut i = inp(t, alpha, 1.0);
            i.x[0] = theta;
            i
        };
        s.step(&at(0.0, 0.0, 0.01));
        assert_eq!(s.step(&at(0.02, 0.0, 0.01)).mode, Mode::SwingUp);
        // Far out: the predicted catch passes the limit.
        assert_eq!(s.step(&at(1.0, 0.6 * max, PI - 0.1)).mode, Mode::SwingUp);
        // Same pass, the estimate now says the catch would fit: still refused, not asked.
        let asked0 = asked.load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(s.step(&at(1.002, 0.4 * max, PI - 0.09)).mode, Mode::SwingUp);
        assert_eq!(asked.load(std::sync::atomic::Ordering::Relaxed), asked0);
        // The pendulum leaves the window and comes back with the arm nearer the centre.
        assert_eq!(s.step(&at(1.2, 0.4 * max, PI - 0.5)).mode, Mode::SwingUp);
        assert_eq!(s.step(&at(1.8, 0.4 * max, PI - 0.1)).mode, Mode::Catch);
    }

    /// After a fall the recovery swing-up runs (a replay cannot start from a swinging
    /// pendulum); after a fault and a reset the primary one again.
    #[test]
    fn a_fall_swings_up_again_with_the_recovery_controller() {
        let n = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let c = Controllers {
            swingup: Some(Box::new(Const("replay", Outcome::Command(3.0), n.clone()))),
            stabiliser: Some(Box::new(Const("stab", Outcome::Command(-1.0), n.clone()))),
            recovery: Some(Box::new(Const("energy", Outcome::Command(2.0), n.clone()))),
            ..Default::default()
        };
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.01, 0.0));
        assert_eq!(s.step(&inp(0.02, 0.01, 0.0)).controller, "replay");
        assert_eq!(s.step(&inp(1.0, PI + 0.05, -1.0)).mode, Mode::Catch);
        assert_eq!(s.step(&inp(1.2, PI + 0.7, 0.0)).mode, Mode::Fall);
        let d = s.step(&inp(1.4, 1.0, 0.0));
        assert_eq!((d.mode, d.controller, d.v), (Mode::SwingUp, "energy", 2.0));
        assert_eq!(s.step(&inp(1.402, 1.1, 0.0)).controller, "energy");
        // Caught again by the stabiliser, as from the primary swing-up.
        assert_eq!(s.step(&inp(2.0, PI - 0.05, 1.0)).mode, Mode::Catch);
        assert_eq!(s.first_catch(), Some(1.0));
        s.enter_fault(2.1, 1050, Fault::ThetaLimit);
        s.reset(2.2, 1100);
        s.step(&inp(2.2, 0.0, 0.0));
        assert_eq!(s.step(&inp(2.202, 0.0, 0.0)).controller, "replay");
        // A swing-up failing outside the catch set also comes back through the recovery.
        let c = Controllers {
            swingup: Some(Box::new(Const(
                "mpc",
                Outcome::Failed("qp failed"),
                n.clone(),
            ))),
            stabiliser: Some(Box::new(Const("stab", Outcome::Command(-1.0), n.clone()))),
            recovery: Some(Box::new(Const("energy", Outcome::Command(2.0), n.clone()))),
            ..Default::default()
        };
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.0, 0.0));
        assert_eq!(s.step(&inp(0.02, 0.3, 0.0)).mode, Mode::Fall);
        let d = s.step(&inp(0.2, 0.3, 0.0));
        assert_eq!((d.mode, d.controller, d.v), (Mode::SwingUp, "energy", 2.0));
    }

    /// A pendulum passing the top and moving away faster than `catch_receding_rate` is left
    /// to the swing-up; approaching at the same rate, it is caught.
    #[test]
    fn a_receding_pendulum_is_not_caught() {
        let (c, _) = stack(Outcome::Command(3.0));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.01, 0.0));
        assert_eq!(s.step(&inp(0.02, 0.01, 0.0)).mode, Mode::SwingUp);
        assert_eq!(s.step(&inp(1.0, PI + 0.05, 5.0)).mode, Mode::SwingUp);
        assert_eq!(s.step(&inp(1.002, PI - 0.05, -5.0)).mode, Mode::SwingUp);
        assert_eq!(s.step(&inp(1.004, PI + 0.05, -5.0)).mode, Mode::Catch);
    }

    /// A stabiliser that fails on ticks `[k0, k1)` and commands `v` otherwise.
    struct FailsOn(u64, u64, f64);
    impl Controller for FailsOn {
        fn name(&self) -> &'static str {
            "stab"
        }
        fn engage(&mut self, _x: &State, _t: f64) {}
        fn update(&mut self, i: &ControlInput) -> Outcome {
            if i.k >= self.0 && i.k < self.1 {
                Outcome::Failed("injected")
            } else {
                Outcome::Command(self.2 + i.k as f64 * 1e-3)
            }
        }
    }

    /// A balancing stabiliser that fails for up to `stabiliser_hold_ticks` holds its last
    /// good command and goes on; one failed tick more latches `stabiliser_failed`.
    #[test]
    fn a_short_stabiliser_failure_holds_its_last_command() {
        let balance = SupervisorConfig {
            start: StartMode::Balance,
            ..SupervisorConfig::default()
        };
        for (fail_ticks, latches) in [(1u64, false), (10, false), (11, true)] {
            let c = Controllers {
                stabiliser: Some(Box::new(FailsOn(500, 500 + fail_ticks, 1.0))),
                ..Default::default()
            };
            let mut s = Supervisor::new(balance, c, false).unwrap();
            let mut latched = None;
            for k in 0..600u64 {
                let d = s.step(&inp(k as f64 * 0.002, PI, 0.0));
                if k > 20 {
                    assert!(d.mode.is_upright(), "tick {k}: {d:?}");
                }
                if (500..500 + fail_ticks.min(10)).contains(&k) {
                    // The command of tick 499 is held.
                    assert_eq!((d.v, d.fault), (1.0 + 499e-3, None), "tick {k}");
                }
                if let Some(f) = d.fault {
                    latched = Some((k, f, d.v));
                    break;
                }
                if k >= 500 + fail_ticks {
                    assert_eq!(d.v, 1.0 + k as f64 * 1e-3);
                }
            }
            if latches {
                assert_eq!(latched, Some((510, Fault::StabiliserFailed, 0.0)));
            } else {
                assert_eq!(latched, None);
                assert_eq!(s.stabiliser_holds(), fail_ticks);
            }
        }
        // A stabiliser failing on its first tick has nothing to hold: it latches at once.
        let c = Controllers {
            stabiliser: Some(Box::new(FailsOn(0, 1000, 1.0))),
            ..Default::default()
        };
        let mut s = Supervisor::new(balance, c, false).unwrap();
        let first = (0..50u64)
            .map(|k| s.step(&inp(k as f64 * 0.002, PI, 0.0)))
            .find(|d| d.fault.is_some())
            .expect("latches");
        assert_eq!((first.fault, first.v), (Some(Fault::StabiliserFailed), 0.0));
        assert_eq!(s.stabiliser_holds(), 0);
    }

    #[test]
    fn failure_falls_back_to_stabiliser_on_the_same_tick() {
        // In the catch window on the swing-up's first tick (the mode logic ran before it).
        let (c, _) = stack(Outcome::Failed("solver diverged"));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.0, 0.0));
        let d = s.step(&inp(0.02, PI + 0.05, 0.0));
        assert_eq!(
            (d.mode, d.v, d.controller, d.transitions),
            (Mode::Catch, -1.0, "stab", 2)
        );
        assert_eq!(
            s.transitions()[1].reason,
            Reason::ControllerFailed("solver diverged")
        );

        let (c, _) = stack(Outcome::OverBudget(7.0));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        let d = s.step(&inp(0.02, PI, 0.0));
        assert_eq!((d.mode, d.v), (Mode::Catch, -1.0));
        assert_eq!(s.transitions().last().unwrap().reason, Reason::OverBudget);
    }

    #[test]
    fn failure_outside_the_catch_set_stops_the_motor_and_retries() {
        let (c, engaged) = stack(Outcome::Failed("solver diverged"));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.0, 0.0));
        // hanging: the stabiliser is not trusted there
        let d = s.step(&inp(0.02, 0.3, 0.0));
        assert_eq!(
            (d.mode, d.v, d.controller, d.transitions),
            (Mode::Fall, 0.0, "none", 2)
        );
        let last = s.transitions().last().unwrap();
        assert_eq!(
            (last.from, last.to, last.reason),
            (
                Mode::SwingUp,
                Mode::Fall,
                Reason::ControllerFailed("solver diverged")
            )
        );
        assert_eq!(s.step(&inp(0.05, 0.3, 0.0)).v, 0.0);
        // after the hold, a new swing-up (engaged again), which fails again on that tick
        let d = s.step(&inp(0.2, 0.3, 0.0));
        assert_eq!((d.mode, d.v, d.transitions), (Mode::Fall, 0.0, 2));
        let n = s.transitions().len();
        assert_eq!(s.transitions()[n - 2].reason, Reason::Retry);
        assert_eq!(s.transitions()[n - 2].to, Mode::SwingUp);
        assert_eq!(engaged.load(std::sync::atomic::Ordering::Relaxed), 2);
        // The stabiliser never ran.
        assert!(s.transitions().iter().all(|t| t.to != Mode::Catch));
    }

    #[test]
    fn deadline_miss_of_the_swing_up_falls_back_and_others_hold() {
        let (c, _) = stack(Outcome::Command(3.0));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.3, 0.0));
        assert_eq!(s.step(&inp(0.02, 0.3, 0.0)).mode, Mode::SwingUp);
        // The machine's misses hold: wake-up, read, estimate, write.
        for p in [Phase::Wake, Phase::Read, Phase::Estimate, Phase::Write] {
            s.deadline_missed(p);
            let d = s.step(&inp(0.03, 0.3, 0.0));
            assert_eq!((d.mode, d.v, d.transitions), (Mode::SwingUp, 3.0, 0), "{p}");
        }
        // The swing-up's own prepare phase, outside the catch window: motor off, then retry.
        s.deadline_missed(Phase::Prepare);
        let d = s.step(&inp(0.04, 0.3, 0.0));
        assert_eq!((d.mode, d.v, d.controller), (Mode::Fall, 0.0, "none"));
        let last = *s.transitions().last().unwrap();
        assert_eq!(
            (last.from, last.to, last.reason),
            (
                Mode::SwingUp,
                Mode::Fall,
                Reason::DeadlineMiss(Phase::Prepare)
            )
        );
        // No controller ran in Fall: a miss there is nobody's, and holds.
        s.deadline_missed(Phase::Decide);
        assert_eq!(s.step(&inp(0.05, 0.3, 0.0)).transitions, 0);
        assert_eq!(s.step(&inp(0.2, 0.3, 0.0)).mode, Mode::SwingUp);

        // The stabiliser's misses hold.
        let (c, _) = stack(Outcome::Command(3.0));
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.3, 0.0));
        assert_eq!(s.step(&inp(0.02, 0.3, 0.0)).mode, Mode::SwingUp);
        assert_eq!(s.step(&inp(0.03, PI, 0.0)).mode, Mode::Catch);
        s.deadline_missed(Phase::Decide);
        let d = s.step(&inp(0.04, PI, 0.0));
        assert_eq!(
            (d.mode, d.controller, d.transitions),
            (Mode::Catch, "stab", 0)
        );
    }

    #[test]
    fn deadline_miss_of_the_balance_controller_hands_over_for_good() {
        let n = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let c = Controllers {
            stabiliser: Some(Box::new(Const("stab", Outcome::Command(-1.0), n.clone()))),
            balance: Some(Box::new(Const("bal", Outcome::Command(2.0), n))),
            ..Default::default()
        };
        let cfg = SupervisorConfig {
            start: StartMode::Balance,
            settle_s: 0.01,
            ..Default::default()
        };
        let mut s = Supervisor::new(cfg, c, false).unwrap();
        s.step(&inp(0.0, PI, 0.0));
        assert_eq!(s.step(&inp(0.02, PI, 0.0)).mode, Mode::Catch);
        let d = s.step(&inp(0.04, PI, 0.0));
        assert_eq!((d.mode, d.controller), (Mode::Balance, "bal"));
        s.deadline_missed(Phase::Decide);
        let d = s.step(&inp(0.05, PI, 0.0));
        assert_eq!((d.mode, d.v, d.controller), (Mode::Catch, -1.0, "stab"));
        assert_eq!(
            s.transitions().last().unwrap().reason,
            Reason::DeadlineMiss(Phase::Decide)
        );
        // Settled again: the stabiliser keeps balancing (the balance controller stays off
        // until the next swing-up).
        let d = s.step(&inp(0.07, PI, 0.0));
        assert_eq!((d.mode, d.controller), (Mode::Balance, "stab"));
    }

    /// `after_write` reaches the controllers that ran on the tick, and only those.
    #[test]
    fn after_write_reaches_the_controllers_that_ran() {
        struct Count(
            &'static str,
            Outcome,
            std::sync::Arc<std::sync::atomic::AtomicU32>,
        );
        impl Controller for Count {
            fn name(&self) -> &'static str {
                self.0
            }
            fn engage(&mut self, _x: &State, _t: f64) {}
            fn update(&mut self, _i: &ControlInput) -> Outcome {
                self.1
            }
            fn after_write(&mut self) {
                self.2.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
        use std::sync::atomic::{AtomicU32, Ordering::Relaxed};
        let sw = std::sync::Arc::new(AtomicU32::new(0));
        let st = std::sync::Arc::new(AtomicU32::new(0));
        let c = Controllers {
            swingup: Some(Box::new(Count("swing", Outcome::Command(1.0), sw.clone()))),
            stabiliser: Some(Box::new(Count("stab", Outcome::Command(0.0), st.clone()))),
            ..Default::default()
        };
        let mut s = Supervisor::new(SupervisorConfig::default(), c, false).unwrap();
        s.step(&inp(0.0, 0.0, 0.0)); // idle: nothing ran
        s.after_write();
        assert_eq!((sw.load(Relaxed), st.load(Relaxed)), (0, 0));
        s.step(&inp(0.02, 0.0, 0.0));
        s.after_write();
        s.after_write(); // a second call on the same tick does nothing
        assert_eq!((sw.load(Relaxed), st.load(Relaxed)), (1, 0));
        s.step(&inp(0.04, PI, 0.0)); // catch: the stabiliser
        s.after_write();
        assert_eq!((sw.load(Relaxed), st.load(Relaxed)), (1, 1));
        assert!(s.controller_stats().is_empty());
    }

    #[test]
    fn stack_must_fit_start_mode() {
        let cfg = SupervisorConfig {
            start: StartMode::Track,
            ..Default::default()
        };
        let e = Supervisor::new(cfg, Controllers::default(), false)
            .err()
            .unwrap();
        assert_eq!(e, SupervisorError::NoTracker);
        assert!(e.to_string().contains("tracker"));
        let cfg = SupervisorConfig {
            catch_angle_deg: 40.0,
            ..Default::default()
        };
        let (c, _) = stack(Outcome::Command(0.0));
        assert!(matches!(
            Supervisor::new(cfg, c, false).err().unwrap(),
            SupervisorError::Config(KeyError { key, .. }) if key == "fall_angle_deg"
        ));
    }
}
