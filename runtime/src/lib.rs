//! `qube-runtime`: the real-time loop that runs the QUBE-Servo 2 (or its simulator).
//!
//! * [`rt`]: the 500 Hz loop, one code path for real time (absolute deadlines on a dedicated
//!   thread) and simulated time (as fast as possible, bit-identical), per-phase timing; the
//!   tick as named phases (read, validate, estimate, decide, guard, write, prepare, record),
//!   the engine put together by [`rt::Engine::builder`]. The estimators are `qube-mpc`'s,
//!   behind its one `estimators::Estimator` trait.
//! * [`supervisor`]: the mode state machine (swing-up, catch, balance, fall, fault) with
//!   fallback to the stabiliser.
//! * [`control`]: the controllers (PID with IFB anti-windup, PP/LQR plain and integral,
//!   PID + state feedback, energy swing-up, open-loop replay, the LTV-MPC) behind one trait,
//!   with optional per-tick and per-run statistics for the log and the run summary.
//! * [`validate`]: measurement validation in front of the estimators (stale, non-finite,
//!   implausible jumps, frozen counts), ride-through on the model, latch beyond the window.
//! * [`safety`]: clamp, travel trip, NaN guards, watchdog; latched faults.
//! * [`telemetry`]: lock-free queue to an MCAP logger thread; the channels, the 3D scene.
//! * [`live`]: the Foxglove WebSocket server of `qube run --live`: watch and steer the loop.
//! * [`signal`]: references and disturbances.
//! * [`settings`]: the typed refusal of a settings table's values, and the shared checks.
//! * [`replan`]: the FHOCP re-planned online beside the loop (`[replan]`), handed to the MPC.

#![warn(missing_docs)]
// `!(x > 0.0)` is deliberate in validation code: it rejects NaN as well.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Fixed-size state loops read better indexed (x[i], k[i]) than zipped.
#![allow(clippy::needless_range_loop)]

pub mod control;
pub mod live;
pub mod replan;
pub mod rt;
pub mod runner;
pub mod safety;
pub mod scenario;
pub mod scenario_mpc;
pub mod settings;
pub mod signal;
pub mod supervisor;
pub mod telemetry;
pub mod types;
pub mod validate;

pub use types::{Fault, Mode, Reason, Transition};
