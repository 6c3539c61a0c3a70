//! Closed-loop frequency validation end to end (report sections 7 and 9.3, figures 26 and
//! 34-37): each shipped `scenarios/freq_closed_*.toml` runs through `qube run` (supervisor,
//! safety layer, simulator device with 2048-count encoders, MCAP log) once per sine
//! reference, and `qube freq closed LOGS --simulate --json` compares `theta_ref -> theta`
//! with the model curve it rebuilds from the scenario in the logs' metadata: the loop as run
//! at 2 ms (`qube_mpc::closed_loop::ArmLoop::discrete`).
//!
//! Two checks per point:
//! - the **unquantised** rerun (`--simulate`: nonlinear simulator, 2^24 counts/rev, no
//!   noise) against the model: within 0.1 dB and 1 deg (measured over the full sweep at most
//!   0.08 dB and 0.48 deg, the largest where the arm swings widest: small-angle
//!   linearisation): the model is the implementation;
//! - the **logged** run (quantised encoders) against the model, where theta is above the
//!   4-count floor. The quantisation of alpha (3.07 mrad) makes the balancing loops chatter
//!   (the filtered derivative turns one count in 2 ms into 1.2 rad/s), which biases the
//!   describing-function gain of the loop; the bias is largest on the flank of the closed-loop
//!   resonance. Measured over the full sweep (`full_sweep`, 0.5-12 rad/s): integral-extended
//!   designs within 0.46 dB and 2.6 deg, the PID within 0.001 dB and 0.02 deg (pendulum down,
//!   no chatter), hence the tolerances 0.5 dB and 3 deg; the plain (non-extended) designs and
//!   PP + PID (9.6), whose arm has no integral action on the quantisation's bias, within
//!   0.76 dB and 6.7 deg, hence 1 dB and 8 deg.
//!
//! The reference amplitude falls with frequency (the closed-loop gain peaks at +10 dB and the
//! pendulum swing grows with the arm's acceleration): [`amplitude`].

use assert_cmd::Command;
use serde_json::Value;
use std::path::{Path, PathBuf};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube_freq_closed_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"))
}

/// The sine amplitude [rad] used at `w` [rad/s] (the PID loop with the pendulum hanging
/// tolerates more: its gain falls above 4 rad/s, but at 12 rad/s the pendulum's resonance
/// at 15.6 rad/s is excited and 0.3 rad already gives 2 dB of nonlinear error).
fn amplitude(name: &str, w: f64) -> f64 {
    if name == "freq_closed_pid" {
        return if w < 10.0 { 0.3 } else { 0.1 };
    }
    match w {
        w if w <= 1.0 => 0.2,
        w if w <= 2.0 => 0.15,
        w if w <= 4.0 => 0.06,
        w if w <= 8.0 => 0.03,
        _ => 0.025,
    }
}

/// A copy of the shipped scenario with a sine reference at `w`, lasting 10 s of transient
/// plus at least 10 periods (and 10 s); `qube run` it and return the log.
fn run(name: &str, w: f64, d: &Path) -> PathBuf {
    let text = std::fs::read_to_string(scenario(name)).unwrap();
    let period = 2.0 * std::f64::consts::PI / w;
    let duration = 10.0 + (10.0 * period).max(10.0);
    let mut out = String::new();
    let mut seen = 0;
    for line in text.lines() {
        let l = if line.starts_with("freq_hz =") {
            seen += 1;
            format!("freq_hz = {}", w / (2.0 * std::f64::consts::PI))
        } else if line.starts_with("amplitude =") {
            seen += 1;
            format!("amplitude = {}", amplitude(name, w))
        } else if line.starts_with("duration_s =") {
            seen += 1;
            format!("duration_s = {duration}")
        } else {
            line.to_string()
        };
        out += &l;
        out.push('\n');
    }
    assert_eq!(
        seen, 3,
        "{name}: expected freq_hz, amplitude and duration_s lines"
    );
    let toml = d.join(format!("{name}_{w}.toml"));
    std::fs::write(&toml, out).unwrap();
    let log = d.join(format!("{name}_{w}.mcap"));
    qube_run(&toml, &log, &format!("{name} at {w}"));
    log
}

