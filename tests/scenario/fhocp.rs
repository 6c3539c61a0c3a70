//! Issue 5 done-when: `scenarios/swingup_fhocp.toml` replays the shipped FHOCP solution
//! (`scenarios/data/fhocp_default.json`) open loop on a simulator without model error, reaches
//! the catch window and the LQR balances; |V| <= 10 V and |theta| <= 120 deg throughout.

use qube_runtime::runner::{run_scenario, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::types::{alpha_up, Mode};
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn shipped_trajectory_is_the_reports_problem_solved() {
    // The compact file (no 2 ms resimulation) keeps the solver's summary, t, u, x, params and
    // problem; the runtime's replay reader needs only t, u, x.
    let text = std::fs::read_to_string(root().join("scenarios/data/fhocp_default.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["status"], "Solved");
    assert_eq!(v["u"].as_array().unwrap().len(), 250);
    assert_eq!(v["x"].as_array().unwrap().len(), 251);
    let cost = v["cost"].as_f64().unwrap();
    // Matches or beats the reference optimum of the issue (2753.55).
    assert!(cost <= 2753.55, "cost {cost}");
    let umax = v["u"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u.as_f64().unwrap().abs())
        .fold(0.0, f64::max);
    assert!(umax <= 10.0 + 1e-9);
}

#[test]
fn fhocp_replay_reaches_catch_window_and_balances() {
    let sf = ScenarioFile::load(&root().join("scenarios/swingup_fhocp.toml")).unwrap();
    let r = run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let s = &r.summary;
    assert!(s.faults.is_empty(), "faults {:?}", s.faults);
    let t_catch = s
        .t_catch_s
        .unwrap_or_else(|| panic!("never caught; transitions {:?}", s.transitions));
    // The plan reaches upright at ~1.8 s (of its 5 s horizon); the catch must come from the
    // replay itself, not from the hand-over at its end.
    assert!(t_catch < 3.0, "caught at {t_catch}");
    assert!(
        s.transitions
            .iter()
            .any(|t| t.to == Mode::Catch.to_string() && t.reason == "entered catch window"),
        "{:?}",
        s.transitions
    );
    assert!(s.max_abs_v <= 10.0 + 1e-12, "|V| {}", s.max_abs_v);
    assert!(
        s.max_abs_theta_deg <= 120.0,
        "|theta| {}",
        s.max_abs_theta_deg
    );
    assert!(
        !s.transitions.iter().any(|t| t.to == Mode::Fall.to_string()),
        "fell: {:?}",
        s.transitions
    );
    let tr = r.engine.trace();
    let after: Vec<_> = tr.iter().filter(|x| x.t > t_catch + 1.0).collect();
    assert!(after.len() > 3000, "run too short");
    assert!(after.iter().all(|x| x.mode.is_upright()));
    let worst = after
        .iter()
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(
        worst < 5.0,
        "pendulum {worst:.2} deg from upright while balancing"
    );
}
