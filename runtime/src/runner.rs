//! Run a scenario end to end: build the engine and the device, start the logger, run the
//! loop on the scenario's clock, summarise, and finalise the log with the summary as its
//! `run_summary` metadata record (the same numbers `qube run` prints: outcome, read-to-write
//! and post-write tick times, and each controller's statistics, e.g. the MPC's feedback,
//! preparation and QP solve-time distributions, QP iterations and fallbacks by reason).

use crate::control::ControllerStats;
use crate::rt::{self, percentile, Clock, EndReason, Engine, LoopReport};
use crate::scenario::{ScenarioError, ScenarioFile};
use crate::telemetry::{LogStats, Logger, Telemetry};
use crate::types::{alpha_up, Mode, Phase};
use qube_plant::device::QubeIo;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

/// How to run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// MCAP log path (None: no log).
    pub log: Option<PathBuf>,
    /// Force the real-time clock.
    pub realtime: bool,
    /// Telemetry queue capacity in records (default 8192, ~16 s of ticks).
    pub queue_capacity: Option<usize>,
    /// Serve the run live to Foxglove ([`crate::live`]).
    pub live: Option<crate::live::LiveSpec>,
    /// Called with the live server's address once it listens, before the loop starts.
    pub live_started: Option<fn(&str)>,
}

/// Percentiles of a timing series \[us\].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median \[us\].
    pub p50: f64,
    /// 99th percentile \[us\].
    pub p99: f64,
    /// 99.9th percentile \[us\].
    pub p999: f64,
    /// Largest value \[us\].
    pub max: f64,
}

/// The deadline misses by the phase charged with them (`crate::rt::miss`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct MissesByPhase {
    /// Misses charged to the wake-up (the thread woke late).
    pub wake: u64,
    /// Misses charged to reading the device.
    pub read: u64,
    /// Misses charged to the estimator.
    pub estimate: u64,
    /// Misses charged to the supervisor and controller (the decision).
    pub decide: u64,
    /// Misses charged to writing the device.
    pub write: u64,
    /// Misses charged to the post-write preparation of the next sample (the MPC's real-time
    /// iteration).
    pub prepare: u64,
}

/// The worst (latest-ending) deadline miss.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorstMiss {
    /// Time of the tick \[s\] from the start of the run.
    pub t_s: f64,
    /// Tick index.
    pub k: u64,
    /// The phase charged with the miss (`wake`, `read`, `estimate`, `decide`, `write`,
    /// `prepare`).
    pub phase: String,
    /// How far past its deadline the tick ended \[us\].
    pub late_us: f64,
}

/// What the real-time set-up achieved (real-time runs).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RealtimeSummary {
    /// SCHED_FIFO priority granted (None: the default scheduler).
    pub fifo_priority: Option<i32>,
    /// The process's memory is locked (`mlockall`): no page faults from swapping.
    pub mlocked: bool,
    /// The CPU the loop thread was pinned to.
    pub cpu: Option<usize>,
    /// The wake-up's spin margin \[us\] (None: the device paces the loop).
    pub spin_margin_us: Option<f64>,
    /// Page faults of the loop thread from the first tick to the last.
    pub minor_faults: u64,
    /// Major page faults of the loop thread (disk reads: each one a likely miss).
    pub major_faults: u64,
}

/// One transition as the summary prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransitionSummary {
    /// Time of the transition \[s\].
    pub t_s: f64,
    /// Mode before.
    pub from: String,
    /// Mode after.
    pub to: String,
    /// Why (the supervisor's reason text).
    pub reason: String,
}

/// One fault.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaultSummary {
    /// Time the fault latched \[s\].
    pub t_s: f64,
    /// The fault's name.
    pub fault: String,
}

