//! Executing runs: build run `i`'s device (simulator + fault wrappers) and engine, run it in
//! simulated time, and reduce it to a [`RunOutcome`]. Runs execute in parallel on the current
//! rayon pool; results are collected by index, so they do not depend on the thread count.

use crate::fault::{
    FaultyDevice, FireCount, NanMeasurement, SensorFaults, TimeoutInjector, VoltagePulse,
};
use crate::spec::{Campaign, CampaignError, FaultKind, FaultPlan, RunPlan};
use qube_plant::sim::{SimDevice, Simulator};
use qube_runtime::control::Controller;
use qube_runtime::rt::{self, Clock, Engine};
use qube_runtime::runner::{summarise, RunResult};
use qube_runtime::safety::Safety;
use qube_runtime::scenario::{DeviceSpec, ScenarioError, ScenarioFile};
use qube_runtime::supervisor::{Controllers, Supervisor};
use qube_runtime::telemetry::Logger;
use qube_runtime::types::{Mode, Reason};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// Tolerance of the theta constraint check: the trip acts on the measured (quantised, noisy)
/// angle, so the true angle may exceed the trip angle by up to about a count before the trip
/// fires. Two encoder counts \[rad\].
pub const THETA_TOL_RAD: f64 = 2.0 * std::f64::consts::TAU / 2048.0;

/// One injected fault and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InjectedFault {
    /// Which fault.
    pub kind: FaultKind,
    /// Start \[s\].
    pub t_s: f64,
    /// How long it lasted \[ticks\].
    pub ticks: u64,
    /// Ticks on which it actually altered the run (0: e.g. the target controller was not
    /// active then, or the run had already stopped).
    pub fired_ticks: u64,
    /// The first response after the injection (`ridden_through`: the validation rejected the
    /// samples and the estimators predicted through them without a latch; `latched:<fault>`,
    /// `fallback:<reason>`, `fell`, or `none`), then the run's final state.
    pub handled: String,
}

/// A run reduced to the numbers the campaign aggregates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunOutcome {
    /// Index of the run in the campaign (its draws are keyed by `(seed, index)`).
    pub index: u64,
    /// Caught, balancing at the end, no fault latched, no constraint violation.
    pub success: bool,
    /// No constraint violation, and the run ends in a safe state: balancing, motor stopped
    /// by a latched fault, or idle (motor at 0 V, e.g. a balance-only stack after a fall).
    pub safe: bool,
    /// The stabiliser took over from the swing-up (or engaged, for a balance start).
    pub caught: bool,
    /// Time of the catch \[s\] (`None`: not caught).
    pub t_catch_s: Option<f64>,
    /// `balanced`, `fault_latched`, or the final mode.
    pub final_state: String,
    /// The fault the runtime latched (`None`: none).
    pub latched_fault: Option<String>,
    /// Max |theta| of the true plant over the whole run (including coasting after a trip).
    pub max_abs_theta_deg: f64,
    /// Max |theta| of the true plant while no fault was latched.
    pub max_abs_theta_deg_before_trip: f64,
    /// Max |V| written to the motor.
    pub max_abs_v: f64,
    /// Ticks violating |V| <= vsat, or |theta| <= trip (+ [`THETA_TOL_RAD`]) without the trip.
    pub violation_ticks: u64,
    /// Worst excess of |theta| over the trip angle without the trip \[deg\] (0 if none).
    pub worst_theta_excess_deg: f64,
    /// Worst excess of |V| over vsat \[V\] (0 if none).
    pub worst_v_excess: f64,
    /// Transitions to `fall`.
    pub falls: u32,
    /// From the first fall to the next hand-over to the stabiliser \[s\] (None: no fall, or
    /// not caught again).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recatch_s: Option<f64>,
    /// The faults injected into the run, with their effect.
    pub faults: Vec<InjectedFault>,
    /// Supervisor fallbacks by reason.
    pub fallbacks: BTreeMap<String, u32>,
    /// Per-tick compute time (wall clock; the only non-deterministic fields) \[us\].
    pub tick_us_p99: f64,
    /// Largest per-tick compute time \[us\] (wall clock; not deterministic).
    pub tick_us_max: f64,
    /// FNV-1a over every trace row's bits: equal hashes = bit-identical runs.
    pub trace_hash: u64,
}

