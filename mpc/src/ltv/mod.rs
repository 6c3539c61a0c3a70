//! The real-time LTV-MPC (issue 6): the nonlinear discrete model linearised along the shifted
//! previous solution with exact RK4 sensitivities, one OCP-QP per tick (real-time iteration),
//! split into a preparation phase before the sample and a feedback phase after it.
//!
//! - [`LtvMpc`]: the controller; [`LtvMpc::prepare`] and [`LtvMpc::feedback`] per tick, each
//!   allocation-free; the typed [`TickOutcome`] with a [`FallbackReason`].
//! - [`LtvSettings`]: grid (stage length a multiple of the tick, N stages), weights, |V| hard
//!   bound, |theta| soft bound with an exact L1 penalty, time budget, catch set.
//! - [`Reference`]: a time-indexed trajectory (FHOCP output) or an upright set-point. The
//!   terminal cost is the DARE at its end point.
//! - [`QpArtefact`]: the exact QP of a failed tick as JSON, re-solvable with any backend.
//! - [`NativeWithRescue`] (from `qube_ocp::qp::chain`): the default solver chain, the
//!   warm-started Riccati active set (factorised in `prepare` for the working set the nominal
//!   predicts, so the feedback is about a forward sweep), then the Riccati IPM, then Clarabel,
//!   each within what is left of the budget.

mod artefact;
mod controller;
mod dare;
mod outcome;
mod reference;
mod settings;

pub use artefact::{ArtefactError, QpArtefact, ARTEFACT_VERSION};
pub use controller::{JacobianCounts, LtvError, LtvMpc};
pub use dare::{dare, dare_fixed, DareError, DareSolution};
pub use outcome::{FallbackReason, TickOutcome};
/// The time-limited solver and the MPC's chain live with the other solvers, in `qube_ocp::qp`.
pub use qube_ocp::qp::{BudgetedSolver, DynSolver, NativeWithRescue};
pub use reference::{hold_input, RefTrajectory, Reference, ReferenceError};
pub use settings::{JacobianRefresh, LtvSettings, LtvSettingsError};
