//! Issue 6 proofs on the runtime: `scenarios/swingup_mpc.toml` (the FHOCP swing-up tracked by
//! the LTV-MPC, LQR on catch) catches and balances; with mp, Jp, Br and Ks of the simulated
//! plant off by +-10 % (plus quantised encoders and static friction) the open-loop replay of
//! the same sequence misses the catch where the MPC catches; a failed MPC tick lands in the
//! MCAP log as an attachment that `qube qp replay` re-solves.

use qube_plant::sim::FrictionModel;
use qube_runtime::runner::{run_scenario, RunOptions, RunResult};
use qube_runtime::scenario::{DeviceSpec, ScenarioFile, SwingUpSpec};
use qube_runtime::types::{alpha_up, Mode};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn load() -> ScenarioFile {
    ScenarioFile::load(&root().join("scenarios/swingup_mpc.toml")).unwrap()
}

fn run(sf: &ScenarioFile, log: Option<PathBuf>) -> RunResult {
    let opts = RunOptions {
        log,
        ..Default::default()
    };
    run_scenario(sf, &opts, &AtomicBool::new(false)).unwrap()
}

/// The same scenario with the MPC replaced by the open-loop replay of its trajectory.
fn as_replay(mut sf: ScenarioFile) -> ScenarioFile {
    sf.scenario.controller.swingup = Some(SwingUpSpec::Replay {
        file: "data/fhocp_default.json".into(),
    });
    sf
}

fn with_mismatch(mut sf: ScenarioFile, s: [f64; 4], friction: FrictionModel) -> ScenarioFile {
    let DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
    cfg.mismatch.mp = 1.0 + s[0];
    cfg.mismatch.Jp = 1.0 + s[1];
    cfg.mismatch.Br = 1.0 + s[2];
    cfg.mismatch.Ks = 1.0 + s[3];
    cfg.friction = friction;
    cfg.quantize = true;
    sf
}

/// Caught (at some time), then balanced to the end: upright modes, no fall, the true
/// pendulum within 5 deg of upright from 1 s after the catch. Returns t_catch.
fn balanced(r: &RunResult) -> Option<f64> {
    let s = &r.summary;
    let t_catch = s.t_catch_s?;
    if s.transitions.iter().any(|t| t.to == Mode::Fall.to_string()) {
        return None;
    }
    let tr = r.engine.trace();
    let after: Vec<_> = tr.iter().filter(|x| x.t > t_catch + 1.0).collect();
    if after.len() < 1000 || !after.iter().all(|x| x.mode.is_upright()) {
        return None;
    }
    let worst = after
        .iter()
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max);
    (worst < 5f64.to_radians()).then_some(t_catch)
}

fn bounds_hold(r: &RunResult, label: &str) {
    let s = &r.summary;
    assert!(s.faults.is_empty(), "{label}: faults {:?}", s.faults);
    assert!(s.max_abs_v <= 10.0 + 1e-12, "{label}: |V| {}", s.max_abs_v);
    assert!(
        s.max_abs_theta_deg <= 120.0,
        "{label}: |theta| {}",
        s.max_abs_theta_deg
    );
}

fn corners() -> Vec<[f64; 4]> {
    let mut v = Vec::new();
    for a in [-0.1, 0.1] {
        for b in [-0.1, 0.1] {
            for c in [-0.1, 0.1] {
                for d in [-0.1, 0.1] {
                    v.push([a, b, c, d]);
                }
            }
        }
    }
    v
}

#[test]
#[ignore = "exploration: prints replay and MPC results on all 16 corners"]
fn explore_corners() {
    for fr in [FrictionModel::DeadZone, FrictionModel::Coulomb] {
        for c in corners() {
            let rp = run(&as_replay(with_mismatch(load(), c, fr)), None);
            let rm = run(&with_mismatch(load(), c, fr), None);
            println!(
                "{fr:?} {c:?}: replay {:?} (tcatch {:?}) | mpc {:?} |V| {:.2} |th| {:.1} trans {}",
                balanced(&rp),
                rp.summary.t_catch_s,
                balanced(&rm),
                rm.summary.max_abs_v,
                rm.summary.max_abs_theta_deg,
                rm.summary.transitions.len()
            );
        }
    }
}