impl RunOutcome {
    /// Equal up to the wall-clock timing fields.
    pub fn same_run(&self, o: &RunOutcome) -> bool {
        let mut a = self.clone();
        let mut b = o.clone();
        a.tick_us_p99 = 0.0;
        a.tick_us_max = 0.0;
        b.tick_us_p99 = 0.0;
        b.tick_us_max = 0.0;
        a == b
    }
}

/// An executed run: its outcome and the runtime's own result (summary, engine, log stats).
pub struct Executed {
    /// What was drawn for the run.
    pub plan: RunPlan,
    /// The run's scenario (the base with the draws applied).
    pub scenario: ScenarioFile,
    /// What the campaign aggregates.
    pub outcome: RunOutcome,
    /// The runtime's own result.
    pub result: RunResult,
}

fn counter() -> FireCount {
    Arc::new(AtomicU64::new(0))
}

/// Alters the controller stack a run's scenario builds (e.g. puts one's own controller into
/// the swing-up slot) before the faults are wired around it and the supervisor takes it:
/// campaigns of a controller that is not in a scenario file ([`execute_with`]).
pub type StackHook<'a> =
    dyn Fn(&ScenarioFile, &mut Controllers) -> Result<(), HookError> + Sync + 'a;

/// The error a [`StackHook`] returns: the caller's own error type, boxed (its text ends the
/// run's error line).
pub type HookError = Box<dyn std::error::Error + Send + Sync>;

/// Run `plan` of `c` in simulated time, with an MCAP log at `log` if given.
pub fn execute(
    c: &Campaign,
    plan: &RunPlan,
    log: Option<&Path>,
    stop: &AtomicBool,
) -> Result<Executed, CampaignError> {
    execute_with(c, plan, log, stop, None)
}

/// [`execute`] with the controller stack altered by `stack` (see [`StackHook`]).
pub fn execute_with(
    c: &Campaign,
    plan: &RunPlan,
    log: Option<&Path>,
    stop: &AtomicBool,
    stack: Option<&StackHook<'_>>,
) -> Result<Executed, CampaignError> {
    let r = simulate(c, plan, log, stop, stack)?;
    let summary = summarise(
        &r.scenario.name(),
        &r.engine,
        &r.report,
        Clock::Simulated,
        log.map(|p| p.display().to_string()),
    );
    Ok(Executed {
        plan: plan.clone(),
        scenario: r.scenario,
        outcome: r.outcome,
        result: RunResult {
            summary,
            engine: r.engine,
            report: r.report,
            log_stats: r.log_stats,
        },
    })
}

/// A simulated run before its summary (which only [`execute_with`]'s callers need: the
/// campaign itself keeps the outcome alone).
struct Simulated {
    scenario: ScenarioFile,
    engine: Engine,
    report: rt::LoopReport,
    log_stats: Option<qube_runtime::telemetry::LogStats>,
    outcome: RunOutcome,
}

