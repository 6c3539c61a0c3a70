//! Deadline misses explained (`qube_runtime::rt::miss`): a slow phase injected into a
//! real-time run makes its tick miss; the miss is charged to that phase in the MCAP log
//! (`/deadline_miss`) and the summary, and the loop responds as documented:
//!
//! * the balance controller's slow decide or prepare phase: fall back to the stabiliser on the
//!   next tick (`deadline miss in decide|prepare`), which keeps the pendulum up;
//! * the swing-up's slow decide phase outside the catch window: motor off (`fall`), then a new
//!   swing-up;
//! * a slow device read of 3 ms: hold (no transition, no fault);
//! * a stall of 15 ms (more than `watchdog_ticks` = 5 periods without a write): hold too; the
//!   ticks behind it run late (one burst of misses) until the loop is back on its grid.
//!
//! Each run is 0.3-0.4 s of wall time; the runs take turns (one real-time loop at a time).

use qube_plant::device::{DeviceError, QubeIo, RawSample, ReadFilter, ReadHook};
use qube_plant::log::read_topic;
use qube_plant::State;
use qube_runtime::control::{ControlInput, Controller, Outcome};
use qube_runtime::rt::Phase;
use qube_runtime::runner::{run_engine_on, RunOptions, RunResult};
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::Telemetry;
use qube_runtime::{Mode, Reason};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ONE_LOOP_AT_A_TIME: Mutex<()> = Mutex::new(());

fn spin(ms: f64) {
    let until = Instant::now() + Duration::from_secs_f64(ms * 1e-3);
    while Instant::now() < until {
        std::hint::spin_loop();
    }
}

/// A controller that is slow once: `ms` of compute in `update` (decide) or in `after_write`
/// (prepare) on tick `at`.
struct Slow {
    inner: Box<dyn Controller>,
    at: u64,
    ms: f64,
    phase: Phase,
    last_k: u64,
}

impl Controller for Slow {
    fn name(&self) -> &'static str {
        "slow"
    }
    fn engage(&mut self, x: &State, t: f64) {
        self.inner.engage(x, t)
    }
    fn update(&mut self, i: &ControlInput) -> Outcome {
        self.last_k = i.k;
        if i.k == self.at && self.phase == Phase::Decide {
            spin(self.ms);
        }
        self.inner.update(i)
    }
    fn after_write(&mut self) {
        if self.last_k == self.at && self.phase == Phase::Prepare {
            spin(self.ms);
        }
        self.inner.after_write()
    }
}

/// A device read `at` takes `ms` (a hook in front of the simulator).
struct SlowRead {
    n: u64,
    at: u64,
    ms: f64,
}

impl ReadHook for SlowRead {
    fn read<D: QubeIo>(&mut self, inner: &mut D) -> Result<RawSample, DeviceError> {
        if self.n == self.at {
            spin(self.ms);
        }
        self.n += 1;
        inner.read()
    }
}

const BALANCE: &str = r#"
duration_s = 0.3
clock = "realtime"
[plant.device]
kind = "sim"
x0 = [0.0, 3.1, 0.0, 0.0]
[controller.estimator]
kind = "fd"
[controller.stabiliser]
kind = "lqr"
[supervisor]
start = "balance"
settle_s = 0.02
"#;

const SWINGUP: &str = r#"
duration_s = 0.4
clock = "realtime"
[plant.device]
kind = "sim"
x0 = [0.0, 0.05, 0.0, 0.0]
[controller.estimator]
kind = "fd"
[controller.swingup]
kind = "energy"
[controller.stabiliser]
kind = "lqr"
"#;

fn log_path(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube-miss-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(format!("{name}.mcap"))
}

