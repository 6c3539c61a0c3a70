//! Reading an MCAP log back into arrays: run a scenario with a log (here the report's energy
//! swing-up, 5 s), then read every channel as columns with `qube_plant::log::read_channels`
//! (`channels[topic][field]`, numbers as `Vec<f64>`, strings as `Vec<String>`) and the
//! metadata records (parameters, scenario text, run summary).
//!
//! `cargo run --release -p qube-runtime --example read_log [LOG.mcap]` (from the repository
//! root) prints each channel's fields and row count and checks the log against the run.

use qube_plant::log::{read_channels, Column};
use qube_runtime::runner::{run_scenario, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let log = std::env::args().nth(1).map_or_else(
        || std::env::temp_dir().join("read_log_example.mcap"),
        PathBuf::from,
    );
    let sf = ScenarioFile::load(Path::new("scenarios/swingup.toml"))?.with_duration(5.0)?;
    let opts = RunOptions {
        log: Some(log.clone()),
        ..RunOptions::default()
    };
    let r = run_scenario(&sf, &opts, &AtomicBool::new(false))?;

    let ch = read_channels(&log)?;
    for (topic, cols) in &ch.channels {
        let rows = cols.values().next().map_or(0, Column::len);
        let names: Vec<&str> = cols.keys().map(String::as_str).collect();
        println!("{topic:<14} {rows:>6} rows  {}", names.join(", "));
    }
    println!(
        "metadata       {}",
        ch.metadata.keys().cloned().collect::<Vec<_>>().join(", ")
    );

    // The log holds the run: one /command per tick, the same applied voltages.
    let Some(Column::Number(v)) = ch.channels["/command"].get("v_applied") else {
        return Err("no /command v_applied".into());
    };
    let trace = r.engine.trace();
    assert_eq!(v.len(), trace.len());
    assert!(v
        .iter()
        .zip(trace)
        .all(|(a, row)| a.to_bits() == row.v_applied.to_bits()));
    let Some(Column::Text(to)) = ch.channels["/transition"].get("to") else {
        return Err("no /transition to".into());
    };
    println!("transitions    {}", to.join(" -> "));
    let max_theta = match ch.channels["/measurement"].get("theta") {
        Some(Column::Number(th)) => th.iter().fold(0.0f64, |m, x| m.max(x.abs())),
        _ => f64::NAN,
    };
    println!(
        "max |theta|    {:.2} deg (measured)   caught {}",
        max_theta.to_degrees(),
        r.summary.caught
    );
    assert!(ch.metadata.contains_key("run_summary") && !ch.truncated);
    Ok(())
}
