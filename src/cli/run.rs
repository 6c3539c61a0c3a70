//! `qube run FILE [--out LOG.mcap] [--realtime] [--plot FIG.png] [--json]`: run a scenario,
//! write its MCAP log and plot, print the summary.

use clap::Args;
use qube_runtime::runner::{run_scenario, stop_on_signals, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Scenario file (TOML, see scenarios/README.md).
    pub file: PathBuf,
    /// MCAP log path (default: out/<scenario>.mcap).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run on the real-time clock (absolute 2 ms deadlines) whatever the scenario says.
    #[arg(long)]
    pub realtime: bool,
    /// Plot path (default: out/<scenario>.png).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Do not write the plot.
    #[arg(long)]
    pub no_plot: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: RunArgs) -> Result<(), String> {
    let sf = ScenarioFile::load(&a.file).map_err(|e| e.to_string())?;
    let name = sf.name();
    let log = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("{name}.mcap")));
    let stop = stop_on_signals()?;
    let opts = RunOptions {
        log: Some(log.clone()),
        realtime: a.realtime,
        queue_capacity: None,
    };
    let r = run_scenario(&sf, &opts, &stop).map_err(|e| e.to_string())?;
    let mut fig = None;
    if !a.no_plot {
        let f = a
            .plot
            .clone()
            .unwrap_or_else(|| PathBuf::from("out").join(format!("{name}.png")));
        let data = qube_runtime::telemetry::read_log(&log).map_err(|e| e.to_string())?;
        qube_runtime::plot::plot_log(&data, &f, &name)?;
        fig = Some(f);
    }
    if a.json {
        let mut v = serde_json::to_value(&r.summary).map_err(|e| e.to_string())?;
        v["plot"] = serde_json::json!(fig.as_ref().map(|f| f.display().to_string()));
        println!("{v}");
    } else {
        print!("{}", r.summary.table());
        println!(
            "plot                 {}",
            fig.as_ref().map_or("-".into(), |f| f.display().to_string())
        );
    }
    Ok(())
}