/// Run `text` in real time: `wrap` alters the controller stack, `slow_read` = (read index,
/// ms) slows the device.
fn run(
    name: &str,
    text: &str,
    wrap: impl FnOnce(&ScenarioFile, &mut qube_runtime::supervisor::Controllers),
    slow_read: Option<(u64, f64)>,
) -> (RunResult, Vec<serde_json::Value>) {
    let _one = ONE_LOOP_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sf = ScenarioFile::from_str(text, Path::new(&format!("{name}.toml"))).unwrap();
    let (mut ctl, _) = sf.build_controllers_for(true).unwrap();
    wrap(&sf, &mut ctl);
    let engine = sf
        .build_engine_from(ctl, Telemetry::disabled(), true)
        .unwrap();
    let (at, ms) = slow_read.unwrap_or((u64::MAX, 0.0));
    let mut dev = ReadFilter::new(sf.build_sim().unwrap(), SlowRead { n: 0, at, ms });
    let log = log_path(name);
    let opts = RunOptions {
        log: Some(log.clone()),
        realtime: true,
        ..Default::default()
    };
    let r = run_engine_on(
        &sf,
        &mut dev,
        engine,
        vec![],
        &opts,
        &AtomicBool::new(false),
    )
    .unwrap();
    let misses = read_topic(&log, qube_plant::log::topic::DEADLINE_MISS).unwrap();
    let _ = std::fs::remove_file(&log);
    (r, misses)
}

fn slow_balance(
    phase: Phase,
    at: u64,
) -> impl FnOnce(&ScenarioFile, &mut qube_runtime::supervisor::Controllers) {
    move |sf, ctl| {
        let (mut other, _) = sf.build_controllers_for(true).unwrap();
        ctl.balance = Some(Box::new(Slow {
            inner: other.stabiliser.take().unwrap(),
            at,
            ms: 3.0,
            phase,
            last_k: 0,
        }));
    }
}

/// The logged miss of tick `k`.
fn miss_at(misses: &[serde_json::Value], k: u64) -> &serde_json::Value {
    misses
        .iter()
        .find(|m| m["k"].as_u64() == Some(k))
        .unwrap_or_else(|| panic!("no miss logged at tick {k}: {misses:?}"))
}

fn reasons(r: &RunResult) -> Vec<(u64, Mode, Mode, Reason)> {
    r.engine
        .supervisor
        .transitions()
        .iter()
        .map(|t| (t.k, t.from, t.to, t.reason))
        .collect()
}

#[test]
fn slow_decide_of_the_balance_controller_falls_back_to_the_stabiliser() {
    let at = 60;
    let (r, misses) = run("decide", BALANCE, slow_balance(Phase::Decide, at), None);
    let m = miss_at(&misses, at);
    assert_eq!(m["phase"], "decide", "{m}");
    assert!(m["decide_us"].as_f64().unwrap() >= 3000.0, "{m}");
    assert!(m["late_us"].as_f64().unwrap() > 900.0, "{m}");
    assert!(r.summary.misses_by_phase.decide >= 1, "{:?}", r.summary);
    let tr = reasons(&r);
    let fb = tr
        .iter()
        .find(|t| matches!(t.3, Reason::DeadlineMiss(_)))
        .unwrap_or_else(|| panic!("no fallback: {tr:?}"));
    assert_eq!(
        *fb,
        (
            at + 1,
            Mode::Balance,
            Mode::Catch,
            Reason::DeadlineMiss(Phase::Decide)
        )
    );
    // The stabiliser keeps the pendulum up to the end.
    assert!(r.summary.faults.is_empty(), "{:?}", r.summary.faults);
    assert!(r.summary.final_alpha_err_deg.unwrap() < 10.0);
    let table = r.summary.table();
    assert!(table.contains("by phase"), "{table}");
    assert!(
        table.contains("decide 1") || r.summary.misses_by_phase.decide > 1,
        "{table}"
    );
}

