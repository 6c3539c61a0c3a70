//! `qube plot LOG.mcap --out FIG.png`: theta, alpha, V and the mode against time.

use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct PlotArgs {
    /// MCAP log written by `qube run` (a truncated log is plotted up to its last full chunk).
    pub log: PathBuf,
    /// Output PNG (default: the log path with .png).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: PlotArgs) -> Result<(), String> {
    let data = qube_plant::log::read_log(&a.log).map_err(|e| e.to_string())?;
    let out = a.out.unwrap_or_else(|| a.log.with_extension("png"));
    let title = data
        .metadata
        .get("scenario")
        .and_then(|m| m.get("name").cloned())
        .unwrap_or_else(|| {
            a.log
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        });
    crate::figures::log::plot_log(&data, &out, &title)?;
    println!("{}", out.display());
    Ok(())
}