fn simulate(
    c: &Campaign,
    plan: &RunPlan,
    log: Option<&Path>,
    stop: &AtomicBool,
    stack: Option<&StackHook<'_>>,
) -> Result<Simulated, CampaignError> {
    let sf = c.scenario_for(plan, log.is_some());
    let file = sf.path.display().to_string();
    let bad = |message: String| {
        CampaignError::Scenario(ScenarioError::Invalid {
            file: file.clone(),
            message,
        })
    };
    let DeviceSpec::Sim(cfg) = &sf.scenario.plant.device;
    let sim = Simulator::new(&sf.sim_params(), cfg)
        .map_err(|e| bad(format!("run {}: [plant.device] {e}", plan.index)))?;
    let mut sim_dev = SimDevice::new(sim);
    let fired: Vec<FireCount> = plan.faults.iter().map(|_| counter()).collect();
    let ts = sf.design.Ts;
    let mut dev_faults: Vec<(&FaultPlan, FireCount)> = Vec::new();
    let mut nan = None;
    let mut timeout = None;
    for (f, n) in plan.faults.iter().zip(&fired) {
        match f.kind {
            FaultKind::Voltage => {
                sim_dev
                    .simulator_mut()
                    .set_disturbance(Box::new(VoltagePulse::new(
                        f.k0 as f64 * ts,
                        (f.k0 + f.ticks) as f64 * ts,
                        f.volts,
                        n.clone(),
                    )))
            }
            FaultKind::Dropout | FaultKind::StuckEncoder => dev_faults.push((f, n.clone())),
            FaultKind::Nan => nan = Some((f, n.clone())),
            FaultKind::SolverTimeout => timeout = Some((f, n.clone())),
        }
    }
    let mut faults = SensorFaults::new();
    for (f, n) in dev_faults {
        faults = match f.kind {
            FaultKind::Dropout => faults.with_dropout(f.k0, f.ticks, n),
            _ => faults.with_stuck(f.k0, f.ticks, f.which, n),
        };
    }
    let mut dev = FaultyDevice::new(sim_dev, faults);
    // Telemetry: none on the campaign's hot path; a log for artefacts and replays.
    let (telemetry, logger) = Logger::optional(
        log,
        true,
        |p| Logger::start(p, 8192, sf.metadata()),
        |p, e| CampaignError::Io {
            file: p.display().to_string(),
            message: e.to_string(),
        },
    )?;
    // The engine, as `ScenarioFile::build_engine` builds it, with the timeout wrapper.
    let (est, bal) = sf.build_estimators().map_err(|e| bad(e.to_string()))?;
    let mut ctl = sf.build_controllers().map_err(|e| bad(e.to_string()))?;
    if let Some(hook) = stack {
        hook(&sf, &mut ctl).map_err(|e| bad(format!("run {}: {e}", plan.index)))?;
    }
    if let Some((f, n)) = timeout {
        let wrap = |inner: Box<dyn Controller>, fail: bool| -> Box<dyn Controller> {
            Box::new(TimeoutInjector {
                inner,
                k0: f.k0,
                k1: f.k0 + f.ticks,
                fail,
                fired: n.clone(),
            })
        };
        match f.which {
            0 => ctl.swingup = ctl.swingup.take().map(|c| wrap(c, false)),
            1 => ctl.balance = ctl.balance.take().map(|c| wrap(c, false)),
            _ => ctl.stabiliser = ctl.stabiliser.take().map(|c| wrap(c, true)),
        }
    }
    let sup = Supervisor::new(sf.scenario.supervisor, ctl, false)
        .map_err(|e| bad(format!("[supervisor] {e}")))?;
    let n_ticks = c.n_ticks();
    let mut engine = Engine::builder()
        .sample_time(ts)
        .sign_map(cfg.sign_map)
        .estimator(est)
        .balance_estimator(bal)
        .supervisor(sup)
        .safety(Safety::new(sf.safety(), ts))
        .validator(sf.build_validator().map_err(|e| bad(e.to_string()))?)
        .reference(sf.scenario.reference)
        .reference_sines(sf.scenario.reference_sines.clone())
        .disturbances(sf.scenario.disturbance.clone())
        .telemetry(telemetry)
        .capacity_ticks(n_ticks as usize + 1)
        .build()
        .map_err(|e| bad(e.to_string()))?;
    // Without a log nothing reads the per-phase times: only each tick's total is measured.
    engine.phase_timing = log.is_some();
    if let Some((f, n)) = nan {
        engine.measurement_hook = Some(Box::new(NanMeasurement {
            k0: f.k0,
            k1: f.k0 + f.ticks,
            fired: n,
        }));
    }
    let report = rt::run(&mut dev, &mut engine, n_ticks, Clock::Simulated, stop)
        .map_err(|e| bad(format!("run {}: device: {e}", plan.index)))?;
    engine.telemetry.close(engine.last_t());
    let log_stats = match logger {
        Some(l) => {
            let path = l.path().display().to_string();
            Some(l.finish().map_err(|e| CampaignError::Io {
                file: path,
                message: e.to_string(),
            })?)
        }
        None => None,
    };
    let fired: Vec<u64> = fired.iter().map(|f| f.load(Ordering::Relaxed)).collect();
    let outcome = outcome(
        plan,
        &sf,
        &engine,
        &fired,
        qube_runtime::runner::t_catch(&engine),
    );
    Ok(Simulated {
        scenario: sf,
        engine,
        report,
        log_stats,
        outcome,
    })
}