/// The run summary (`qube run` prints it as a table or JSON).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The scenario's name.
    pub scenario: String,
    /// Length of the run \[s\] (shorter than the scenario's when it ended early).
    pub duration_s: f64,
    /// `simulated` or `realtime`.
    pub clock: String,
    /// Why the run ended.
    pub end: EndReason,
    /// The pendulum was handed over to the stabiliser from a swing-up (or, for a balance
    /// start, the stabiliser engaged).
    pub caught: bool,
    /// Time of the catch \[s\] (`None` if never caught).
    pub t_catch_s: Option<f64>,
    /// Largest `|theta|` over the run \[deg\] (the report's bound is 120).
    pub max_abs_theta_deg: f64,
    /// Largest `|V|` applied over the run \[V\] (the amplifier's bound is 10).
    pub max_abs_v: f64,
    /// Distance of alpha from upright at the end, or null if not balancing.
    pub final_alpha_err_deg: Option<f64>,
    /// RMS of theta - theta_ref over the run \[deg\].
    pub rms_theta_err_deg: f64,
    /// Ticks that ended after their deadline.
    pub deadline_misses: u64,
    /// Runs of consecutive missed ticks (one stall of the machine makes one burst).
    pub miss_bursts: u64,
    /// The misses by the phase charged with them.
    pub misses_by_phase: MissesByPhase,
    /// The worst miss (`None` without misses).
    pub worst_miss: Option<WorstMiss>,
    /// Queued samples a hardware-clocked device read past after stalls, to hand the loop the
    /// newest sample (`/timing` `skipped` says on which ticks).
    pub skipped_samples: u64,
    /// The measurement validation: rejected samples (ticks with an angle rejected), by
    /// cause (angle-ticks), and the ride-throughs.
    pub validation: ValidationSummary,
    /// Read-to-write time of the tick (wake-up to the end of the write) \[us\].
    pub tick_us: Percentiles,
    /// The post-write phase (controllers' preparation for the next sample) \[us\].
    pub post_write_us: Percentiles,
    /// Wake-up latency (real time only).
    pub wake_us: Option<Percentiles>,
    /// The real-time set-up (real time only).
    pub realtime: Option<RealtimeSummary>,
    /// Every supervisor transition, in order.
    pub transitions: Vec<TransitionSummary>,
    /// Every latched fault, in order.
    pub faults: Vec<FaultSummary>,
    /// Statistics of the controllers that report some (the MPC), in slot order.
    pub controllers: Vec<ControllerStats>,
    /// Plans of the online re-planner applied (`[replan]`; 0 without).
    pub replans: u64,
    /// Plans of the online re-planner discarded: late, failed or over budget.
    pub replans_discarded: u64,
    /// Telemetry records the queue dropped (0 unless the logger fell behind).
    pub dropped_records: u64,
    /// Ticks run.
    pub ticks: u64,
    /// [`trace_hash`] of the run: equal hashes = bit-identical runs (campaigns compare runs
    /// by it; a scripted run compares with `qube run --json` by it).
    pub trace_hash: u64,
    /// The MCAP log written (`None`: no log).
    pub log: Option<String>,
    /// Notes of the set-up (defaults applied, hardware facts), one line each.
    pub notes: Vec<String>,
    /// The live server's report (`qube run --live`).
    pub live: Option<crate::live::LiveSummary>,
}

/// The measurement validation's part of the summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValidationSummary {
    /// Ticks on which an angle was rejected (stale, NaN, implausible jump, frozen count) and
    /// predicted on the model instead.
    pub rejected_samples: u64,
    /// Rejected angle-ticks by cause.
    pub rejected_by_cause: std::collections::BTreeMap<String, u64>,
    /// Rejections that ended with valid samples inside the ride-through window.
    pub ridden_through: u64,
    /// The longest of those \[ticks\].
    pub longest_ride_through: u32,
    /// The window \[ticks\]: a longer rejection latches its fault.
    pub ride_through_ticks: u32,
}

