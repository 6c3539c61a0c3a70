//! `qube run FILE [--out LOG.mcap] [--realtime] [--plot FIG.png] [--json]`: run a scenario,
//! write its MCAP log and plot, print the summary.
//!
//! `--device hil|spi [--emulate]` (or a `[device]` table in the file) runs the same scenario on
//! a QUBE behind `qube_hw::SafeDevice` instead of the simulator (`crate::cli::device`).
//!
//! `--live [ADDR]` (or a `[live]` table) serves the run to Foxglove while it runs
//! (`qube_runtime::live`): every log channel, the 3D scene, and live steering.

use crate::cli::exit::{Code, Failure};
use clap::Args;
use qube_plant::device::QubeIo;
use qube_runtime::runner::{run_scenario, run_scenario_on, stop_on_signals, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Scenario file (TOML, see scenarios/README.md). Required unless --from-campaign.
    pub file: Option<PathBuf>,
    /// Replay run `--index` of this campaign file alone (with its injected faults), bit for
    /// bit as inside the campaign.
    #[arg(long, conflicts_with = "file", requires = "index")]
    pub from_campaign: Option<PathBuf>,
    /// Run index for `--from-campaign`.
    #[arg(long, requires = "from_campaign")]
    pub index: Option<u64>,
    /// MCAP log path (default: out/SCENARIO.mcap, the scenario's name).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run on the real-time clock (absolute 2 ms deadlines) whatever the scenario says.
    #[arg(long)]
    pub realtime: bool,
    /// Run for this long instead of the scenario's `duration_s`, in s (e.g. a soak).
    #[arg(long, conflicts_with = "from_campaign")]
    pub duration: Option<f64>,
    /// Plot path (default: out/SCENARIO.png).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Do not write the plot.
    #[arg(long)]
    pub no_plot: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Run on a QUBE instead of the simulator: `hil` (USB) or `spi` (overrides the file's
    /// `[device] kind`; settings come from its `[device]` table, see hw/README.md).
    #[arg(long, conflicts_with = "from_campaign")]
    pub device: Option<qube_hw::DeviceKind>,
    /// With --device: the emulated HIL library / the emulated SPI peer (simulated time unless
    /// the scenario or --realtime says real time).
    #[arg(long, conflicts_with = "from_campaign")]
    pub emulate: bool,
    /// The simulated plant by absolute values: a parameter file (as `qube params` prints
    /// it) that fills the scenario's `[plant.true]` table, to rehearse an experiment on a
    /// given unit. The design set the controllers use stays the scenario's.
    #[arg(long, value_name = "TRUE.toml", conflicts_with_all = ["from_campaign", "device"])]
    pub params: Option<PathBuf>,
    /// With --device hil: the board identifier (emulator options ride on it, e.g.
    /// `"7?amp_fault_at=1.5"`).
    #[arg(long, conflicts_with = "from_campaign")]
    pub identifier: Option<String>,
    /// Serve the run live to Foxglove (WebSocket, "Open connection" in the app) on ADDR
    /// (default 127.0.0.1:8765; port 0 picks one); settings from the file's `[live]` table.
    #[arg(
        long,
        value_name = "ADDR",
        num_args = 0..=1,
        default_missing_value = qube_runtime::live::DEFAULT_ADDR,
        conflicts_with = "from_campaign"
    )]
    pub live: Option<String>,
}

