//! Every shipped scenario of the report's experiments runs and meets its outcome: balance held
//! (no fall, no fault), |V| <= 10 V, |theta| <= 120 deg, and the tracking it is about.

use qube_runtime::rt::TraceRow;
use qube_runtime::runner::{run_scenario, RunOptions, RunResult};
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::types::alpha_up;
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn run(name: &str) -> RunResult {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"));
    let sf = ScenarioFile::load(&p).unwrap_or_else(|e| panic!("{e}"));
    run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap()
}

fn limits(r: &RunResult, name: &str) {
    let s = &r.summary;
    assert!(s.faults.is_empty(), "{name}: faults {:?}", s.faults);
    assert!(s.max_abs_v <= 10.0 + 1e-12, "{name}: |V| {}", s.max_abs_v);
    assert!(
        s.max_abs_theta_deg <= 120.0,
        "{name}: |theta| {}",
        s.max_abs_theta_deg
    );
}

fn balanced(r: &RunResult, name: &str, max_alpha_deg: f64) {
    limits(r, name);
    let s = &r.summary;
    assert!(s.caught, "{name}: never engaged the stabiliser");
    assert!(
        !s.transitions.iter().any(|t| t.to == "fall"),
        "{name}: fell: {:?}",
        s.transitions
    );
    let worst = r
        .engine
        .trace()
        .iter()
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(
        worst < max_alpha_deg,
        "{name}: pendulum {worst:.1} deg from upright"
    );
}

fn window(tr: &[TraceRow], t0: f64, t1: f64) -> impl Iterator<Item = &TraceRow> {
    tr.iter().filter(move |r| r.t >= t0 && r.t < t1)
}

fn rms_err_deg(tr: &[TraceRow], t0: f64, t1: f64) -> f64 {
    let v: Vec<f64> = window(tr, t0, t1)
        .map(|r| (r.x[0] - r.theta_ref).powi(2))
        .collect();
    (v.iter().sum::<f64>() / v.len() as f64).sqrt().to_degrees()
}

fn mean_theta_deg(tr: &[TraceRow], t0: f64, t1: f64) -> f64 {
    let v: Vec<f64> = window(tr, t0, t1).map(|r| r.x[0]).collect();
    (v.iter().sum::<f64>() / v.len() as f64).to_degrees()
}

/// Section 6, square wave: each 30 deg step is reached (within 2 deg by the end of the half
/// period) with bounded overshoot.
#[test]
fn pid_square_wave() {
    let r = run("pid_square");
    limits(&r, "pid_square");
    let tr = r.engine.trace();
    for (t_end, target) in [(4.9, 30.0), (9.9, -30.0), (14.9, 30.0), (19.9, -30.0)] {
        let th = mean_theta_deg(tr, t_end - 0.5, t_end);
        assert!(
            (th - target).abs() < 2.0,
            "at {t_end}: theta {th:.2} vs {target}"
        );
    }
    let peak = tr
        .iter()
        .map(|r| r.x[0].to_degrees())
        .fold(f64::MIN, f64::max);
    assert!(peak < 30.0 * 1.3, "overshoot: peak {peak:.1} deg");
}

/// Section 6, sine sweep: tracks at low frequency (the error is mostly the closed loop's phase
/// lag, growing with frequency) and keeps tracking, attenuated, at the end of the sweep.
#[test]
fn pid_sine_sweep() {
    let r = run("pid_sine_sweep");
    limits(&r, "pid_sine_sweep");
    let tr = r.engine.trace();
    let slow = rms_err_deg(tr, 1.0, 6.0);
    let mid = rms_err_deg(tr, 6.0, 12.0);
    assert!(
        slow < 3.0,
        "rms error 0.05-0.2 Hz {slow:.2} deg (amplitude 20 deg)"
    );
    assert!(mid < 9.0 && slow < mid, "rms error 0.2-0.4 Hz {mid:.2} deg");
    let amp_end = window(tr, 25.0, 30.0)
        .map(|r| r.x[0].abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(
        amp_end > 5.0 && amp_end < 25.0,
        "arm amplitude at ~1 Hz {amp_end:.1} deg"
    );
}

/// Section 8.3: each of the six regulator/observer pairs balances for 10 s, ends within 2 deg
/// of upright and keeps the arm near the centre.
#[test]
fn balance_six_pairs() {
    for obs in ["fd", "luenberger", "kalman"] {
        for reg in ["pp", "lqr"] {
            let name = format!("balance_{obs}_{reg}");
            let r = run(&name);
            balanced(&r, &name, 15.0);
            let fe = r.summary.final_alpha_err_deg.unwrap_or(f64::NAN);
            assert!(fe < 2.0, "{name}: final alpha error {fe}");
            assert!(
                r.summary.max_abs_theta_deg < 45.0,
                "{name}: arm {}",
                r.summary.max_abs_theta_deg
            );
        }
    }
}

/// Section 9.4: the extended LQR (Luenberger) and extended PP (Kalman) bring the arm to
/// pi/6 while balancing: zero steady-state error thanks to the integrator.
#[test]
fn position_control_with_balance() {
    for name in ["position_balance", "position_balance_pp_kalman"] {
        let r = run(name);
        balanced(&r, name, 15.0);
        let th = mean_theta_deg(r.engine.trace(), 12.0, 15.0);
        assert!(
            (th - 30.0).abs() < 2.0,
            "{name}: theta settles at {th:.2} deg, want 30"
        );
    }
}

/// Section 9.5: with the 1 Hz, 0.3 rad disturbance from t = 10 s the pendulum stays up and the
/// arm keeps oscillating about the pi/6 reference.
#[test]
fn robustness_disturbance() {
    let r = run("robustness");
    balanced(&r, "robustness", 30.0);
    let tr = r.engine.trace();
    let before = mean_theta_deg(tr, 7.0, 10.0);
    assert!(
        (before - 30.0).abs() < 2.0,
        "before the disturbance {before:.2}"
    );
    let during = mean_theta_deg(tr, 12.0, 20.0);
    assert!(
        (during - 30.0).abs() < 6.0,
        "mean during the disturbance {during:.2}"
    );
}

/// Section 9.6: PP + PID tracks the chirp while balancing the whole 30 s; closely while the
/// chirp is slow.
#[test]
fn pp_pid_chirp_tracking() {
    let r = run("pp_pid_chirp");
    balanced(&r, "pp_pid_chirp", 20.0);
    let e = rms_err_deg(r.engine.trace(), 1.0, 9.0);
    assert!(
        e < 6.0,
        "rms error while slow {e:.2} deg (amplitude 20 deg)"
    );
}
