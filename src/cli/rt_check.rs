//! `qube rt-check [--duration S] [--json]`: the machine check before a real-time run (what
//! `cyclictest` is for RT kernels): the loop's wake-up path on its thread set-up, without a
//! device; the latency histogram, deadline misses, what was granted, the machine's CPU
//! settings, a verdict for 500 Hz and advice (`qube_runtime::rt::check`).
//!
//! The `[realtime]` settings come from `--config FILE` (a scenario) or the defaults; the
//! flags override them one by one, which is how `docs/benchmarks.md` compares the choices.

use crate::cli::exit::{load_failure, Code, Failure};
use clap::Args;
use qube_runtime::rt::check::{check, CheckOptions, RtCheckError};
use qube_runtime::rt::placement::{CpuError, LoopCpu};
use qube_runtime::rt::RtOptions;
use qube_runtime::scenario::ScenarioFile;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct RtCheckArgs {
    /// How long to run the loop (s).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Take `[realtime]` and the period from this scenario file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The loop's CPU: an index, `auto` or `none` (overrides `[realtime] cpu`).
    #[arg(long)]
    pub cpu: Option<LoopCpu>,
    /// Spin margin before each deadline, in us (0: plain sleep; overrides `[realtime]
    /// spin_margin_us`).
    #[arg(long)]
    pub spin_margin_us: Option<f64>,
    /// SCHED_FIFO priority (overrides `[realtime] fifo_priority`).
    #[arg(long, conflicts_with = "no_fifo")]
    pub fifo_priority: Option<i32>,
    /// Run with the default scheduler.
    #[arg(long)]
    pub no_fifo: bool,
    /// Do not lock memory.
    #[arg(long)]
    pub no_mlock: bool,
    /// Busy compute on every tick (us), a stand-in for the controller.
    #[arg(long, default_value_t = 0.0)]
    pub load_us: f64,
}

pub fn run(a: RtCheckArgs) -> Result<(), Failure> {
    let (mut rt, ts) = match &a.config {
        Some(p) => {
            let sf = ScenarioFile::load(p).map_err(|e| load_failure(&e))?;
            (sf.scenario.realtime, sf.design.Ts)
        }
        None => (RtOptions::default(), qube_plant::Params::default().Ts),
    };
    if let Some(c) = a.cpu {
        rt.cpu = c;
    }
    if let Some(m) = a.spin_margin_us {
        rt.spin_margin_us = m;
    }
    if let Some(p) = a.fifo_priority {
        rt.fifo_priority = Some(p);
    }
    if a.no_fifo {
        rt.fifo_priority = None;
    }
    if a.no_mlock {
        rt.mlock = false;
    }
    let opts = CheckOptions {
        duration_s: a.duration,
        ts,
        rt,
        load_us: a.load_us,
    };
    // The flags' values are usage errors; the file's were checked when it was loaded.
    opts.validate()
        .map_err(|e| Failure::new(Code::Usage, e.to_string()))?;
    // `[realtime] cpu` must name a CPU this process may use: a flag's, the file's or the
    // default's. Only a CPU that is not available is the flag's or the file's fault.
    rt.loop_cpu().map_err(|e| match (&e, &a.cpu, &a.config) {
        (CpuError::Affinity(io), ..) => {
            Failure::new(Code::Io, format!("cannot read the CPU affinity: {io}"))
        }
        (CpuError::Unavailable { .. }, Some(_), _) => {
            Failure::new(Code::Usage, format!("--cpu: {e}"))
        }
        (CpuError::Unavailable { .. }, None, Some(p)) => {
            Failure::new(Code::BadInput, format!("{}: [realtime] {e}", p.display()))
        }
        (CpuError::Unavailable { .. }, None, None) => {
            Failure::new(Code::Failed, format!("[realtime] {e} (the default)"))
        }
    })?;
    let stop = qube_runtime::runner::stop_on_signals()?;
    let r = check(&opts, &stop).map_err(|e| match e {
        RtCheckError::Affinity(_) => Failure::new(Code::Io, e.to_string()),
        _ => Failure::from(e.to_string()),
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&r).map_err(|e| e.to_string())?);
    } else {
        print!("{}", r.table());
    }
    Ok(())
}