#[test]
fn slow_prepare_of_the_balance_controller_falls_back_to_the_stabiliser() {
    let at = 60;
    let (r, misses) = run("prepare", BALANCE, slow_balance(Phase::Prepare, at), None);
    let m = miss_at(&misses, at);
    assert_eq!(m["phase"], "prepare", "{m}");
    assert!(m["prepare_us"].as_f64().unwrap() >= 3000.0, "{m}");
    assert!(r.summary.misses_by_phase.prepare >= 1);
    let tr = reasons(&r);
    assert!(
        tr.contains(&(
            at + 1,
            Mode::Balance,
            Mode::Catch,
            Reason::DeadlineMiss(Phase::Prepare)
        )),
        "{tr:?}"
    );
    assert!(r.summary.faults.is_empty());
    let w = r.summary.worst_miss.as_ref().unwrap();
    assert!(w.late_us > 900.0, "{w:?}");
}

#[test]
fn slow_decide_of_the_swing_up_outside_the_catch_window_stops_the_motor_and_retries() {
    let at = 50;
    let wrap = move |_: &ScenarioFile, ctl: &mut qube_runtime::supervisor::Controllers| {
        let inner = ctl.swingup.take().unwrap();
        ctl.swingup = Some(Box::new(Slow {
            inner,
            at,
            ms: 3.0,
            phase: Phase::Decide,
            last_k: 0,
        }));
    };
    let (r, misses) = run("swingup", SWINGUP, wrap, None);
    assert_eq!(miss_at(&misses, at)["phase"], "decide");
    let tr = reasons(&r);
    let i = tr
        .iter()
        .position(|t| t.3 == Reason::DeadlineMiss(Phase::Decide))
        .unwrap_or_else(|| panic!("no fallback: {tr:?}"));
    assert_eq!(tr[i].0, at + 1);
    assert_eq!((tr[i].1, tr[i].2), (Mode::SwingUp, Mode::Fall));
    // The motor is off while the fall hold lasts, then the swing-up starts again.
    assert_eq!((tr[i + 1].2, tr[i + 1].3), (Mode::SwingUp, Reason::Retry));
    let trace = r.engine.trace();
    let hold = &trace[(at + 2) as usize..(at + 40) as usize];
    assert!(hold
        .iter()
        .all(|row| row.v_applied == 0.0 && row.mode == Mode::Fall));
}

#[test]
fn a_slow_read_holds() {
    let at = 60;
    let (r, misses) = run("read", BALANCE, |_, _| {}, Some((at, 3.0)));
    let m = miss_at(&misses, at);
    assert_eq!(m["phase"], "read", "{m}");
    assert!(r.summary.misses_by_phase.read >= 1);
    let tr = reasons(&r);
    assert!(
        tr.iter().all(|t| !matches!(t.3, Reason::DeadlineMiss(_))),
        "{tr:?}"
    );
    assert_eq!(r.engine.trace()[at as usize + 1].mode, Mode::Balance);
    assert!(r.summary.faults.is_empty(), "{:?}", r.summary.faults);
}

#[test]
fn a_stall_longer_than_the_watchdog_period_holds_too() {
    let at = 60;
    let (r, misses) = run("stall", BALANCE, |_, _| {}, Some((at, 15.0)));
    assert_eq!(miss_at(&misses, at)["phase"], "read");
    // The ticks behind the stall run late too (the loop catches up with its grid): one burst,
    // the catch-up ticks charged to their late wake-up.
    assert!(r.summary.deadline_misses >= 2, "{:?}", r.summary);
    assert!(r.summary.miss_bursts >= 1);
    assert_eq!(miss_at(&misses, at + 1)["phase"], "wake");
    // 15 ms without a write (7 periods, more than watchdog_ticks = 5): the loop holds, the
    // stabiliser keeps the pendulum up (on hardware the driver's own watchdog would have
    // stopped the motor during the stall).
    assert!(r.summary.faults.is_empty(), "{:?}", r.summary.faults);
    let tr = reasons(&r);
    assert!(
        tr.iter().all(|t| !matches!(t.3, Reason::DeadlineMiss(_))),
        "{tr:?}"
    );
    assert!(r.summary.final_alpha_err_deg.unwrap() < 10.0);
}
