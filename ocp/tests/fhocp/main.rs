//! The FHOCP (`qube_ocp::fhocp`): the report's problem and its variants, the default QP
//! backend, minimum time, warm re-plans and the trajectory file. One test binary for all of
//! them (linking is what a test binary costs).

#[path = "../common/mod.rs"]
mod common;

mod backend;
mod min_time;
mod replan;
mod report;
mod trajectory;
mod variants;
