//! Issue 6, fallback in closed loop: a QP solver timeout and a NaN measurement injected
//! mid-run into the MPC scenarios. The supervisor falls back on the very tick of the fault
//! (the log shows the fallback reason at that tick), the input stays finite and within
//! |V| <= 10 V, and either the stabiliser keeps the pendulum up (timeout while balancing), or
//! the motor stops safely (a NaN measurement latches the safety layer's non-finite fault; a
//! swing-up that fails outside the catch set gets 0 V and swings up again).
//!
//! The timeout is a real MPC timeout: [`TimeoutSolver`] makes one QP solve report the solver's
//! time limit, so the MPC's own path (typed `Timeout`, failed-tick QP artefact in the MCAP log)
//! is exercised in simulated time. The NaN is the campaign's [`NanMeasurement`] hook.

use qube_campaign::fault::{NanMeasurement, TimeoutSolver};
use qube_runtime::control::mpc::read_artefacts_from_mcap;
use qube_runtime::rt::TraceRow;
use qube_runtime::runner::{run_engine_on, RunOptions, RunResult, SUMMARY_METADATA};
use qube_runtime::scenario::{ScenarioFile, SwingUpSpec};
use qube_runtime::scenario_mpc::{build_balance_with_solver, build_with_solver};
use qube_runtime::telemetry::Telemetry;
use qube_runtime::types::{alpha_up, Mode};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

fn scenario(name: &str) -> ScenarioFile {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("scenarios/{name}.toml"));
    ScenarioFile::load(&p).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube_mpc_fallback_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// Which injection.
enum Inject {
    /// QP solves `[n, n + 5)` of the MPC in the given slot report a timeout.
    Timeout { slot: Slot, n: u64 },
    /// The pendulum angle reads NaN on tick `k`.
    Nan { k: u64 },
}

#[derive(Clone, Copy)]
enum Slot {
    SwingUp,
    Balance,
}

/// Run `sf` with the injection; returns the run and how often the injection fired.
fn run(sf: &ScenarioFile, inject: Inject, log: Option<PathBuf>) -> (RunResult, u64) {
    let fired = Arc::new(AtomicU64::new(0));
    let (mut ctl, mut arts) = sf.build_controllers_for(false).unwrap();
    let mut nan = None;
    match inject {
        Inject::Timeout { slot, n } => {
            let f = fired.clone();
            let solver =
                move |h| TimeoutSolver::new(qube_mpc::ltv::NativeWithRescue::new(h), n, n + 5, f);
            let c = &sf.scenario.controller;
            let (c, rx) = match slot {
                Slot::Balance => build_balance_with_solver(
                    c.balance.as_ref().unwrap(),
                    &sf.design,
                    false,
                    solver,
                ),
                Slot::SwingUp => {
                    let Some(SwingUpSpec::Mpc(spec)) = &c.swingup else {
                        panic!("an MPC swing-up")
                    };
                    build_with_solver(
                        spec,
                        &sf.design,
                        false,
                        |p| sf.resolve(p),
                        "mpc-swingup",
                        solver,
                    )
                }
            }
            .unwrap();
            match slot {
                Slot::Balance => ctl.balance = Some(c),
                Slot::SwingUp => ctl.swingup = Some(c),
            }
            arts.push(rx);
        }
        Inject::Nan { k } => nan = Some(k),
    }
    let mut engine = sf
        .build_engine_from(ctl, Telemetry::disabled(), false)
        .unwrap();
    if let Some(k) = nan {
        engine.measurement_hook = Some(Box::new(NanMeasurement {
            k0: k,
            k1: k + 1,
            fired: fired.clone(),
        }));
    }
    let mut dev = sf.build_sim().unwrap();
    let opts = RunOptions {
        log,
        ..Default::default()
    };
    let r = run_engine_on(sf, &mut dev, engine, arts, &opts, &AtomicBool::new(false)).unwrap();
    (r, fired.load(Ordering::Relaxed))
}

/// The tick of the first transition whose reason contains `what`.
fn fallback_tick(r: &RunResult, what: &str) -> (u64, Mode, Mode) {
    let t = r
        .engine
        .supervisor
        .transitions()
        .iter()
        .find(|t| t.reason.to_string().contains(what))
        .unwrap_or_else(|| panic!("no `{what}` transition: {:?}", r.summary.transitions));
    (t.k, t.from, t.to)
}