fn outcome(
    plan: &RunPlan,
    sf: &ScenarioFile,
    engine: &Engine,
    fired: &[u64],
    t_catch: Option<f64>,
) -> RunOutcome {
    let safety = sf.safety();
    let trip = safety.theta_trip_deg.to_radians();
    let vsat = safety.vsat;
    let tr = engine.trace();
    let (mut max_th, mut max_th_ok, mut max_v) = (0.0f64, 0.0f64, 0.0f64);
    let (mut viol, mut w_th, mut w_v) = (0u64, 0.0f64, 0.0f64);
    for r in tr {
        let th = r.x[0].abs();
        let v = r.v_applied.abs();
        max_th = max_th.max(th);
        max_v = max_v.max(v);
        let tripped = r.mode == Mode::Fault;
        if !tripped {
            max_th_ok = max_th_ok.max(th);
        }
        let th_bad = !tripped && th > trip + THETA_TOL_RAD;
        let v_bad = v > vsat + 1e-9;
        if th_bad || v_bad {
            viol += 1;
        }
        if th_bad {
            w_th = w_th.max((th - trip).to_degrees());
        }
        if v_bad {
            w_v = w_v.max(v - vsat);
        }
    }
    let sup = &engine.supervisor;
    let trs = sup.transitions();
    let mut fallbacks = BTreeMap::new();
    let mut falls = 0;
    for t in trs {
        match t.reason {
            Reason::OverBudget | Reason::ControllerFailed(_) | Reason::Finished => {
                *fallbacks.entry(t.reason.to_string()).or_insert(0u32) += 1
            }
            r if r.is_fall() => falls += 1,
            _ => {}
        }
    }
    let recatch_s = trs.iter().position(|t| t.reason.is_fall()).and_then(|i| {
        let t_fell = trs[i].t;
        trs[i..]
            .iter()
            .find(|t| t.to == Mode::Catch)
            .map(|t| t.t - t_fell)
    });
    let latched = engine.safety.fault();
    let last_mode = tr.last().map_or(Mode::Idle, |r| r.mode);
    let final_state = if latched.is_some() {
        "fault_latched".to_string()
    } else if last_mode.is_upright() {
        "balanced".to_string()
    } else {
        last_mode.as_str().to_string()
    };
    let ts = engine.ts;
    let faults = plan
        .faults
        .iter()
        .zip(fired)
        .map(|(f, &n)| {
            let t0 = f.k0 as f64 * ts - 1e-12;
            let fault_t = engine
                .faults()
                .iter()
                .find(|(t, _)| *t >= t0)
                .map(|(t, x)| (*t, format!("latched:{x}")));
            let tr_t = trs
                .iter()
                .find(|t| {
                    t.t >= t0
                        && (t.reason.is_fall()
                            || matches!(t.reason, Reason::OverBudget | Reason::ControllerFailed(_)))
                })
                .map(|t| {
                    (
                        t.t,
                        if t.reason.is_fall() {
                            "fell".to_string()
                        } else {
                            format!("fallback:{}", t.reason)
                        },
                    )
                });
            // A run of rejected samples from the fault's start to the end of its window
            // (plus the ride-through) that did not latch: the estimators predicted through it.
            let k_end = f.k0 + f.ticks + engine.validator.ride_through_ticks() as u64;
            let ride_t = engine
                .rejection_episodes()
                .iter()
                .find(|e| e.k >= f.k0 && e.k <= k_end)
                .filter(|e| !e.latched)
                .map(|e| (e.t, "ridden_through".to_string()));
            let first = [fault_t, tr_t, ride_t]
                .into_iter()
                .flatten()
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map_or_else(|| "none".to_string(), |a| a.1);
            InjectedFault {
                kind: f.kind,
                t_s: f.k0 as f64 * ts,
                ticks: f.ticks,
                fired_ticks: n,
                handled: format!("{first} -> {final_state}"),
            }
        })
        .collect();
    let mut tick_us: Vec<f64> = engine.tick_ns().iter().map(|&n| n as f64 * 1e-3).collect();
    let (p99, tmax) = if tick_us.is_empty() {
        (0.0, 0.0)
    } else {
        let r = ((0.99 * tick_us.len() as f64).ceil() as usize).clamp(1, tick_us.len()) - 1;
        let (_, p, _) = tick_us.select_nth_unstable_by(r, |a, b| a.total_cmp(b));
        let p = *p;
        (p, tick_us.iter().copied().fold(0.0, f64::max))
    };
    let caught = t_catch.is_some();
    let balanced = final_state == "balanced";
    RunOutcome {
        index: plan.index,
        success: caught && balanced && viol == 0,
        safe: viol == 0 && (balanced || latched.is_some() || last_mode == Mode::Idle),
        caught,
        t_catch_s: t_catch,
        final_state,
        latched_fault: latched.map(|f| f.to_string()),
        max_abs_theta_deg: max_th.to_degrees(),
        max_abs_theta_deg_before_trip: max_th_ok.to_degrees(),
        max_abs_v: max_v,
        violation_ticks: viol,
        worst_theta_excess_deg: w_th,
        worst_v_excess: w_v,
        falls,
        recatch_s,
        faults,
        fallbacks,
        tick_us_p99: p99,
        tick_us_max: tmax,
        trace_hash: qube_runtime::runner::trace_hash(engine),
    }
}

