//! Energy swing-up + LQR (report section 10, `scenarios/swingup.toml`): from rest a few counts
//! off hanging, caught within 5 s, then balanced for 10 s, |V| <= 10 V and |theta| <= 120 deg
//! throughout; also with +-10 % error in mp, Jp and Br between design and simulated plant.

use crate::common::{assert_swung_up_again, knock_over_at};
use qube_runtime::runner::{run_scenario, RunOptions};
use qube_runtime::scenario::{DeviceSpec, ScenarioFile};
use qube_runtime::types::{alpha_up, Mode};
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn check(sf: &ScenarioFile, label: &str) {
    let r = run_scenario(sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let s = &r.summary;
    assert!(s.faults.is_empty(), "{label}: faults {:?}", s.faults);
    let t_catch = s
        .t_catch_s
        .unwrap_or_else(|| panic!("{label}: never caught; transitions {:?}", s.transitions));
    assert!(t_catch <= 5.0, "{label}: caught at {t_catch}");
    assert!(s.max_abs_v <= 10.0 + 1e-12, "{label}: |V| {}", s.max_abs_v);
    assert!(
        s.max_abs_theta_deg <= 120.0,
        "{label}: |theta| {}",
        s.max_abs_theta_deg
    );
    // Balanced for (at least) 10 s after the catch: upright mode, pendulum within the fall
    // window on the *true* state, no fall transition.
    let tr = r.engine.trace();
    let after: Vec<_> = tr
        .iter()
        .filter(|x| x.t > t_catch && x.t <= t_catch + 10.0)
        .collect();
    assert!(after.len() >= 4999, "{label}: run too short");
    assert!(
        after.iter().all(|x| x.mode.is_upright()),
        "{label}: left upright modes; {:?}",
        s.transitions
    );
    let worst = after
        .iter()
        .skip(500)
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(
        worst < 10.0,
        "{label}: pendulum {worst:.1} deg from upright while balancing"
    );
    assert!(
        !s.transitions.iter().any(|t| t.to == Mode::Fall.to_string()),
        "{label}: fell"
    );
}

fn load() -> ScenarioFile {
    ScenarioFile::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/swingup.toml"))
        .unwrap()
}

#[test]
fn swingup_scenario_catches_and_balances() {
    check(&load(), "nominal");
}

#[test]
fn swingup_is_robust_to_ten_percent_mismatch() {
    for fm in [0.9, 1.1] {
        for fj in [0.9, 1.1] {
            for fb in [0.9, 1.1] {
                let mut sf = load();
                let DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
                cfg.mismatch.mp = fm;
                cfg.mismatch.Jp = fj;
                cfg.mismatch.Br = fb;
                check(&sf, &format!("mp x{fm} Jp x{fj} Br x{fb}"));
            }
        }
    }
}

#[test]
fn simulated_runs_are_bit_identical() {
    let sf = load();
    let a = run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let b = run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let (ta, tb) = (a.engine.trace(), b.engine.trace());
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(tb) {
        assert_eq!(x.x.map(f64::to_bits), y.x.map(f64::to_bits));
        assert_eq!(x.v_applied.to_bits(), y.v_applied.to_bits());
    }
}

/// Knocked off balance (a 0.15 s, 8 V voltage pulse at t = 6 s), the supervisor detects the
/// fall, swings up again and catches it a second time; no fault.
#[test]
fn fall_is_detected_and_swung_up_again() {
    let mut sf = load();
    knock_over_at(&mut sf, 6.0);
    let r = run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let s = &r.summary;
    let (seq, fall) = assert_swung_up_again(s);
    assert!(s.transitions[fall].t_s > 6.0);
    assert!(
        s.transitions[fall..]
            .iter()
            .any(|t| t.from == "fall" && t.to == "swing_up"),
        "{seq:?}"
    );
}
