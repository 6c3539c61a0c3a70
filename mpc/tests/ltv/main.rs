//! The LTV-MPC (`qube_mpc::ltv`) in closed loop on the mismatched "true" plant of
//! `tests/common` (swing-up, set-point balance, crossing +-pi, typed fallbacks, the default
//! solver chain against Clarabel) and on captured field failures. One test binary for all of
//! them (linking is what a test binary costs).

#[path = "../common/mod.rs"]
mod common;

mod active_set;
mod artefact;
mod balance;
mod crossing;
mod fallback;
mod swingup;