fn tick_of(r: &RunResult, what: Mode) -> u64 {
    r.engine
        .supervisor
        .transitions()
        .iter()
        .find(|t| t.to == what)
        .unwrap_or_else(|| panic!("never {what}: {:?}", r.summary.transitions))
        .k
}

/// Every applied input finite and within 10 V.
fn inputs_bounded(tr: &[TraceRow]) {
    for row in tr {
        assert!(
            row.v_applied.is_finite() && row.v_applied.abs() <= 10.0,
            "t {}: v {}",
            row.t,
            row.v_applied
        );
    }
}

/// Balance MPC (mpc_balance.toml): QP solve 1000 after the MPC engaged (~2 s into the
/// balance, on the pi/6 arm step) times out. On that tick the supervisor hands over to the
/// LQR (the trace row of that tick is already `Catch`, its input the LQR's), the failed QP is
/// in the log, the LQR keeps the pendulum up to the end, and the run summary (table and MCAP
/// `run_summary`) counts the timeout.
#[test]
fn balance_timeout_falls_back_to_the_lqr_on_the_same_tick_and_stays_up() {
    let sf = scenario("mpc_balance");
    let log = tmp("balance_timeout.mcap");
    let n = 1000;
    let (r, fired) = run(
        &sf,
        Inject::Timeout {
            slot: Slot::Balance,
            n,
        },
        Some(log.clone()),
    );
    // a failed balance controller is not re-engaged: one of the five solves ran
    assert_eq!(fired, 1);
    let k_bal = tick_of(&r, Mode::Balance);
    let (k, from, to) = fallback_tick(&r, "mpc: QP timeout");
    assert_eq!((from, to), (Mode::Balance, Mode::Catch));
    assert_eq!(k, k_bal + n, "one solve per tick from the engage tick");
    let tr = r.engine.trace();
    assert_eq!(tr[k as usize].mode, Mode::Catch, "fallback on the tick");
    assert_eq!(tr[k as usize - 1].mode, Mode::Balance);
    inputs_bounded(tr);
    assert!(r.summary.faults.is_empty(), "{:?}", r.summary.faults);
    assert!(!r
        .summary
        .transitions
        .iter()
        .any(|t| t.to == Mode::Fall.to_string()));
    let worst = tr[k as usize..]
        .iter()
        .map(|x| alpha_up(x.x[1]).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 10f64.to_radians(),
        "alpha {} deg",
        worst.to_degrees()
    );
    assert!(tr.last().unwrap().mode.is_upright());

    // statistics: the summary counts the timeout on the balance MPC
    let mpc = r
        .summary
        .controllers
        .iter()
        .find(|c| c.name == "mpc-balance")
        .expect("MPC statistics in the summary");
    let o = mpc.outcomes.unwrap();
    assert_eq!((o.timeout, o.fallbacks()), (1, 1));
    assert_eq!(o.solved, n);
    assert_eq!(mpc.feedback_us.count, n + 1);
    assert_eq!(mpc.preparation_us.unwrap().count, n + 1);
    assert!(r.summary.table().contains("timeout 1"));

    // the log: the failed QP as an attachment, the summary as metadata
    let bytes = std::fs::read(&log).unwrap();
    let arts = read_artefacts_from_mcap(&bytes).unwrap();
    assert_eq!(arts.len(), 1, "one failed tick, one artefact");
    assert_eq!(arts[0].0, format!("mpc-qp-artefact-{k}.json"));
    let data = qube_plant::log::read_log(&log).unwrap();
    let meta = data
        .metadata
        .get(SUMMARY_METADATA)
        .expect("run_summary metadata record");
    let v: serde_json::Value = serde_json::from_str(&meta["json"]).unwrap();
    assert_eq!(v["controllers"][0]["name"], "mpc-balance");
    assert_eq!(v["controllers"][0]["outcomes"]["timeout"], 1);
    assert_eq!(meta["caught"], "true");
    // the per-tick solver channel: one message per MPC tick, the timeout on its tick
    let solver = qube_plant::log::read_topic(&log, "/solver").unwrap();
    assert_eq!(solver.len() as u64, n + 1);
    let at = |kk: u64| {
        solver
            .iter()
            .find(|m| m["k"].as_u64() == Some(kk))
            .unwrap_or_else(|| panic!("no /solver message at tick {kk}"))
    };
    assert_eq!(at(k)["outcome"], "timeout");
    assert_eq!(at(k)["controller"], "mpc-balance");
    assert_eq!(at(k - 1)["outcome"], "solved");
    assert!(at(k - 1)["iterations"].as_u64().unwrap() >= 1);
    assert!(at(k - 1)["solve_us"].as_f64().unwrap() > 0.0);
    let _ = std::fs::remove_file(&log);
}

