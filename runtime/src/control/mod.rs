//! Controllers behind one small trait, so the supervisor can switch between them and an MPC
//! (or anything else) can plug into the same slot as a trait object.
//!
//! Every controller works in model units (rad, rad/s, model volts). It returns a typed
//! [`Outcome`]: a command, or a failure / budget overrun / completion that the supervisor acts
//! on (fall back to the stabiliser). Controllers never allocate in [`Controller::update`].
//!
//! A tick has two controller phases: [`Controller::update`] between the read and the write
//! (what the input depends on; its time is the read-to-write latency) and
//! [`Controller::after_write`] right after the device write, in the same tick (work for the
//! next sample, e.g. the MPC's real-time-iteration preparation). Controllers may report their
//! statistics for the run summary through [`Controller::stats`].

pub mod energy;
pub mod mpc;
pub mod openloop;
pub mod pid;
pub mod plan;
pub mod replay;
pub mod state_feedback;
pub mod stats;

pub use energy::{EnergySwingUp, EnergySwingUpConfig};
pub use openloop::{InputTerm, OpenLoop, OpenLoopError, OpenLoopSpec, Sines};
pub use pid::{Pid, PidGains, PidPlusStateFeedback};
pub use plan::{Plan, Tuning, PLAN_POINTS};
pub use replay::{Replay, Trajectory, TrajectoryError};
pub use state_feedback::StateFeedback;
pub use stats::{ControllerStats, Distribution, Histogram, OutcomeCounts, TickInfo};

use qube_plant::State;

/// What a controller sees each tick.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput {
    /// Time since the start of the run \[s\].
    pub t: f64,
    /// Tick index.
    pub k: u64,
    /// State estimate `[theta, alpha, theta_dot, alpha_dot]` (alpha unwrapped).
    pub x: State,
    /// Measured arm angle \[rad\] (with any additive theta disturbance).
    pub theta_meas: f64,
    /// Measured pendulum angle \[rad\].
    pub alpha_meas: f64,
    /// Arm reference \[rad\] and its rate [rad/s].
    pub theta_ref: f64,
    /// Rate of the arm reference [rad/s].
    pub theta_ref_dot: f64,
    /// The voltage applied on the previous tick (after the safety layer) \[V\].
    pub u_prev: f64,
    /// Saturation voltage the safety layer will clamp to \[V\] (for anti-windup).
    pub vsat: f64,
    /// The estimator's input-disturbance estimate \[V\] (the offset-free Kalman filter; 0
    /// otherwise): the state feedback subtracts it, so the plant sees the feedback command.
    pub u_dist: f64,
}

/// A controller's typed result for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// Apply this voltage (model sign).
    Command(f64),
    /// The controller cannot produce a command (solver failure, bad input...).
    Failed(&'static str),
    /// The controller produced a command but missed its time budget; the supervisor uses it
    /// for this tick and falls back.
    OverBudget(f64),
    /// The controller's job is done (e.g. a replayed sequence ended); hand over.
    Finished,
}

/// A feedback law the supervisor can run.
pub trait Controller: Send {
    /// A short name for logs.
    fn name(&self) -> &'static str;
    /// Called when the controller is engaged, with the current estimate and time: reset
    /// internal states (integrators, filters, the replay clock) for a bumpless start.
    fn engage(&mut self, x: &State, t: f64);
    /// Compute this tick's command (the feedback phase, on the read-to-write path).
    fn update(&mut self, input: &ControlInput) -> Outcome;
    /// Called by the loop right after the device write of a tick on which this controller's
    /// `update` ran, inside the same tick: work that prepares the next sample and does not
    /// depend on it (the MPC's preparation phase). Must not allocate on a normal tick.
    fn after_write(&mut self) {}
    /// Statistics for the run summary (called once at the end of a run, not on the tick).
    fn stats(&self) -> Option<ControllerStats> {
        None
    }
    /// What the last `update` did, for the per-tick log (optimisation-based controllers:
    /// outcome, QP iterations, solve time). Called on the tick: must not allocate.
    fn tick_info(&self) -> Option<TickInfo> {
        None
    }
    /// The plan after the last tick (predicted path and reference) for the 3D scene; `false`
    /// when the controller plans nothing. Called on the tick at the scene's rate: must not
    /// allocate.
    fn plan(&self, _out: &mut Plan) -> bool {
        false
    }
    /// Retune while running (live steering), between ticks: must not allocate. The default
    /// refuses.
    fn tune(&mut self, _t: Tuning) -> Result<(), &'static str> {
        Err("this controller has no such tuning")
    }
    /// The largest `|theta|` \[rad\] this controller predicts the arm reaches if it is engaged
    /// now at `input`'s state (on its own model of the closed loop), or None when it has no
    /// such model. The supervisor hands a swing over to the stabiliser only when this stays
    /// within `[supervisor] catch_theta_max_deg`. Called on the tick: must not allocate.
    fn predicted_excursion(&self, _input: &ControlInput) -> Option<f64> {
        None
    }
    /// `[theta, alpha]` error \[rad\] of the last tick's estimate from the trajectory this
    /// controller tracks (None when it tracks none): a stack that re-plans
    /// ([`crate::replan`]) re-plans a swing-up whose error passes `[replan]`'s bounds.
    fn tracking_error(&self) -> Option<[f64; 2]> {
        None
    }
    /// The controller's re-planning hand-over ([`crate::replan`]), if it re-plans.
    fn replanning(&mut self) -> Option<&mut dyn crate::replan::Replanning> {
        None
    }
    /// [`Self::replanning`], shared.
    fn replanning_ref(&self) -> Option<&dyn crate::replan::Replanning> {
        None
    }
}

impl Controller for Box<dyn Controller> {
    fn name(&self) -> &'static str {
        (**self).name()
    }
    fn engage(&mut self, x: &State, t: f64) {
        (**self).engage(x, t)
    }
    fn update(&mut self, input: &ControlInput) -> Outcome {
        (**self).update(input)
    }
    fn after_write(&mut self) {
        (**self).after_write()
    }
    fn stats(&self) -> Option<ControllerStats> {
        (**self).stats()
    }
    fn tick_info(&self) -> Option<TickInfo> {
        (**self).tick_info()
    }
    fn plan(&self, out: &mut Plan) -> bool {
        (**self).plan(out)
    }
    fn tune(&mut self, t: Tuning) -> Result<(), &'static str> {
        (**self).tune(t)
    }
    fn predicted_excursion(&self, input: &ControlInput) -> Option<f64> {
        (**self).predicted_excursion(input)
    }
    fn tracking_error(&self) -> Option<[f64; 2]> {
        (**self).tracking_error()
    }
    fn replanning(&mut self) -> Option<&mut dyn crate::replan::Replanning> {
        (**self).replanning()
    }
    fn replanning_ref(&self) -> Option<&dyn crate::replan::Replanning> {
        (**self).replanning_ref()
    }
}

/// Saturate to `[-lim, lim]`.
#[inline]
pub(crate) fn sat(v: f64, lim: f64) -> f64 {
    v.clamp(-lim, lim)
}
