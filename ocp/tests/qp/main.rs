//! The OCP-QP solvers: each backend against the dense KKT reference and Clarabel, the
//! backends against each other (`differential`, also with the `osqp` feature), captured
//! regressions and the fixed profiling workload. One test binary for all of them (linking is
//! what a test binary costs); the shared QP generators are in `tests/common`.

#[path = "../common/mod.rs"]
mod common;

mod active_set;
mod clarabel;
mod differential;
mod profile;
mod riccati;
mod stall;
