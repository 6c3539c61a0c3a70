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
        ("horizon = 50", "horizon = 0", "settings.horizon"),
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
    for (from, to, want) in cases {
        assert!(text.contains(from), "{from}");
        let bad = text.replacen(from, to, 1);
        let e = ScenarioFile::from_str(&bad, &path)
            .err()
            .unwrap_or_else(|| panic!("{to}: accepted"));
        let msg = e.to_string();
        assert!(msg.contains(want), "{to}: {msg}");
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