/// `qube run SCENARIO --out LOG`, which must complete without a fault.
fn qube_run(scenario: &Path, log: &Path, what: &str) {
    let o = Command::cargo_bin("qube")
        .unwrap()
        .arg("run")
        .arg(scenario)
        .arg("--out")
        .arg(log)
        .args(["--no-plot", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["end"], "completed", "{what}: {s}");
    assert_eq!(s["faults"].as_array().unwrap().len(), 0, "{what}: {s}");
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("no `{k}` in {v}"))
}

/// Worst measured and simulated errors of one pair.
#[derive(Debug, Default, Clone, Copy)]
struct Worst {
    db: f64,
    deg: f64,
    sim_db: f64,
    sim_deg: f64,
}

/// Run `name` at each of `ws`, validate all logs in one `qube freq closed` call (writing
/// `plot` if given) and check every point; returns the worst errors.
fn validate(name: &str, label: &str, ws: &[f64], tol: (f64, f64), plot: Option<&Path>) -> Worst {
    let d = dir(name);
    let logs: Vec<PathBuf> = ws.iter().map(|&w| run(name, w, &d)).collect();
    check(name, label, &logs, &[], ws, tol, plot)
}

/// `qube freq closed LOGS --settle 10 --simulate --json` (plus `extra`) and the checks of
/// [`validate`] on each of its points, expected at `ws`.
fn check(
    name: &str,
    label: &str,
    logs: &[PathBuf],
    extra: &[&str],
    ws: &[f64],
    tol: (f64, f64),
    plot: Option<&Path>,
) -> Worst {
    let mut cmd = Command::cargo_bin("qube").unwrap();
    cmd.args(["freq", "closed"])
        .args(logs)
        .args(["--settle", "10", "--simulate", "--json"])
        .args(extra);
    if let Some(p) = plot {
        cmd.arg("--plot").arg(p);
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["model"], label, "{v}");
    let (m, s) = (
        v["measured"].as_array().unwrap(),
        v["simulated"].as_array().unwrap(),
    );
    assert_eq!(m.len(), ws.len(), "{v}");
    assert_eq!(s.len(), ws.len(), "{v}");
    let mut worst = Worst::default();
    for ((q, p), &w) in m.iter().zip(s).zip(ws) {
        assert!((f(q, "w") - w).abs() < 1e-3 * w, "{q}");
        assert!(
            q["valid"].as_bool().unwrap(),
            "{name} at {w}: under the floor: {q}"
        );
        let (db, deg) = (f(q, "err_db"), f(q, "err_deg"));
        assert!(
            db.abs() < tol.0 && deg.abs() < tol.1,
            "{name} at {w} rad/s: measured vs model {db:+.3} dB {deg:+.2} deg (tolerance {tol:?}): {q}"
        );
        let (sdb, sdeg) = (f(p, "err_db"), f(p, "err_deg"));
        assert!(
            sdb.abs() < 0.1 && sdeg.abs() < 1.0,
            "{name} at {w} rad/s: unquantised simulation vs model {sdb:+.4} dB {sdeg:+.3} deg: {p}"
        );
        worst.db = worst.db.max(db.abs());
        worst.deg = worst.deg.max(deg.abs());
        worst.sim_db = worst.sim_db.max(sdb.abs());
        worst.sim_deg = worst.sim_deg.max(sdeg.abs());
    }
    worst
}

/// The report's tolerance for the integral-extended designs and the PID.
const TIGHT: (f64, f64) = (0.5, 3.0);
/// The plain designs (see the module docs).
const PLAIN: (f64, f64) = (1.0, 8.0);