fn mpc_fallbacks(r: &RunResult) -> usize {
    r.summary
        .transitions
        .iter()
        .filter(|t| t.reason.contains("mpc:"))
        .count()
}

#[test]
fn swingup_mpc_catches_and_balances() {
    let r = run(&load(), None);
    bounds_hold(&r, "nominal");
    let t_catch = balanced(&r).unwrap_or_else(|| panic!("{:?}", r.summary.transitions));
    assert!(t_catch < 3.0, "caught at {t_catch}");
    assert!(
        r.summary
            .transitions
            .iter()
            .any(|t| t.to == Mode::Catch.to_string() && t.reason == "entered catch window"),
        "{:?}",
        r.summary.transitions
    );
    assert_eq!(mpc_fallbacks(&r), 0, "{:?}", r.summary.transitions);
}

/// All 16 corners of +-10 % in mp, Jp, Br, Ks with the report's dead-zone friction and
/// 2048-count encoders: the open-loop replay never catches (it only reaches the hand-over at
/// the end of the plan, and the LQR cannot recover from there), the MPC catches and balances
/// in each, with |V| <= 10 V and |theta| <= 120 deg and no fallback.
#[test]
fn mpc_catches_where_open_loop_replay_fails_under_mismatch() {
    for c in corners() {
        let label = format!("mp/Jp/Br/Ks {c:?}");
        let rp = run(
            &as_replay(with_mismatch(load(), c, FrictionModel::DeadZone)),
            None,
        );
        assert!(
            balanced(&rp).is_none(),
            "{label}: the open-loop replay should fail; {:?}",
            rp.summary.transitions
        );
        assert!(
            !rp.summary
                .transitions
                .iter()
                .any(|t| t.reason == "entered catch window" && t.t_s < 5.0),
            "{label}: replay reached the catch window: {:?}",
            rp.summary.transitions
        );
        let rm = run(&with_mismatch(load(), c, FrictionModel::DeadZone), None);
        bounds_hold(&rm, &label);
        let t = balanced(&rm).unwrap_or_else(|| {
            panic!("{label}: MPC did not balance: {:?}", rm.summary.transitions)
        });
        assert!(t < 3.0, "{label}: caught at {t}");
        assert_eq!(
            mpc_fallbacks(&rm),
            0,
            "{label}: {:?}",
            rm.summary.transitions
        );
    }
}