/// Balance MPC, a NaN pendulum sample on tick 1500: the measurement validation rejects it and
/// the estimator predicts through it on the model (a ride-through, issue 14), so the MPC never
/// sees a NaN estimate, keeps balancing, and no fault latches. No non-finite or out-of-range
/// input is ever applied.
#[test]
fn balance_nan_sample_is_ridden_through_and_the_mpc_keeps_balancing() {
    let sf = scenario("mpc_balance");
    let k = 1500;
    let (r, fired) = run(&sf, Inject::Nan { k }, None);
    assert_eq!(fired, 1);
    assert!(tick_of(&r, Mode::Balance) < k, "the MPC was balancing");
    assert!(r.engine.faults().is_empty(), "{:?}", r.engine.faults());
    assert!(
        !r.engine
            .supervisor
            .transitions()
            .iter()
            .any(|t| t.k >= k && t.from == Mode::Balance),
        "the MPC kept balancing: {:?}",
        r.summary.transitions
    );
    let tr = r.engine.trace();
    inputs_bounded(tr);
    assert!(tr
        .iter()
        .skip(10)
        .all(|x| alpha_up(x.x[1]).abs() < 10f64.to_radians()));
    let o = r.summary.controllers[0].outcomes.unwrap();
    assert_eq!((r.summary.controllers[0].name, o.nan), ("mpc-balance", 0));
}

/// Swing-up MPC (swingup_mpc.toml): QP solve 500 (1 s into the swing-up, pendulum far from
/// upright) times out. The stabiliser cannot catch there, so the supervisor applies the safe
/// input on that tick (0 V, `Fall` with the timeout as its reason), swings up again after the
/// hold, and the run stays within |V| <= 10 V, |theta| <= 120 deg, without faults.
#[test]
fn swingup_timeout_outside_the_catch_set_gets_the_safe_input() {
    let sf = scenario("swingup_mpc");
    let n = 500;
    let (r, fired) = run(
        &sf,
        Inject::Timeout {
            slot: Slot::SwingUp,
            n,
        },
        None,
    );
    assert!(fired >= 1);
    let k_start = tick_of(&r, Mode::SwingUp);
    let (k, from, to) = fallback_tick(&r, "mpc: QP timeout");
    assert_eq!((from, to), (Mode::SwingUp, Mode::Fall));
    assert_eq!(k, k_start + n);
    let tr = r.engine.trace();
    let row = tr[k as usize];
    assert_eq!((row.mode, row.v_applied), (Mode::Fall, 0.0));
    assert!(
        alpha_up(row.x[1]).abs() > 10f64.to_radians(),
        "outside the catch window"
    );
    inputs_bounded(tr);
    assert!(r.summary.faults.is_empty(), "{:?}", r.summary.faults);
    assert!(r.summary.max_abs_theta_deg <= 120.0);
    // the swing-up resumes after the hold
    assert!(r
        .engine
        .supervisor
        .transitions()
        .iter()
        .any(|t| t.k > k && t.to == Mode::SwingUp));
}

/// Swing-up MPC, a NaN sample mid-swing: ridden through on the model, no fault, and the
/// swing-up goes on to the catch and the balance.
#[test]
fn swingup_nan_sample_is_ridden_through_and_the_pendulum_is_caught() {
    let sf = scenario("swingup_mpc");
    let k = 600;
    let (r, fired) = run(&sf, Inject::Nan { k }, None);
    assert_eq!(fired, 1);
    assert!(r.engine.faults().is_empty(), "{:?}", r.engine.faults());
    assert!(tick_of(&r, Mode::Balance) > k, "caught after the NaN");
    inputs_bounded(r.engine.trace());
}