/// Every pair: scenario, model label, tolerance.
const PAIRS: [(&str, &str, (f64, f64)); 13] = [
    ("freq_closed_lqr_integral_fd", "lqr-integral + fd", TIGHT), // figure 34
    (
        "freq_closed_pp_integral_luenberger",
        "pp-integral + luenberger",
        TIGHT,
    ), // figure 35
    (
        "freq_closed_pp_integral_kalman",
        "pp-integral + kalman",
        TIGHT,
    ), // figure 36
    (
        "freq_closed_lqr_integral_kalman",
        "lqr-integral + kalman",
        TIGHT,
    ), // figure 37
    ("freq_closed_pp_integral_fd", "pp-integral + fd", TIGHT),
    (
        "freq_closed_lqr_integral_luenberger",
        "lqr-integral + luenberger",
        TIGHT,
    ),
    ("freq_closed_pp_fd", "pp + fd", PLAIN),
    ("freq_closed_pp_luenberger", "pp + luenberger", PLAIN),
    ("freq_closed_pp_kalman", "pp + kalman", PLAIN),
    ("freq_closed_lqr_fd", "lqr + fd", PLAIN),
    ("freq_closed_lqr_luenberger", "lqr + luenberger", PLAIN),
    ("freq_closed_lqr_kalman", "lqr + kalman", PLAIN),
    ("freq_closed_pp_pid_fd", "pp-pid + fd", PLAIN), // 9.6
];

/// Figure 34 as one run (`scenarios/freq_closed_sweep.toml`: `[reference_sines]` at 1, 4
/// and 12 rad/s in 40 s segments) read back with `--segment 40`: the same points and
/// tolerances as the one-frequency runs of the same design.
#[test]
fn figure_34_as_one_sweep_run_with_reference_sines() {
    let name = "freq_closed_sweep";
    let d = dir(name);
    let log = d.join("sweep.mcap");
    qube_run(&scenario(name), &log, name);
    let plot = d.join("sweep.png");
    let w = check(
        name,
        "lqr-integral + fd",
        &[log],
        &["--segment", "40"],
        &[1.0, 4.0, 12.0],
        TIGHT,
        Some(&plot),
    );
    eprintln!("sweep: worst {w:?}");
    assert!(std::fs::metadata(&plot).unwrap().len() > 10_000);
}

fn pair(i: usize, ws: &[f64]) {
    let (name, label, tol) = PAIRS[i];
    validate(name, label, ws, tol, None);
}

#[test]
fn figure_34_extended_lqr_with_filtered_derivative() {
    pair(0, &[1.0, 4.0, 12.0]);
}

#[test]
fn figure_35_extended_pp_with_luenberger() {
    pair(1, &[1.0, 4.0, 12.0]);
}

#[test]
fn figure_36_extended_pp_with_kalman() {
    pair(2, &[1.0, 4.0, 12.0]);
}

#[test]
fn figure_37_extended_lqr_with_kalman() {
    pair(3, &[1.0, 4.0, 12.0]);
}

#[test]
fn extended_pp_with_filtered_derivative() {
    pair(4, &[1.0, 4.0, 12.0]);
}

#[test]
fn extended_lqr_with_luenberger() {
    pair(5, &[1.0, 4.0, 12.0]);
}

#[test]
fn plain_designs_with_each_observer() {
    for i in 6..12 {
        pair(i, &[1.0, 4.0]);
    }
}

#[test]
fn pp_plus_outer_pid_section_9_6() {
    pair(12, &[1.0, 4.0]);
}

#[test]
fn figure_26_pid_from_the_log_metadata_with_plots() {
    // The PID gains are designed from the logged scenario's spec (no --pid needed); PNG and
    // SVG figures with measured points, simulated points and both model curves.
    let d = dir("plots");
    for ext in ["png", "svg"] {
        let fig = d.join(format!("pid.{ext}"));
        validate("freq_closed_pid", "pid", &[1.0, 8.0], TIGHT, Some(&fig));
        let len = std::fs::metadata(&fig).unwrap().len();
        assert!(len > 10_000, "{}: {len} bytes", fig.display());
    }
    let svg = std::fs::read_to_string(d.join("pid.svg")).unwrap();
    for text in ["measured", "simulated", "as run", "continuous design"] {
        assert!(svg.contains(text), "legend lacks `{text}`");
    }
}

#[test]
fn ekf_balance_is_modelled_by_separation() {
    // The EKF near upright is a linear observer on the exact model: the reference does not
    // excite its error, so the loop is the state-feedback one.
    validate(
        "freq_closed_lqr_integral",
        "lqr-integral + exact (ekf)",
        &[2.0],
        TIGHT,
        None,
    );
}