/// A QP time budget no solver meets (realtime on, 1e-6 of the tick): the first MPC tick times
/// out, the supervisor falls back in that tick, the failed QP lands in the MCAP log, and
/// `qube qp replay LOG --index 0` re-solves it.
#[test]
fn failed_tick_becomes_an_attachment_that_qp_replay_resolves() {
    let dir = std::env::temp_dir().join(format!("qube_scenario_mpc_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("timeout.mcap");
    let mut sf = load();
    sf.scenario.duration_s = 1.0;
    let Some(SwingUpSpec::Mpc(spec)) = &mut sf.scenario.controller.swingup else {
        panic!("swingup_mpc.toml has an MPC swing-up");
    };
    spec.settings
        .insert("realtime".into(), toml::Value::Boolean(true));
    spec.settings
        .insert("budget_fraction".into(), toml::Value::Float(1e-6));
    let r = run(&sf, Some(log.clone()));
    assert!(
        r.summary
            .transitions
            .iter()
            .any(|t| t.reason.ends_with("mpc: QP timeout")),
        "{:?}",
        r.summary.transitions
    );
    let bytes = std::fs::read(&log).unwrap();
    let arts = qube_runtime::control::mpc::read_artefacts_from_mcap(&bytes).unwrap();
    assert!(!arts.is_empty(), "no artefact in the log");
    assert!(arts[0].0.starts_with("mpc-qp-artefact-"));
    assert_eq!(arts[0].1.settings.budget_fraction, 1e-6);

    let out = std::process::Command::new(env!("CARGO_BIN_EXE_qube"))
        .args(["qp", "replay"])
        .arg(&log)
        .args(["--index", "0"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "qp replay failed: {stdout} {stderr}");
    assert!(stdout.contains("Solved"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad MPC settings are one-line errors naming the key.
#[test]
fn mpc_settings_errors_name_the_key() {
    let text = std::fs::read_to_string(root().join("scenarios/swingup_mpc.toml")).unwrap();
    let path = root().join("scenarios/swingup_mpc.toml");
    let cases = [
        ("horizon = 25", "horizon = 0", "settings.horizon"),
        ("r = 0.1", "r = 0.1\nbogus = 1", "bogus"),
        (
            "budget_fraction = 0.5",
            "budget_fraction = 2.0",
            "settings.budget_fraction",
        ),
        (
            "file = \"data/fhocp_default.json\"",
            "file = \"data/fhocp_default.json\"\ntheta_ref = 0.5",
            "exactly one reference",
        ),
        (
            "file = \"data/fhocp_default.json\"",
            "file = \"data/missing.json\"",
            "key `file`",
        ),
    ];
    one_line_errors(&path, &text, &cases);
}

/// Each `(from, to, want)`: the file `text` with `from` replaced by `to` is refused with one
/// line that names `path` and contains `want`.
fn one_line_errors(path: &Path, text: &str, cases: &[(&str, &str, &str)]) {
    for &(from, to, want) in cases {
        assert!(text.contains(from), "{from}");
        let bad = text.replacen(from, to, 1);
        let e = ScenarioFile::from_str(&bad, path)
            .err()
            .unwrap_or_else(|| panic!("{to}: accepted"));
        let msg = e.to_string();
        assert!(msg.contains(want), "{to}: {msg}");
        assert!(msg.starts_with(&path.display().to_string()), "{msg}");
        assert!(!msg.contains('\n'), "{to}: not one line: {msg}");
    }
}

/// `scenarios/mpc_balance.toml`: the set-point MPC balances after the LQR catch and follows the
/// pi/6 step on theta (report 9.4), with the report's friction, no fallback.
#[test]
fn mpc_balance_follows_the_theta_step() {
    let sf = ScenarioFile::load(&root().join("scenarios/mpc_balance.toml")).unwrap();
    let r = run(&sf, None);
    bounds_hold(&r, "mpc_balance");
    assert!(
        r.summary
            .transitions
            .iter()
            .any(|t| t.to == Mode::Balance.to_string()),
        "{:?}",
        r.summary.transitions
    );
    assert_eq!(mpc_fallbacks(&r), 0, "{:?}", r.summary.transitions);
    assert!(!r
        .summary
        .transitions
        .iter()
        .any(|t| t.to == Mode::Fall.to_string()));
    let tr = r.engine.trace();
    let tail: Vec<_> = tr.iter().filter(|x| x.t > 6.0).collect();
    assert!(tail.len() > 900);
    let mean_theta = tail.iter().map(|x| x.x[0]).sum::<f64>() / tail.len() as f64;
    assert!(
        (mean_theta - std::f64::consts::FRAC_PI_6).abs() < 2f64.to_radians(),
        "theta settles at {} deg",
        mean_theta.to_degrees()
    );
    let worst = tail
        .iter()
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 3f64.to_radians(),
        "alpha {} deg",
        worst.to_degrees()
    );
}

fn window(tr: &[qube_runtime::rt::TraceRow], t0: f64, t1: f64) -> Vec<&qube_runtime::rt::TraceRow> {
    tr.iter().filter(|x| x.t >= t0 && x.t < t1).collect()
}

/// `scenarios/mpc_robustness.toml`: report 9.5's robustness test with the set-point MPC
/// balancing (theta_ref = pi/6 from 1 s, a 1 Hz 0.3 rad sine on the measured arm angle from
/// 10 s, dead-zone friction, quantised encoders). Before the disturbance the arm tracks pi/6
/// closely; during it the arm's mean stays at pi/6 and the pendulum stays up, with no
/// fallback and far from the limits. The same test with the report's extended LQR +
/// Luenberger (`scenarios/robustness.toml`) saturates the input and swings the pendulum
/// further: the MPC needs less than 6 V where the LQR hits 10 V.
#[test]
fn mpc_balance_robustness_of_9_5() {
    let sf = ScenarioFile::load(&root().join("scenarios/mpc_robustness.toml")).unwrap();
    let r = run(&sf, None);
    bounds_hold(&r, "mpc_robustness");
    assert_eq!(mpc_fallbacks(&r), 0, "{:?}", r.summary.transitions);
    assert!(
        !r.summary
            .transitions
            .iter()
            .any(|t| t.to == Mode::Fall.to_string()),
        "{:?}",
        r.summary.transitions
    );
    let tr = r.engine.trace();
    let pi6 = std::f64::consts::FRAC_PI_6;
    // tracking before the disturbance: RMS and worst error of the true arm angle
    let before = window(tr, 3.0, 10.0);
    let rms = (before.iter().map(|x| (x.x[0] - pi6).powi(2)).sum::<f64>() / before.len() as f64)
        .sqrt()
        .to_degrees();
    let worst = before
        .iter()
        .map(|x| (x.x[0] - pi6).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(
        rms < 1.0 && worst < 2.5,
        "before: rms {rms:.2} worst {worst:.2} deg"
    );
    // during: the mean stays at pi/6, the pendulum up
    let during = window(tr, 12.0, 20.0);
    let mean = during.iter().map(|x| x.x[0]).sum::<f64>() / during.len() as f64;
    assert!(
        (mean - pi6).abs() < 3f64.to_radians(),
        "mean theta during the disturbance {:.2} deg",
        mean.to_degrees()
    );
    let alpha = tr
        .iter()
        .filter(|x| x.t > 1.0)
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(alpha < 15.0, "alpha {alpha:.1} deg from upright");
    assert!(
        r.summary.max_abs_v < 6.0,
        "max |V| {:.2}",
        r.summary.max_abs_v
    );
    assert!(r.summary.max_abs_theta_deg < 90.0);

    // the report's scheme on the same test
    let lqr = run(
        &ScenarioFile::load(&root().join("scenarios/robustness.toml")).unwrap(),
        None,
    );
    assert!(
        lqr.summary.max_abs_v > r.summary.max_abs_v + 2.0,
        "LQR {:.2} V vs MPC {:.2} V",
        lqr.summary.max_abs_v,
        r.summary.max_abs_v
    );
}

/// `scenarios/mpc_steps.toml`: the set-point MPC follows theta_ref steps of pi/6 (up at 1 s
/// and 5 s, down at 3 s and 7 s) on a plant 10 % off the design model (mp, Jp, Br, Ks), with
/// dead-zone friction and quantised encoders: within 1.5 s of each step the arm is within
/// 3 deg of the reference (no integral action: the cable spring and the friction leave ~2
/// deg), the pendulum within 6 deg of upright throughout, no fallback, |V| < 10 V.
#[test]
fn mpc_balance_follows_pi_over_6_steps_under_mismatch() {
    let sf = ScenarioFile::load(&root().join("scenarios/mpc_steps.toml")).unwrap();
    let r = run(&sf, None);
    bounds_hold(&r, "mpc_steps");
    assert_eq!(mpc_fallbacks(&r), 0, "{:?}", r.summary.transitions);
    assert!(
        r.summary.max_abs_v < 10.0,
        "saturated: {}",
        r.summary.max_abs_v
    );
    let tr = r.engine.trace();
    let pi6 = std::f64::consts::FRAC_PI_6;
    for (ts, want) in [(1.0, pi6), (3.0, 0.0), (5.0, pi6), (7.0, 0.0)] {
        let w = window(tr, ts + 1.5, ts + 2.0);
        assert!(w.len() > 200);
        assert!(w.iter().all(|x| (x.theta_ref - want).abs() < 1e-6));
        let e = w
            .iter()
            .map(|x| (x.x[0] - want).abs())
            .fold(0.0, f64::max)
            .to_degrees();
        assert!(e < 3.0, "step at {ts} s: error {e:.2} deg 1.5 s later");
    }
    let alpha = tr
        .iter()
        .filter(|x| x.t > 0.5)
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(alpha < 6.0, "alpha {alpha:.1} deg from upright");
    let o = r
        .summary
        .controllers
        .iter()
        .find(|c| c.name == "mpc-balance")
        .and_then(|c| c.outcomes)
        .expect("MPC statistics");
    let balancing = tr.iter().filter(|x| x.mode == Mode::Balance).count() as u64;
    assert_eq!(o.solved, balancing, "one solved QP per balance tick");
}

/// README's main job: `qube run scenarios/swingup_mpc.toml` prints the outcome (caught, time
/// to catch, max |theta|, max |V|) and the MPC's statistics (feedback / preparation / QP-solve
/// time distributions, iterations, fallbacks by reason), and writes the MCAP log (with the
/// same summary as its `run_summary` metadata) and the plot.
#[test]
fn qube_run_swingup_mpc_prints_the_mpc_summary_and_writes_log_and_plot() {
    let dir = std::env::temp_dir().join(format!("qube_run_swingup_mpc_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (log, fig) = (dir.join("swingup_mpc.mcap"), dir.join("swingup_mpc.png"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_qube"))
        .arg("run")
        .arg(root().join("scenarios/swingup_mpc.toml"))
        .arg("--out")
        .arg(&log)
        .arg("--plot")
        .arg(&fig)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for want in [
        "caught               true",
        "t_catch_s            ",
        "max_abs_theta_deg",
        "max_abs_v",
        "post_write_us",
        "  mpc-swingup",
        "    feedback_us        p50 ",
        "    preparation_us     p50 ",
        "    qp_solve_us        p50 ",
        "    qp_iterations      p50 ",
        "    track_theta_deg    p50 ",
        "    track_alpha_deg    p50 ",
        "fallbacks 0 (timeout 0  infeasible 0  numerical 0  nan 0  outside_catch_set 0)",
    ] {
        assert!(stdout.contains(want), "missing `{want}` in:\n{stdout}");
    }
    assert!(std::fs::metadata(&fig).unwrap().len() > 10_000, "plot");
    let data = qube_plant::log::read_log(&log).unwrap();
    let meta = &data.metadata[qube_runtime::runner::SUMMARY_METADATA];
    let v: serde_json::Value = serde_json::from_str(&meta["json"]).unwrap();
    assert_eq!(v["caught"], true);
    let c = &v["controllers"][0];
    assert_eq!(c["name"], "mpc-swingup");
    let solved = c["outcomes"]["solved"].as_u64().unwrap();
    // the swing-up MPC runs from the start (10 ms) to the catch: one solve per tick
    let t_catch = v["t_catch_s"].as_f64().unwrap();
    assert_eq!(solved, ((t_catch - 0.01) / 0.002).round() as u64);
    assert_eq!(c["qp_solve_us"]["count"].as_u64(), Some(solved));
    let solve = &c["qp_solve_us"];
    assert!(solve["p50"].as_f64().unwrap() <= solve["p99"].as_f64().unwrap());
    // the swing-up follows the FHOCP trajectory closely (nominal plant): a few degrees
    assert!(
        c["tracking_alpha_deg"]["max"].as_f64().unwrap() < 5.0,
        "{c}"
    );
    assert!(
        c["tracking_theta_deg"]["max"].as_f64().unwrap() < 6.0,
        "{c}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 17: `scenarios/recover_mpc.toml`. Swung up and balancing, the push at 5 s makes the
/// pendulum fall; the recovery re-plans online (inline driver: reproducible) and the plan,
/// tracked by the LTV-MPC, brings it back into the catch window within 3 s of the fall, the
/// arm within the trip and the input within the amplifier's bound; the re-plan is counted and
/// on the `/replan` channel.
#[test]
fn recover_mpc_recatches_after_the_push() {
    let sf = ScenarioFile::load(&root().join("scenarios/recover_mpc.toml")).unwrap();
    let log = std::env::temp_dir().join(format!("qube_recover_{}.mcap", std::process::id()));
    let r = run(&sf, Some(log.clone()));
    let s = &r.summary;
    let trs = &s.transitions;
    let fall = trs
        .iter()
        .find(|t| t.to == Mode::Fall.to_string())
        .expect("the push makes it fall");
    assert!(fall.t_s > 5.0 && fall.t_s < 5.5, "{trs:?}");
    let again = trs
        .iter()
        .find(|t| t.t_s > fall.t_s && t.to == Mode::Catch.to_string())
        .expect("caught again");
    let recatch = again.t_s - fall.t_s;
    assert!(recatch < 3.0, "re-caught {recatch} s after the fall");
    assert!(s.max_abs_theta_deg < 110.0, "{}", s.max_abs_theta_deg);
    assert!(s.max_abs_v <= 10.0 + 1e-9);
    assert!(s.final_alpha_err_deg.is_some_and(|e| e < 5.0), "{s:?}");
    assert!(s.replans >= 1, "{}", s.replans);
    assert_eq!(s.replans_discarded, 0);
    let events = qube_plant::log::read_topic(&log, qube_plant::log::topic::REPLAN).unwrap();
    assert_eq!(events.len() as u64, s.replans + s.replans_discarded);
    let e = &events[0];
    assert_eq!(e["reason"], "fall");
    assert_eq!(
        (e["verdict"].as_str(), e["status"].as_str()),
        (Some("applied"), Some("solved"))
    );
    assert!(e["iterations"].as_u64().unwrap() >= 1 && e["cost"].as_f64().unwrap() > 0.0);
    assert_eq!(
        e["k_start"].as_u64().unwrap() - e["k_request"].as_u64().unwrap(),
        15
    );
    // Reproducible: the same run twice is bit-identical.
    assert_eq!(run(&sf, None).summary.trace_hash, s.trace_hash);
    let _ = std::fs::remove_file(&log);
}

/// Issue 17: a flick that turns the pendulum over (`recover_mpc.toml` with 0.06 N m for 50 ms,
/// 3e-3 N m s: the pendulum spins past 20 rad/s). The stabiliser, predicting the arm would run
/// out of travel, gives it up at once (`stabiliser would run out of arm travel`, a fall); the
/// re-plans (the first from the push still acting, then again as the tracking error grows)
/// bring it back into the catch window within 3 s, the arm inside the trip; bit-identical
/// re-runs.
#[test]
fn a_spinning_pendulum_is_recaught_within_3_s() {
    let path = root().join("scenarios/recover_mpc.toml");
    let text = std::fs::read_to_string(&path)
        .unwrap()
        .replace("duration_s = 0.04", "duration_s = 0.05")
        .replace("torque_nm = 0.03", "torque_nm = 0.06");
    let sf = ScenarioFile::from_str(&text, &path).unwrap();
    let r = run(&sf, None);
    let s = &r.summary;
    let spin = r
        .engine
        .trace()
        .iter()
        .filter(|row| row.t > 5.0 && row.t < 5.5)
        .map(|row| row.x[3].abs())
        .fold(0.0, f64::max);
    assert!(spin > 20.0, "max |alpha_dot| {spin}");
    let trs = &s.transitions;
    let fall = trs
        .iter()
        .find(|t| t.to == Mode::Fall.to_string())
        .expect("given up");
    assert_eq!(
        fall.reason, "stabiliser would run out of arm travel",
        "{trs:?}"
    );
    let again = trs
        .iter()
        .find(|t| t.t_s > fall.t_s && t.to == Mode::Catch.to_string())
        .expect("caught again");
    assert!(again.t_s - fall.t_s < 3.0, "{trs:?}");
    assert!(s.faults.is_empty(), "{:?}", s.faults);
    assert!(s.max_abs_theta_deg < 110.0, "{}", s.max_abs_theta_deg);
    assert!(s.final_alpha_err_deg.is_some_and(|e| e < 5.0), "{s:?}");
    assert!(s.replans >= 2, "{} applied", s.replans);
    assert_eq!(run(&sf, None).summary.trace_hash, s.trace_hash);
}

/// Issue 17: tracking-error re-plans of the primary swing-up
/// (`scenarios/swingup_replan_mpc.toml`: the swing-up MPC of `swingup_mpc.toml` with
/// `[replan]`, a push mid-swing). The offline plan's tracking error passes the bound; the
/// re-planning recovery takes over with a plan from the estimate, and the pendulum is caught
/// without the MPC ever failing; the same stack without the push never re-plans; bit-identical
/// re-runs.
#[test]
fn the_primary_swing_up_replans_on_a_tracking_error_and_catches() {
    let path = root().join("scenarios/swingup_replan_mpc.toml");
    let sf = ScenarioFile::load(&path).unwrap();
    let log = std::env::temp_dir().join(format!("qube_swing_replan_{}.mcap", std::process::id()));
    let r = run(&sf, Some(log.clone()));
    let s = &r.summary;
    let trs = &s.transitions;
    assert!(
        trs.iter()
            .all(|t| !t.reason.starts_with("controller failed")),
        "{trs:?}"
    );
    let catch = trs
        .iter()
        .find(|t| t.to == Mode::Catch.to_string())
        .expect("caught");
    assert!(catch.t_s > 1.0 && catch.t_s < 3.0, "{trs:?}");
    assert!(s.faults.is_empty() && s.max_abs_theta_deg < 110.0, "{s:?}");
    assert!(s.final_alpha_err_deg.is_some_and(|e| e < 5.0), "{s:?}");
    assert_eq!((s.replans, s.replans_discarded), (1, 0));
    let events = qube_plant::log::read_topic(&log, qube_plant::log::topic::REPLAN).unwrap();
    assert_eq!(events.len(), 1);
    assert_eq!(
        (events[0]["reason"].as_str(), events[0]["verdict"].as_str()),
        (Some("tracking"), Some("applied"))
    );
    // requested during the push (1.0 to 1.04 s) or just after, before the catch
    let t_req = events[0]["k_request"].as_u64().unwrap() as f64 * 2e-3;
    assert!(t_req > 1.0 && t_req < catch.t_s, "{t_req}");
    assert_eq!(run(&sf, None).summary.trace_hash, s.trace_hash);
    // Without the push the offline plan is tracked within the bounds: no re-plan.
    let quiet = std::fs::read_to_string(&path)
        .unwrap()
        .replace("torque_nm = 0.03", "torque_nm = 0.0");
    let q = run(&ScenarioFile::from_str(&quiet, &path).unwrap(), None);
    assert_eq!((q.summary.replans, q.summary.replans_discarded), (0, 0));
    assert!(q.summary.final_alpha_err_deg.is_some_and(|e| e < 5.0));
    let _ = std::fs::remove_file(&log);
}

/// Bad `[replan]` keys are one-line errors naming the table and the key.
#[test]
fn replan_errors_name_the_key() {
    let path = root().join("scenarios/recover_mpc.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let cases = [
        (
            "latency_ticks = 15",
            "latency_ticks = 0",
            "[replan] key `latency_ticks`",
        ),
        (
            "budget_ms = 200.0",
            "budget_ms = -1.0",
            "[replan] key `budget_ms`",
        ),
        (
            "theta_max_deg = 75.0",
            "theta_max_deg = 170.0",
            "[replan] key `theta_max_deg`",
        ),
        (
            "latency_ticks = 15",
            "latency_ticks = 15\nbogus = 1",
            "bogus",
        ),
        (
            "latency_ticks = 15",
            "latency_ticks = 15\ndriver = \"fast\"",
            // the TOML layer names the line and the value, not the key
            "unknown variant `fast`",
        ),
        (
            "[replan]\n",
            "[replan]\nanchors = 1000\n",
            "[replan] key `anchors`",
        ),
        ("t_s = 5.0", "t_s = -1.0", "push"),
    ];
    one_line_errors(&path, &text, &cases);
}