/// Exits [`Code::BadInput`] for a scenario that cannot be run, 128 + the signal after a run
/// stopped by SIGINT/SIGTERM (the motor stopped, the log finished, the summary printed).
pub fn run(a: RunArgs) -> Result<(), Failure> {
    if let (Some(c), Some(i)) = (&a.from_campaign, a.index) {
        return Ok(run_from_campaign(&a, c, i)?);
    }
    let file = match (&a.file, &a.live) {
        (Some(f), _) => f,
        // `--live FILE`: the optional address took the file
        (None, Some(l)) if std::path::Path::new(l).is_file() => {
            return Err(crate::cli::exit::Failure::new(
                crate::cli::exit::Code::Usage,
                format!("--live took `{l}` as its address: put --live after the scenario file"),
            ))
        }
        (None, _) => return Err("give a scenario file (or --from-campaign FILE --index I)".into()),
    };
    let ov = crate::cli::device::DeviceOverrides {
        kind: a.device,
        emulate: a.emulate,
        identifier: a.identifier.clone(),
    };
    let hw = crate::cli::device::load(file, &ov, a.realtime)?;
    let sf: ScenarioFile = match a.duration {
        Some(d) => hw
            .sf
            .with_duration(d)
            .map_err(|e| Failure::new(Code::Usage, e.to_string()))?,
        None => hw.sf,
    };
    let sf = match &a.params {
        Some(p) if hw.device.is_some() => {
            return Err(Failure::new(
                Code::Usage,
                format!(
                    "--params {}: sets the simulated plant; on a QUBE the plant is the unit",
                    p.display()
                ),
            ))
        }
        Some(p) => {
            let truth =
                qube_plant::Params::load(p).map_err(|e| crate::cli::exit::load_failure(&e))?;
            sf.with_true_params(&truth)
                .map_err(|e| Failure::new(Code::BadInput, e.to_string()))?
        }
        None => sf,
    };
    let name = sf.name();
    let log = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("{name}.mcap")));
    let stop = stop_on_signals()?;
    let live = match (&a.live, &sf.scenario.live) {
        (None, None) => None,
        (addr, spec) => {
            let mut spec = spec.clone().unwrap_or_default();
            if let Some(addr) = addr {
                qube_runtime::live::config::parse_addr(addr).map_err(|_| {
                    Failure::new(
                        Code::Usage,
                        format!(
                            "--live {addr}: expected host:port, e.g. {} (put --live after the scenario file)",
                            qube_runtime::live::DEFAULT_ADDR
                        ),
                    )
                })?;
                spec.addr = addr.clone();
            }
            Some(spec)
        }
    };
    let opts = RunOptions {
        log: Some(log.clone()),
        realtime: a.realtime || hw.force_realtime,
        queue_capacity: None,
        live,
        live_started: Some(|url| eprintln!("live: serving {url} (Foxglove: Open connection)")),
    };
    // Reserve the loop's CPU before anything starts a thread (the device driver's watchdog,
    // the logger): they inherit an affinity without it (qube_runtime::rt::placement).
    let _loop_cpu = match sf.clock(opts.realtime) {
        qube_runtime::rt::Clock::RealTime(o) => Some(
            qube_runtime::rt::placement::reserve_loop_cpu(o.loop_cpu().map_err(|e| {
                // The operating system's refusal is no fault of the file.
                let code = match e {
                    qube_runtime::rt::placement::CpuError::Affinity(_) => Code::Io,
                    qube_runtime::rt::placement::CpuError::Unavailable { .. } => Code::BadInput,
                };
                Failure::new(code, format!("{}: [realtime] {e}", file.display()))
            })?),
        ),
        qube_runtime::rt::Clock::Simulated => None,
    };
    let mut device_info = None;
    let r = match &hw.device {
        None => run_scenario(&sf, &opts, &stop).map_err(|e| e.to_string())?,
        Some(cfg) => {
            for n in &hw.notes {
                eprintln!("note: {n}");
            }
            let mut dev = crate::cli::device::open(cfg, stop.clone())?;
            let mut r = run_scenario_on(&sf, &mut dev, &opts, &stop).map_err(|e| e.to_string())?;
            let fault = dev
                .fault()
                .map(|(k, f)| (k as f64 * sf.design.Ts, f.to_string()));
            if let Some((t, f)) = &fault {
                // The driver's own fault, next to the runtime's (they may name one cause twice).
                r.summary.faults.push(qube_runtime::runner::FaultSummary {
                    t_s: *t,
                    fault: format!("device {}: {f}", dev.name()),
                });
            }
            device_info = Some(serde_json::json!({
                "name": dev.name(),
                "state": format!("{:?}", dev.state()),
                "fault": fault.as_ref().map(|(_, f)| f.clone()),
                "fault_t_s": fault.as_ref().map(|(t, _)| *t),
                "mode_changes": dev.mode_changes(),
                "setup": dev.setup_summary(),
                "skipped_samples": dev.skipped_samples(),
                "overflows": dev.overflows(),
            }));
            r
        }
    };
    let fig = write_plot(&a, &log, &name)?;
    if a.json {
        let mut v = serde_json::to_value(&r.summary).map_err(|e| e.to_string())?;
        v["plot"] = serde_json::json!(fig.as_ref().map(|f| f.display().to_string()));
        if let Some(d) = &device_info {
            v["device"] = d.clone();
        }
        println!("{v}");
    } else {
        print!("{}", r.summary.table());
        print_plot_line(fig.as_deref());
        if let Some(d) = &device_info {
            println!(
                "device               {}  state {}  fault {}",
                d["name"].as_str().unwrap_or("-"),
                d["state"].as_str().unwrap_or("-"),
                d["fault"].as_str().unwrap_or("none")
            );
            if let Some(setup) = d["setup"].as_str() {
                println!("device setup         {setup}");
            }
        }
    }
    match qube_runtime::runner::stop_signal() {
        Some(sig) => Err(Failure::stopped_by(
            sig,
            format!(
                "stopped by signal {sig} after {:.3} s; the motor was stopped and {} finished",
                r.summary.duration_s,
                log.display()
            ),
        )),
        None => Ok(()),
    }
}

