//! Scenario files run through the runtime's library (`qube_runtime::runner`), in simulated
//! time: the shipped scenarios' outcomes, their errors, the loop's safety and fallbacks, the
//! robust controllers, the log's contents, and identification on the logs of unseen plants.
//! One test binary for all of them, because each binary links the whole workspace.

#[path = "../common/mod.rs"]
mod common;

mod errors;
mod fhocp;
mod log_scene;
mod mpc;
mod mpc_fallback;
mod replay;
mod report;
mod robust_control;
mod safety;
mod swingup;
mod true_plant;
mod unseen_plants;
