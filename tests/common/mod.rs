//! Helpers shared by the workspace tests (each test binary that needs one says `mod common;`,
//! or `#[path = "../common/mod.rs"] mod common;` from a `tests/<topic>/main.rs`).
// Each binary uses a part of them.
#![allow(dead_code)]

use qube_plant::device::QubeIo;
use qube_runtime::rt::Engine;
use qube_runtime::runner::Summary;
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::signal::{Disturbance, DisturbanceTarget, Signal};
use serde_json::Value;
use std::process::{Command, Output};
use std::time::Instant;

/// Run the `qube` binary of this build with `args`.
pub fn qube(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_qube"))
        .args(args)
        .output()
        .expect("run qube")
}

/// Run `qube` with `args`, which must succeed, and parse its stdout as one JSON object.
pub fn json(args: &[&str]) -> Value {
    let out = qube(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

/// The stdout of a `qube` run that must have succeeded (else its stderr is the failure), as
/// one JSON object.
pub fn success_json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Assert that a `qube` run succeeded (else its stderr is the failure).
pub fn succeeded(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The stderr of a `qube` run that must have failed with exactly one line of error.
pub fn one_error_line(out: &Output) -> String {
    assert!(!out.status.success(), "expected a failure");
    let e = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    e
}

/// A test file's path as a command-line argument (the temporary directories are UTF-8).
pub fn path(p: &std::path::Path) -> &str {
    p.to_str().expect("a UTF-8 path")
}

/// A JSON list of complex numbers as `[re, im]` pairs (poles, zeros, eigenvalues).
pub fn complex_pairs(v: &Value) -> Vec<(f64, f64)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|z| (z[0].as_f64().unwrap(), z[1].as_f64().unwrap()))
        .collect()
}

/// Add an 8 V, 0.15 s voltage pulse at `t0` s to the scenario's disturbances: enough to
/// knock a balanced pendulum over.
pub fn knock_over_at(sf: &mut ScenarioFile, t0: f64) {
    sf.scenario.disturbance.push(Disturbance {
        target: DisturbanceTarget::Voltage,
        signal: Signal::Pulse {
            amplitude: 8.0,
            t0,
            width_s: 0.15,
            offset: 0.0,
        },
    });
}

/// The run's supervisor transitions as (from, to), once it is asserted that the run had no
/// fault, and the index of its first fall, which must exist.
pub fn transitions_with_a_fall(s: &Summary) -> (Vec<(&str, &str)>, usize) {
    let seq: Vec<(&str, &str)> = s
        .transitions
        .iter()
        .map(|t| (t.from.as_str(), t.to.as_str()))
        .collect();
    assert!(s.faults.is_empty(), "faults {:?}; {seq:?}", s.faults);
    let fall = s
        .transitions
        .iter()
        .position(|t| t.to == "fall")
        .unwrap_or_else(|| panic!("no fall: {seq:?}"));
    (seq, fall)
}

/// Assert that a run fell, then swung up and was caught again after its first fall, balances
/// at the end (within 5 deg of upright) and kept |theta| <= 120 deg and |V| <= 10 V; returns
/// the transitions and the index of the fall for further checks.
pub fn assert_swung_up_again(s: &Summary) -> (Vec<(&str, &str)>, usize) {
    let (seq, fall) = transitions_with_a_fall(s);
    assert!(
        s.transitions[fall..]
            .iter()
            .any(|t| t.from == "swing_up" && t.to == "catch"),
        "{seq:?}"
    );
    assert!(
        s.final_alpha_err_deg.is_some_and(|e| e < 5.0),
        "not balancing at the end: {seq:?}"
    );
    assert!(s.max_abs_theta_deg <= 120.0 && s.max_abs_v <= 10.0);
    (seq, fall)
}

/// One tick of `eng` against `dev` as the loop runs it (read, tick, write, post-write, finish),
/// returning the allocations the engine's phases made on this thread (the device's read and
/// write are not counted). Needs `qube_testkit::CountingAlloc` as the global allocator.
pub fn counted_tick<D: QubeIo>(dev: &mut D, eng: &mut Engine, k: u64) -> usize {
    let raw = dev.read();
    let ts = dev.true_state();
    let t = Instant::now();
    let a0 = qube_testkit::thread_allocations();
    let out = eng.tick(k, raw, ts, t, 0, 0);
    let a1 = qube_testkit::thread_allocations();
    let _ = dev.write(out.v_raw, out.led);
    let a2 = qube_testkit::thread_allocations();
    eng.after_write();
    eng.finish_tick(true, 0, 0, false);
    let a3 = qube_testkit::thread_allocations();
    (a1 - a0) + (a3 - a2)
}