impl ValidationSummary {
    /// The validation's figures of a finished run.
    pub fn of(engine: &Engine) -> Self {
        let v = engine.validation();
        ValidationSummary {
            rejected_samples: v.rejected_samples,
            rejected_by_cause: v
                .by_cause()
                .map(|(c, n)| (c.as_str().to_string(), n))
                .collect(),
            ridden_through: v.ridden_through,
            longest_ride_through: v.longest_ride_through,
            ride_through_ticks: engine.validator.ride_through_ticks(),
        }
    }
}

/// The run's results.
pub struct RunResult {
    /// The summary.
    pub summary: Summary,
    /// The engine (its buffers hold the trace of a simulated run).
    pub engine: Engine,
    /// The loop's timing report.
    pub report: LoopReport,
    /// What the logger wrote (`None`: no log).
    pub log_stats: Option<LogStats>,
}

fn pct(v: &mut [f64]) -> Percentiles {
    v.sort_by(|a, b| a.total_cmp(b));
    Percentiles {
        p50: percentile(v, 50.0),
        p99: percentile(v, 99.0),
        p999: percentile(v, 99.9),
        max: v.last().copied().unwrap_or(f64::NAN),
    }
}

/// Time of the first catch \[s\]: the supervisor's first swing-up -> catch, else the first
/// entry into catch (a run that starts upright).
pub fn t_catch(engine: &Engine) -> Option<f64> {
    let sup = &engine.supervisor;
    sup.first_catch().or_else(|| {
        sup.transitions()
            .iter()
            .find(|t| t.to == Mode::Catch)
            .map(|t| t.t)
    })
}

/// Summarise a finished engine.
pub fn summarise(
    name: &str,
    engine: &Engine,
    report: &LoopReport,
    clock: Clock,
    log: Option<String>,
) -> Summary {
    let tr = engine.trace();
    let max_th = tr
        .iter()
        .map(|r| r.x[0].abs())
        .fold(0.0, f64::max)
        .to_degrees();
    let max_v = tr.iter().map(|r| r.v_applied.abs()).fold(0.0, f64::max);
    let rms = if tr.is_empty() {
        0.0
    } else {
        (tr.iter()
            .map(|r| (r.x[0] - r.theta_ref).powi(2))
            .sum::<f64>()
            / tr.len() as f64)
            .sqrt()
            .to_degrees()
    };
    let sup = &engine.supervisor;
    let t_catch = t_catch(engine);
    let last = tr.last();
    let final_err = last
        .filter(|r| r.mode.is_upright())
        .map(|r| alpha_up(r.x[1]).abs().to_degrees());
    let mut ticks: Vec<f64> = engine.tick_ns().iter().map(|&n| n as f64 * 1e-3).collect();
    let mut post: Vec<f64> = engine
        .post_write_ns()
        .iter()
        .map(|&n| n as f64 * 1e-3)
        .collect();
    let realtime = matches!(clock, Clock::RealTime(_));
    let wake = if realtime {
        let mut w: Vec<f64> = engine.wake_ns().iter().map(|&n| n as f64 * 1e-3).collect();
        Some(pct(&mut w))
    } else {
        None
    };
    let m = engine.misses();
    let misses_by_phase = MissesByPhase {
        wake: m.count(Phase::Wake),
        read: m.count(Phase::Read),
        estimate: m.count(Phase::Estimate),
        decide: m.count(Phase::Decide),
        write: m.count(Phase::Write),
        prepare: m.count(Phase::Prepare),
    };
    let worst_miss = m.worst().map(|w| WorstMiss {
        t_s: w.t,
        k: w.k,
        phase: w.phase.to_string(),
        late_us: w.late_ns as f64 * 1e-3,
    });
    Summary {
        scenario: name.to_string(),
        duration_s: engine.ticks() as f64 * engine.ts,
        clock: if realtime {
            "realtime".into()
        } else {
            "simulated".into()
        },
        end: report.end,
        caught: t_catch.is_some(),
        t_catch_s: t_catch,
        max_abs_theta_deg: max_th,
        max_abs_v: max_v,
        final_alpha_err_deg: final_err,
        rms_theta_err_deg: rms,
        deadline_misses: engine.deadline_misses(),
        miss_bursts: m.bursts(),
        misses_by_phase,
        worst_miss,
        skipped_samples: engine.skipped_samples(),
        validation: ValidationSummary::of(engine),
        tick_us: pct(&mut ticks),
        post_write_us: pct(&mut post),
        wake_us: wake,
        realtime: realtime.then_some(RealtimeSummary {
            fifo_priority: report.fifo,
            mlocked: report.mlocked,
            cpu: report.cpu,
            spin_margin_us: report.spin_margin_us,
            minor_faults: report.page_faults.0,
            major_faults: report.page_faults.1,
        }),
        transitions: sup
            .transitions()
            .iter()
            .map(|t| TransitionSummary {
                t_s: t.t,
                from: t.from.to_string(),
                to: t.to.to_string(),
                reason: t.reason.to_string(),
            })
            .collect(),
        faults: engine
            .faults()
            .iter()
            .map(|(t, f)| FaultSummary {
                t_s: *t,
                fault: f.to_string(),
            })
            .collect(),
        controllers: sup.controller_stats(),
        replans: sup.replan_counts().map_or(0, |c| c.applied),
        replans_discarded: sup.replan_counts().map_or(0, |c| c.discarded),
        dropped_records: engine.telemetry.dropped(),
        ticks: engine.ticks(),
        trace_hash: trace_hash(engine),
        log,
        notes: report.rt_notes.clone(),
        live: None,
    }
}