/// The plot of the run's log (`--plot`, default `out/<name>.png`), unless `--no-plot`.
fn write_plot(a: &RunArgs, log: &std::path::Path, name: &str) -> Result<Option<PathBuf>, String> {
    if a.no_plot {
        return Ok(None);
    }
    let f = a
        .plot
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("{name}.png")));
    let data = qube_plant::log::read_log(log).map_err(|e| e.to_string())?;
    crate::figures::log::plot_log(&data, &f, name)?;
    Ok(Some(f))
}

fn print_plot_line(fig: Option<&std::path::Path>) {
    println!(
        "plot                 {}",
        fig.map_or("-".into(), |f| f.display().to_string())
    );
}

/// `--from-campaign FILE --index I`: the campaign module builds and runs the run (its
/// scenario plus the fault wrappers); the log, plot and summary are as above.
fn run_from_campaign(a: &RunArgs, campaign: &std::path::Path, index: u64) -> Result<(), String> {
    let stem = campaign
        .file_stem()
        .map_or("campaign".into(), |s| s.to_string_lossy().into_owned());
    let name = format!("{stem}_run{index}");
    let log = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("{name}.mcap")));
    let (_sf, r, outcome) = crate::cli::campaign::replay(campaign, index, &log)?;
    let fig = write_plot(a, &log, &name)?;
    if a.json {
        let mut v = serde_json::to_value(&r.summary).map_err(|e| e.to_string())?;
        v["plot"] = serde_json::json!(fig.as_ref().map(|f| f.display().to_string()));
        v["campaign_outcome"] = serde_json::to_value(&outcome).map_err(|e| e.to_string())?;
        println!("{v}");
    } else {
        print!("{}", r.summary.table());
        print_plot_line(fig.as_deref());
        println!(
            "campaign outcome     success {}  safe {}  final {}  trace_hash {:016x}",
            outcome.success, outcome.safe, outcome.final_state, outcome.trace_hash
        );
        for f in &outcome.faults {
            println!(
                "  fault {:<14} t {:.3} s  {} ticks (fired {})  {}",
                f.kind.as_str(),
                f.t_s,
                f.ticks,
                f.fired_ticks,
                f.handled
            );
        }
    }
    Ok(())
}