/// The indices of shard `i` of `n` (contiguous, balanced) out of `runs`.
pub fn shard_range(runs: u64, shard: Option<(u64, u64)>) -> std::ops::Range<u64> {
    match shard {
        None => 0..runs,
        Some((i, n)) => (i * runs / n)..((i + 1) * runs / n),
    }
}

/// Run the indices `range` of `c` in parallel on the current rayon pool (no logs), calling
/// `progress(success)` after each run. Outcomes come back in index order.
pub fn run_range(
    c: &Campaign,
    range: std::ops::Range<u64>,
    stop: &AtomicBool,
    progress: &(dyn Fn(bool) + Sync),
) -> Result<Vec<RunOutcome>, CampaignError> {
    run_range_with(c, range, stop, progress, None)
}

/// [`run_range`] with every run's controller stack altered by `stack` (see [`StackHook`]).
pub fn run_range_with(
    c: &Campaign,
    range: std::ops::Range<u64>,
    stop: &AtomicBool,
    progress: &(dyn Fn(bool) + Sync),
    stack: Option<&StackHook<'_>>,
) -> Result<Vec<RunOutcome>, CampaignError> {
    range
        .into_par_iter()
        .map(|i| {
            let plan = c.plan(i);
            let o = simulate(c, &plan, None, stop, stack)?.outcome;
            progress(o.success);
            Ok(o)
        })
        .collect()
}
