//! The identification experiments end to end: each shipped scenario runs open loop through
//! `qube run` (supervisor, safety layer, simulator device, MCAP log), and `qube identify` /
//! `qube freq open` recover the true plant's parameters from the log within the accuracy
//! their rustdoc states (`qube_ident::byhand`, `sem`, `freqval`).

use assert_cmd::Command;
use qube_plant::{Model, Params};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube_ident_e2e_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"))
}

/// `qube run SCENARIO --out LOG`; returns the log path.
fn run(scenario: &Path, d: &Path) -> PathBuf {
    let log = d.join("log.mcap");
    let o = Command::cargo_bin("qube")
        .unwrap()
        .arg("run")
        .arg(scenario)
        .arg("--out")
        .arg(&log)
        .args(["--no-plot", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["end"], "completed", "{s}");
    assert_eq!(s["faults"].as_array().unwrap().len(), 0, "{s}");
    log
}

/// `qube <args..> LOG <extra..> --json`, parsed.
fn qube_json(args: &[&str], log: &Path, extra: &[&str]) -> Value {
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(args)
        .arg(log)
        .args(extra)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("no `{k}` in {v}"))
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b) / b
}

/// A copy of a shipped scenario whose simulated true plant differs from the design set (and
/// has measurement noise), for the SEM.
fn mismatched(name: &str, d: &Path) -> PathBuf {
    let text = std::fs::read_to_string(scenario(name)).unwrap();
    let text = text.replacen(
        "kind = \"sim\"\n",
        "kind = \"sim\"\nnoise_std = [0.0015, 0.0015]\nseed = 7\n",
        1,
    );
    let text =
        format!("{text}\n[plant.device.mismatch]\nJp = 1.12\nJtot = 0.9\nBr = 1.15\nBp = 0.85\n");
    let p = d.join(format!("{name}_mismatch.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn friction_from_the_ramp_scenario() {
    let d = dir("friction");
    let log = run(&scenario("ident_friction"), &d);
    let v = qube_json(&["identify", "friction"], &log, &[]);
    let p = Params::default();
    // First motion is late by the spring, threshold and viscous lag (a few percent at
    // 1e-2 V/s); the creep extrapolation keeps only the viscous lag (about 1 %).
    let first = rel(f(&v, "tau_s"), p.tau_s);
    assert!(first > 0.0 && first < 0.06, "{v}");
    assert!(
        rel(f(&v, "tau_s_extrapolated"), p.tau_s).abs() < 0.015,
        "{v}"
    );
}

#[test]
fn stiffness_from_the_step_scenario_lies_in_the_friction_band() {
    let d = dir("stiffness");
    let log = run(&scenario("ident_stiffness"), &d);
    let v = qube_json(&["identify", "stiffness"], &log, &[]);
    let p = Params::default();
    let band = v["ks_band"].as_array().unwrap();
    let (lo, hi) = (band[0].as_f64().unwrap(), band[1].as_f64().unwrap());
    assert!(lo <= p.Ks && p.Ks <= hi, "{v}");
    // The band is +-tau_s / (Km/Rm V) wide around its centre (19 % at 1 V).
    let half = (hi - lo) / (hi + lo);
    assert!((half - p.tau_s * p.Rm / p.Km).abs() < 0.01, "{half}");
}

#[test]
fn motor_from_the_motor_alone_scenario() {
    let d = dir("motor");
    let log = run(&scenario("ident_motor"), &d);
    let v = qube_json(&["identify", "motor"], &log, &[]);
    let p = Params::default();
    let m = Model::new(&p);
    let jmh = p.Jm + p.Jh;
    assert!(rel(f(&v, "k"), m.kv / m.b1).abs() < 0.002, "{v}");
    assert!(rel(f(&v, "tau"), jmh / m.b1).abs() < 0.04, "{v}");
    assert!(rel(f(&v, "jmh"), jmh).abs() < 0.04, "{v}");
    assert!(rel(f(&v, "br"), p.Br).abs() < 0.1, "{v}");
}

#[test]
fn pendulum_from_the_arm_held_scenario() {
    let d = dir("pendulum");
    let log = run(&scenario("ident_pendulum"), &d);
    let v = qube_json(&["identify", "pendulum"], &log, &[]);
    let p = Params::default();
    let jpp = rel(f(&v, "jp_pivot"), p.jp_pivot());
    assert!(jpp > -0.002 && jpp < 0.006, "{v}");
    assert!(rel(f(&v, "jp"), p.Jp).abs() < 0.02, "{v}");
    assert!(rel(f(&v, "bp"), p.Bp).abs() < 0.05, "{v}");
}

#[test]
fn arm_from_the_pendulum_held_scenario() {
    let d = dir("arm");
    let log = run(&scenario("ident_arm"), &d);
    let v = qube_json(&["identify", "arm"], &log, &[]);
    let p = Params::default();
    assert!(rel(f(&v, "ks"), p.Ks).abs() < 0.005, "{v}");
    assert!(rel(f(&v, "jtot"), p.jtot()).abs() < 0.01, "{v}");
    assert!(rel(f(&v, "br"), p.Br).abs() < 0.05, "{v}");
}

fn sem_within_2_percent(name: &str, extra: &[&str]) {
    let d = dir(name);
    let log = run(&mismatched(name, &d), &d);
    let out = d.join("fitted.toml");
    let v = qube_json(
        &["identify", "sem"],
        &log,
        &[&["--out", out.to_str().unwrap()], extra].concat(),
    );
    assert_eq!(v["status"], "converged", "{v}");
    let d0 = Params::default();
    let fitted = Params::load(&out).unwrap();
    for (a, b, k) in [
        (fitted.Jp, d0.Jp * 1.12, "Jp"),
        (fitted.jtot(), d0.jtot() * 0.9, "Jtot"),
        (fitted.Br, d0.Br * 1.15, "Br"),
        (fitted.Bp, d0.Bp * 0.85, "Bp"),
    ] {
        assert!(rel(a, b).abs() < 0.02, "{name} {k}: {a} vs {b}");
    }
}

#[test]
fn sem_on_the_sine_sawtooth_scenario_of_a_mismatched_plant() {
    sem_within_2_percent("ident_sine_sawtooth", &[]);
}

#[test]
fn sem_on_the_chirp_scenario_of_a_mismatched_plant() {
    // The chirp sweeps through the pendulum resonance in a fraction of a second, so alpha
    // alone pins Bp only to about 2 % at this noise; weighting theta too (configurable, as
    // the report's 2.3.6 allows) brings it to about 1 %.
    sem_within_2_percent("ident_chirp", &["--w-theta", "1"]);
}

#[test]
fn open_loop_frequency_validation_from_the_sine_list_scenario() {
    let d = dir("freq");
    let log = run(&scenario("freq_open"), &d);
    let v = qube_json(
        &["freq", "open"],
        &log,
        &["--segment", "20", "--settle", "10"],
    );
    let m = v["measured"].as_array().unwrap();
    assert_eq!(m.len(), 3, "{v}");
    let mut valid = 0;
    for (q, w) in m.iter().zip([3.0, 8.0, 20.0]) {
        assert!((f(q, "w") - w).abs() < 1e-3 * w, "{q}");
        for ch in ["theta", "alpha"] {
            if q[format!("{ch}_valid")].as_bool().unwrap() {
                valid += 1;
                assert!(f(q, &format!("{ch}_err_db")).abs() < 0.5, "{q}");
                assert!(f(q, &format!("{ch}_err_deg")).abs() < 3.0, "{q}");
            }
        }
    }
    assert!(valid >= 5, "{v}");
}

#[test]
fn openloop_scenarios_are_validated_with_the_key_named() {
    use qube_runtime::scenario::ScenarioFile;
    let base = "duration_s = 1.0\n[supervisor]\nstart = \"%START%\"\n[[controller.openloop.input]]\n%SIG%\n";
    let load = |start: &str, sig: &str| {
        let text = base.replace("%START%", start).replace("%SIG%", sig);
        ScenarioFile::from_str(&text, Path::new("x.toml")).map(|_| ())
    };
    assert!(load("track", "kind = \"ramp\"\nslope = 0.01\nt1 = 1.0").is_ok());
    let e = load(
        "balance",
        "kind = \"ramp\"\nslope = 0.01\nt1 = 1.0\n[controller.stabiliser]\nkind = \"lqr\"",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("x.toml") && e.contains("openloop"), "{e}");
    let e = load("track", "kind = \"ramp\"\nslope = 0.01\nt0 = 2.0\nt1 = 1.0")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("[controller.openloop]") && e.contains("t1"),
        "{e}"
    );
    let e = load(
        "track",
        "kind = \"sawtooth\"\namplitude = 1.0\nperiod = 2.0",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("period"), "{e}");
}
