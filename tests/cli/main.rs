//! The `qube` command line end to end: each module drives one command (or one way a run can
//! go, through the binary) and checks its output, exit code and files. One test binary for all
//! of them, because each binary links the whole workspace and CI's time goes to linking.

#[path = "../common/mod.rs"]
mod common;

mod design;
mod fhocp;
mod freq_closed;
mod fuzz_readers;
mod hw_check;
mod hw_run_swingup;
mod ident;
mod ident_e2e;
mod identify_all;
mod io_robust;
mod mcap;
mod plant;
mod qp_replay;
mod rt_check;