/// FNV-1a offset basis ([`fnv1a`]).
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a of `bytes`, continuing from `h` ([`FNV_OFFSET`] to start).
pub fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// FNV-1a over the bits of every trace row (time, true state, estimate, reference,
/// requested and applied voltage, mode): equal hashes = bit-identical runs, whichever front
/// end (CLI, campaign, a script) ran them.
pub fn trace_hash(engine: &Engine) -> u64 {
    let mut h = FNV_OFFSET;
    for r in engine.trace() {
        let mut buf = [0u8; 8 * 12 + 1];
        let vals = [
            r.t,
            r.x[0],
            r.x[1],
            r.x[2],
            r.x[3],
            r.est[0],
            r.est[1],
            r.est[2],
            r.est[3],
            r.theta_ref,
            r.v_requested,
            r.v_applied,
        ];
        for (i, v) in vals.iter().enumerate() {
            buf[i * 8..i * 8 + 8].copy_from_slice(&v.to_bits().to_le_bytes());
        }
        buf[96] = r.mode.index();
        h = fnv1a(&buf, h);
    }
    h
}

/// Run a loaded scenario on its simulator device.
///
/// The report's energy swing-up (section 10) with the LQR catch, 6 s in simulated time, logged
/// to MCAP and read back as arrays ([`qube_plant::log::read_log`]):
///
/// ```
/// use qube_runtime::runner::{run_scenario, RunOptions};
/// use qube_runtime::scenario::ScenarioFile;
/// use std::sync::atomic::AtomicBool;
/// let sf = ScenarioFile::load("../scenarios/swingup.toml".as_ref())
///     .unwrap()
///     .with_duration(6.0)
///     .unwrap();
/// let log = std::env::temp_dir().join(format!("qube_doc_run_{}.mcap", std::process::id()));
/// let opts = RunOptions { log: Some(log.clone()), ..RunOptions::default() };
/// let r = run_scenario(&sf, &opts, &AtomicBool::new(false)).unwrap();
/// let s = &r.summary;
/// assert!(s.caught && s.t_catch_s.unwrap() < 6.0);
/// assert!(s.max_abs_v <= 10.0 && s.max_abs_theta_deg <= 120.0);
/// let d = qube_plant::log::read_log(&log).unwrap();
/// assert_eq!(d.t.len() as u64, s.ticks);
/// assert!(d.v_applied.iter().zip(r.engine.trace()).all(|(v, row)| *v == row.v_applied));
/// std::fs::remove_file(&log).unwrap();
/// ```
pub fn run_scenario(
    sf: &ScenarioFile,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<RunResult, ScenarioError> {
    let mut dev = sf.build_sim()?;
    run_scenario_on(sf, &mut dev, opts, stop)
}

/// Run a loaded scenario on any device (the CLI opens hardware devices with `qube-hw`).
pub fn run_scenario_on<D: QubeIo>(
    sf: &ScenarioFile,
    dev: &mut D,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<RunResult, ScenarioError> {
    let clock = sf.clock(opts.realtime);
    // The engine first: its MPC (if any) hands out the receiver of failed-tick QP artefacts,
    // which the logger thread drains into MCAP attachments.
    let (engine, artefacts) =
        sf.build_engine_with_artefacts(Telemetry::disabled(), matches!(clock, Clock::RealTime(_)))?;
    run_engine_on(sf, dev, engine, artefacts, opts, stop)
}

/// Run an engine built from `sf` (e.g. by [`ScenarioFile::build_engine_from`] around an
/// altered controller stack) on `dev`: logger, loop on the scenario's clock, summary.
/// `artefacts` are the MPC artefact receivers the logger drains. The engine should have been
/// built with `check_budget` = the clock being real time.
pub fn run_engine_on<D: QubeIo>(
    sf: &ScenarioFile,
    dev: &mut D,
    mut engine: Engine,
    artefacts: Vec<crate::control::mpc::ArtefactReceiver>,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<RunResult, ScenarioError> {
    let file = sf.path.display().to_string();
    let clock = sf.clock(opts.realtime);
    // The loop's CPU, reserved before the logger starts so that it (and every other thread
    // started from here) keeps off it (crate::rt::placement).
    let _reservation = match clock {
        Clock::RealTime(o) => Some(rt::placement::reserve_loop_cpu(o.loop_cpu().map_err(
            |e| ScenarioError::Invalid {
                file: file.clone(),
                message: format!("[realtime] {e}"),
            },
        )?)),
        Clock::Simulated => None,
    };
    let (telemetry, logger) = Logger::optional(
        opts.log.as_deref(),
        matches!(clock, Clock::Simulated),
        |p| {
            Logger::start_with_scene(
                p,
                opts.queue_capacity.unwrap_or(8192),
                sf.metadata(),
                artefacts,
                crate::telemetry::scene::SceneGeometry::from_params(&sf.design),
            )
        },
        |p, e| ScenarioError::Io {
            file: p.display().to_string(),
            message: e.to_string(),
        },
    )?;
    engine.telemetry = telemetry;
    let live = match &opts.live {
        Some(spec) => {
            let l = crate::live::Live::start(sf, spec, &mut engine).map_err(|e| {
                ScenarioError::Invalid {
                    file: file.clone(),
                    message: e.to_string(),
                }
            })?;
            if let Some(f) = opts.live_started {
                f(l.url());
            }
            Some(l)
        }
        None => None,
    };
    let report = rt::run(dev, &mut engine, sf.n_ticks(), clock, stop);
    engine.telemetry.close(engine.last_t());
    // The server stops with the run, also when the device failed.
    let (live, live_notes) = match live {
        Some(l) => {
            let notes = l.notes().to_vec();
            (Some(l.finish()), notes)
        }
        None => (None, Vec::new()),
    };
    let report = report.map_err(|e| ScenarioError::Invalid {
        file: file.clone(),
        message: format!("device: {e}"),
    })?;
    let mut summary = summarise(
        &sf.name(),
        &engine,
        &report,
        clock,
        opts.log.as_ref().map(|p| p.display().to_string()),
    );
    summary.live = live;
    summary.notes.extend(live_notes);
    let log_stats = match logger {
        Some(l) => {
            let path = l.path().display().to_string();
            Some(
                l.finish_with_metadata(vec![summary.metadata_record()])
                    .map_err(|e| ScenarioError::Io {
                        file: path,
                        message: e.to_string(),
                    })?,
            )
        }
        None => None,
    };
    Ok(RunResult {
        summary,
        engine,
        report,
        log_stats,
    })
}

/// A stop flag raised by SIGINT or SIGTERM: the loop finishes its tick, stops the motor and
/// the logger finalises the file. [`stop_signal`] then tells which signal it was.
pub fn stop_on_signals() -> Result<std::sync::Arc<AtomicBool>, SignalHandlerError> {
    let flag = std::sync::Arc::new(AtomicBool::new(false));
    for (sig, seen) in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM]
        .into_iter()
        .zip(signals_seen())
    {
        for f in [&flag, seen] {
            signal_hook::flag::register(sig, f.clone()).map_err(SignalHandlerError)?;
        }
    }
    Ok(flag)
}

/// The operating system refused the SIGINT/SIGTERM handler of [`stop_on_signals`].
#[derive(Debug, thiserror::Error)]
#[error("cannot install the signal handler: {0}")]
pub struct SignalHandlerError(#[source] pub std::io::Error);

/// One flag per signal of [`stop_on_signals`] (SIGINT, SIGTERM), raised when it arrives.
fn signals_seen() -> &'static [std::sync::Arc<AtomicBool>; 2] {
    static SEEN: std::sync::OnceLock<[std::sync::Arc<AtomicBool>; 2]> = std::sync::OnceLock::new();
    SEEN.get_or_init(Default::default)
}

/// The signal that raised the [`stop_on_signals`] flag (SIGTERM if both came), if any: the
/// CLI exits 128 + its number after a clean stop, as shells expect of an interrupted tool.
pub fn stop_signal() -> Option<i32> {
    let [int, term] = signals_seen();
    if term.load(std::sync::atomic::Ordering::SeqCst) {
        Some(signal_hook::consts::SIGTERM)
    } else if int.load(std::sync::atomic::Ordering::SeqCst) {
        Some(signal_hook::consts::SIGINT)
    } else {
        None
    }
}

/// Name of the MCAP metadata record that holds the run summary.
pub const SUMMARY_METADATA: &str = "run_summary";

impl Summary {
    /// The `run_summary` metadata record: every top-level field of the JSON summary as a key
    /// (scalars as JSON text, lists and objects as compact JSON), and `json` the whole summary.
    pub fn metadata_record(&self) -> (String, std::collections::BTreeMap<String, String>) {
        let mut m = std::collections::BTreeMap::new();
        if let Ok(v) = serde_json::to_value(self) {
            if let Some(o) = v.as_object() {
                for (k, x) in o {
                    m.insert(k.clone(), x.to_string());
                }
            }
            m.insert("json".into(), v.to_string());
        }
        (SUMMARY_METADATA.into(), m)
    }

    /// The human-readable table `qube run` prints.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let opt = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:.d$}"));
        let _ = writeln!(s, "scenario             {}", self.scenario);
        let _ = writeln!(
            s,
            "clock                {} ({} ticks, end: {:?})",
            self.clock, self.ticks, self.end
        );
        let _ = writeln!(s, "duration_s           {:.3}", self.duration_s);
        let _ = writeln!(s, "caught               {}", self.caught);
        let _ = writeln!(s, "t_catch_s            {}", opt(self.t_catch_s, 3));
        let _ = writeln!(s, "max_abs_theta_deg    {:.2}", self.max_abs_theta_deg);
        let _ = writeln!(s, "max_abs_v            {:.3}", self.max_abs_v);
        let _ = writeln!(
            s,
            "final_alpha_err_deg  {}",
            opt(self.final_alpha_err_deg, 3)
        );
        let _ = writeln!(s, "rms_theta_err_deg    {:.3}", self.rms_theta_err_deg);
        let _ = writeln!(s, "deadline_misses      {}", self.deadline_misses);
        if self.deadline_misses > 0 {
            let m = &self.misses_by_phase;
            let _ = writeln!(
                s,
                "  bursts             {} (runs of consecutive missed ticks)",
                self.miss_bursts
            );
            let _ = writeln!(
                s,
                "  by phase           wake {}  read {}  estimate {}  decide {}  write {}  prepare {}",
                m.wake, m.read, m.estimate, m.decide, m.write, m.prepare
            );
        }
        if let Some(w) = &self.worst_miss {
            let _ = writeln!(
                s,
                "  worst              {:.1} us late at {:.3} s (tick {}, {})",
                w.late_us, w.t_s, w.k, w.phase
            );
        }
        if self.skipped_samples > 0 {
            let _ = writeln!(s, "skipped_samples      {}", self.skipped_samples);
        }
        if self.replans + self.replans_discarded > 0 {
            let _ = writeln!(
                s,
                "replans              {} applied, {} discarded",
                self.replans, self.replans_discarded
            );
        }
        let v = &self.validation;
        let _ = writeln!(
            s,
            "rejected_samples     {} {:?} (ridden through {}, longest {} of {} ticks)",
            v.rejected_samples,
            v.rejected_by_cause,
            v.ridden_through,
            v.longest_ride_through,
            v.ride_through_ticks
        );
        let _ = writeln!(
            s,
            "tick_us              p50 {:.1}  p99 {:.1}  max {:.1}",
            self.tick_us.p50, self.tick_us.p99, self.tick_us.max
        );
        let _ = writeln!(
            s,
            "post_write_us        p50 {:.1}  p99 {:.1}  max {:.1}",
            self.post_write_us.p50, self.post_write_us.p99, self.post_write_us.max
        );
        if let Some(w) = self.wake_us {
            let _ = writeln!(
                s,
                "wake_us              p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}",
                w.p50, w.p99, w.p999, w.max
            );
        }
        if let Some(r) = &self.realtime {
            let opt = |v: Option<String>| v.unwrap_or_else(|| "no".into());
            let _ = writeln!(
                s,
                "realtime             fifo {}  mlock {}  cpu {}  spin_margin_us {}  page_faults {} minor {} major",
                opt(r.fifo_priority.map(|p| p.to_string())),
                if r.mlocked { "yes" } else { "no" },
                opt(r.cpu.map(|c| c.to_string())),
                opt(r.spin_margin_us.map(|m| m.to_string())),
                r.minor_faults,
                r.major_faults
            );
        }
        let _ = writeln!(s, "dropped_records      {}", self.dropped_records);
        if let Some(l) = &self.live {
            let _ = writeln!(
                s,
                "live                 {}  clients {} (max {} at once)  messages {}  dropped_records {}  commands {} applied, {} refused, {} rejected",
                l.url,
                l.clients,
                l.max_clients,
                l.messages,
                l.dropped_records,
                l.commands_applied,
                l.commands_refused,
                l.commands_rejected
            );
        }
        let _ = writeln!(s, "transitions          {}", self.transitions.len());
        for t in &self.transitions {
            let _ = writeln!(
                s,
                "  {:>9.3} s  {:<9} -> {:<9} {}",
                t.t_s, t.from, t.to, t.reason
            );
        }
        let _ = writeln!(s, "faults               {}", self.faults.len());
        for f in &self.faults {
            let _ = writeln!(s, "  {:>9.3} s  {}", f.t_s, f.fault);
        }
        if !self.controllers.is_empty() {
            let _ = writeln!(s, "controllers          {}", self.controllers.len());
            for c in &self.controllers {
                s.push_str(&c.table());
            }
        }
        let _ = writeln!(
            s,
            "log                  {}",
            self.log.as_deref().unwrap_or("-")
        );
        for n in &self.notes {
            let _ = writeln!(s, "note: {n}");
        }
        s
    }
}
