//! `qube plot LOG.mcap --out FIG.png`: theta, alpha, V and the mode against time;
//! `qube plot TRAJ.json|csv|npz|mat --out FIG.png|svg`: a saved swing-up sequence, the
//! figure of `qube fhocp --plot` ([`crate::figures::trajectory`]).

use crate::cli::exit::{load_failure, log_failure, Code, Failure};
use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct PlotArgs {
    /// MCAP log written by `qube run` (a truncated log is plotted up to its last full chunk),
    /// or a trajectory written by `qube fhocp` (`.json`, `.csv`, `.npz`, `.mat`).
    pub log: PathBuf,
    /// Output PNG (default: the input path with .png; a trajectory may also go to .svg).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: PlotArgs) -> Result<(), Failure> {
    if qube_ocp::fhocp::Format::from_path(&a.log).is_some() {
        let tr = qube_ocp::fhocp::Trajectory::load(&a.log).map_err(|e| load_failure(&e))?;
        let out = a.out.unwrap_or_else(|| a.log.with_extension("png"));
        let label = a
            .log
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let m = [crate::figures::trajectory::Member { tr: &tr, label }];
        crate::figures::trajectory::plot_trajectories(&m, &out, &m[0].label)?;
        println!("{}", out.display());
        return Ok(());
    }
    let data = qube_plant::log::read_log(&a.log).map_err(log_failure)?;
    if data.t.is_empty() {
        let m = format!("{}: the log has no measurements to plot", a.log.display());
        return Err(Failure::new(Code::BadInput, m));
    }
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