#[test]
fn overrides_mixed_logs_and_open_loop_logs() {
    let d = dir("errors");
    let a = run("freq_closed_pp_integral_kalman", 4.0, &d);
    let b = run("freq_closed_lqr_integral_fd", 4.0, &d);
    let q = |args: &[&str], logs: &[&PathBuf]| {
        Command::cargo_bin("qube")
            .unwrap()
            .args(["freq", "closed"])
            .args(logs)
            .args(args)
            .output()
            .unwrap()
    };
    // Two different loops in one call: one clear line naming both.
    let o = q(&["--settle", "10"], &[&a, &b]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("pp-integral + kalman")
            && e.contains("lqr-integral + fd")
            && e.lines().count() == 1,
        "{e}"
    );
    // An explicit model: the wrong controller misses by far more than the tolerance.
    let o = q(
        &[
            "--settle",
            "10",
            "--json",
            "--controller",
            "lqr",
            "--observer",
            "fd",
        ],
        &[&a],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["model"], "lqr + fd");
    let p = &v["measured"][0];
    assert!(
        f(p, "err_db").abs() > 1.0 || f(p, "err_deg").abs() > 10.0,
        "{p}"
    );
    // An open-loop experiment is not a closed-loop one.
    let open = Command::cargo_bin("qube")
        .unwrap()
        .arg("run")
        .arg(scenario("freq_open"))
        .arg("--out")
        .arg(d.join("open.mcap"))
        .args(["--no-plot", "--json"])
        .output()
        .unwrap();
    assert!(open.status.success());
    let o = q(&["--settle", "10"], &[&d.join("open.mcap")]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("tracker"), "{e}");
}

#[test]
fn csv_without_metadata_needs_an_explicit_model() {
    // A CSV export has no scenario: no model curve unless one is named; `--controller pid`
    // designs the default PID (the one the shipped scenario ran).
    let d = dir("csv");
    let log = run("freq_closed_pid", 4.0, &d);
    let e = qube_ident::log::read_experiment(&log).unwrap();
    let csv = d.join("pid.csv");
    std::fs::write(
        &csv,
        qube_ident::log::to_csv(&e.record, e.theta_ref.as_deref()),
    )
    .unwrap();
    let q = |extra: &[&str]| -> Value {
        let o = Command::cargo_bin("qube")
            .unwrap()
            .args(["freq", "closed"])
            .arg(&csv)
            .args(["--settle", "10", "--json"])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let v = q(&[]);
    assert!(
        v["model"].is_null() && v["measured"][0]["err_db"].is_null(),
        "{v}"
    );
    let v = q(&["--controller", "pid"]);
    assert_eq!(v["model"], "pid");
    let p = &v["measured"][0];
    assert!(
        f(p, "err_db").abs() < 0.5 && f(p, "err_deg").abs() < 3.0,
        "{p}"
    );
}

/// The report's sweep for every pair (0.5-12 rad/s), with figures in the temp directory;
/// prints the worst errors per pair (the numbers in the module docs and scenarios/README).
#[test]
#[ignore = "full sweep: 13 pairs x 4-6 frequencies and the PID, about 80 s"]
fn full_sweep() {
    let ws = [0.5, 1.0, 2.0, 4.0, 8.0, 12.0];
    let d = dir("sweep");
    let mut rows = vec![];
    for (name, label, tol) in PAIRS {
        // The plain designs' gain falls past 4 rad/s (-2.6 dB at 8, -6 dB at 12): at these
        // amplitudes the arm moves a few counts there, too close to the floor.
        let ws: &[f64] = if tol == PLAIN { &ws[..4] } else { &ws };
        let w = validate(name, label, ws, tol, Some(&d.join(format!("{name}.png"))));
        rows.push((label, w));
    }
    // At 12 rad/s the hanging pendulum's resonance (15.6 rad/s) swings it far enough for
    // the sin(alpha) nonlinearity to show even unquantised (0.5 dB at 0.12 rad).
    let w = validate(
        "freq_closed_pid",
        "pid",
        &ws[..5],
        TIGHT,
        Some(&d.join("freq_closed_pid.svg")),
    );
    rows.push(("pid", w));
    for (l, w) in rows {
        eprintln!(
            "{l:28} measured {:.3} dB {:.2} deg   unquantised {:.4} dB {:.3} deg",
            w.db, w.deg, w.sim_db, w.sim_deg
        );
    }
    eprintln!("figures in {}", d.display());
}
