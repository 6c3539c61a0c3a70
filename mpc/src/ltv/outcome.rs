//! What one tick of the LTV-MPC gives the supervisor: an input, or a typed reason not to.
//!
//! Its own module so that the controller and the artefact (which records a tick's outcome)
//! both depend on it, not on each other.

use std::time::Duration;

/// Why a tick did not produce an MPC input. The supervisor decides what to apply instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum FallbackReason {
    /// The solver hit its time limit or iteration limit, or the solve took longer than the budget.
    Timeout,
    /// The solver reports the QP infeasible (cannot happen with the soft theta bound unless the
    /// data are broken; kept because a backend may say so).
    Infeasible,
    /// The solver failed numerically.
    NumericalError,
    /// The estimate (or the solution) is not finite.
    NaN,
    /// The estimate is too far from the reference for the linearisation to be trusted.
    OutsideCatchSet,
}

/// The typed result of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TickOutcome {
    /// Apply `u` \[V\]; `iterations` and wall `time` of the QP solve.
    Solved {
        /// Voltage to apply \[V\].
        u: f64,
        /// QP solver iterations.
        iterations: usize,
        /// Wall time of the QP solve.
        time: Duration,
    },
    /// Do not apply an MPC input.
    Fallback {
        /// Why not.
        reason: FallbackReason,
    },
}

impl TickOutcome {
    /// The input when solved.
    pub fn input(&self) -> Option<f64> {
        match self {
            TickOutcome::Solved { u, .. } => Some(*u),
            TickOutcome::Fallback { .. } => None,
        }
    }
}
