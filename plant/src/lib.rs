//! `qube-plant`: what is controlled.
//!
//! Parameters ([`Params`]), the nonlinear Euler-Lagrange model of the report's section 2.2
//! ([`Model`]), Runge-Kutta integrators with exact sensitivities ([`integrate`]), linear
//! analysis ([`lti`]), the simulator that plays the "true" plant ([`sim`]) and the device
//! I/O trait that the simulator and the QUBE backends implement ([`device`]); the runtime's
//! log format and its one reader ([`log`]).

#![warn(missing_docs)]
pub mod angle;
pub mod device;
pub mod files;
pub mod freqest;
pub mod integrate;
pub mod limits;
pub mod log;
pub mod lti;
pub mod model;
pub mod params;
pub mod sim;

pub use integrate::{Method, StepSens};
pub use model::{IdParam, Model, State, UnknownParam};
pub use params::{Params, ParamsError};
