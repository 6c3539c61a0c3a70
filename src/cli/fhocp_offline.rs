//! `qube fhocp --sweep` (a family of sequences over a grid, `qube_ocp::fhocp::sweep`) and
//! `qube fhocp --check TRAJ --campaign FILE` (a sequence's robustness over a campaign's plant
//! spread, run by the campaign machinery of `qube-campaign`).

use super::FhocpArgs;
use crate::cli::exit::{load_failure, Code, Failure};
use crate::figures::trajectory::{catch_time, plot_trajectories, Member};
use qube_campaign::{self as campaign, Campaign, RunOutcome};
use qube_ocp::fhocp::sweep::{parse_axes, solve_grid, Point};
use qube_ocp::fhocp::{Format, Init, Problem, Trajectory};
use qube_ocp::nlp::{SqpSettings, SqpStatus};
use qube_plant::Params;
use qube_runtime::scenario::{ScenarioFile, SwingUpSpec};
use qube_runtime::scenario_mpc::MpcSpec;
use qube_runtime::supervisor::SupervisorConfig;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

/// One row of the sweep table.
#[derive(Debug, Clone, Serialize)]
pub struct SweepRow {
    pub point: usize,
    /// The swept values by key.
    pub values: serde_json::Map<String, serde_json::Value>,
    pub status: SqpStatus,
    pub cost: f64,
    /// First entry of the 2 ms re-simulation into the supervisor's catch window \[s\].
    pub t_upright_s: Option<f64>,
    pub max_abs_theta_deg: f64,
    pub max_abs_v: f64,
    pub iterations: usize,
    pub solve_time_s: f64,
    /// The point whose solution started this one (none: a cold start).
    pub warm_from: Option<usize>,
    pub file: String,
}

fn row(k: usize, p: &Point, keys: &[String], file: &Path, cfg: &SupervisorConfig) -> SweepRow {
    SweepRow {
        point: k,
        values: keys
            .iter()
            .zip(&p.values)
            .map(|(k, v)| (k.clone(), serde_json::json!(v)))
            .collect(),
        status: p.tr.status,
        cost: p.tr.cost,
        t_upright_s: catch_time(&p.tr, cfg),
        max_abs_theta_deg: p.tr.resim.max_abs_theta.to_degrees(),
        max_abs_v: p.tr.resim.max_abs_voltage,
        iterations: p.tr.iterations,
        solve_time_s: p.tr.solve_time_s,
        warm_from: p.warm_from,
        file: file.display().to_string(),
    }
}

/// `--sweep`: solve the grid, write one file per point, the table and the family's figure.
pub fn sweep(
    args: &FhocpArgs,
    problem: &Problem,
    params: &Params,
    settings: SqpSettings,
) -> Result<(), Failure> {
    if args.min_time || args.multistart.is_some() || args.x0.is_some() {
        return Err(Failure::new(
            Code::Usage,
            "--sweep solves the fixed-horizon problem: leave out --min-time, --multistart and --x0",
        ));
    }
    let axes = parse_axes(&args.sweep, problem, params)
        .map_err(|e| Failure::new(Code::Usage, e.to_string()))?;
    let cold = match args.init.as_deref() {
        None | Some("ramp") => Init::Ramp,
        Some("zero") => Init::Zero,
        Some(path) => Init::Trajectory(Box::new(
            Trajectory::load(path).map_err(|e| load_failure(&e))?,
        )),
    };
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out/sweep"));
    std::fs::create_dir_all(&dir)
        .map_err(|e| Failure::new(Code::Io, format!("{}: {e}", dir.display())))?;
    let format = args.format.map(Format::from).unwrap_or(Format::Json);
    let points: usize = axes.iter().map(|a| a.values.len()).product();
    if !args.quiet {
        eprintln!(
            "sweep: {points} points over {}, {} threads",
            axes.iter()
                .map(|a| format!("{} ({})", a.key, a.values.len()))
                .collect::<Vec<_>>()
                .join(" x "),
            rayon::current_num_threads()
        );
    }
    let t0 = Instant::now();
    let pts = solve_grid(problem, params, &axes, &cold, settings).map_err(|e| e.to_string())?;
    let wall = t0.elapsed().as_secs_f64();
    let keys: Vec<String> = axes.iter().map(|a| a.key.clone()).collect();
    let cfg = SupervisorConfig::default();
    let mut rows = Vec::with_capacity(pts.len());
    for (k, p) in pts.iter().enumerate() {
        let file = dir.join(format!("point_{k:04}.{}", format.name()));
        p.tr.save_as(&file, format).map_err(|e| load_failure(&e))?;
        rows.push(row(k, p, &keys, &file, &cfg));
    }
    let opt = |v: Option<f64>| v.map_or(String::new(), |t| format!("{t:?}"));
    let mut csv = format!(
        "point,{},status,cost,t_upright_s,max_abs_theta_deg,max_abs_v,iterations,solve_time_s,warm_from,file\n",
        keys.join(",")
    );
    let mut table = format!(
        "{:>5} {} {:>14} {:>12} {:>10} {:>10} {:>8} {:>5} {:>5}\n",
        "point",
        keys.iter()
            .map(|k| format!("{k:>12}"))
            .collect::<Vec<_>>()
            .join(" "),
        "status",
        "cost",
        "upright_s",
        "max|th|deg",
        "max|V|",
        "iter",
        "from"
    );
    for r in &rows {
        let vals: Vec<f64> = keys
            .iter()
            .map(|k| r.values[k].as_f64().unwrap_or(f64::NAN))
            .collect();
        csv.push_str(&format!(
            "{},{},{:?},{:?},{},{:?},{:?},{},{:?},{},{}\n",
            r.point,
            vals.iter()
                .map(|v| format!("{v:?}"))
                .collect::<Vec<_>>()
                .join(","),
            r.status,
            r.cost,
            opt(r.t_upright_s),
            r.max_abs_theta_deg,
            r.max_abs_v,
            r.iterations,
            r.solve_time_s,
            r.warm_from.map_or(String::new(), |j| j.to_string()),
            r.file
        ));
        table.push_str(&format!(
            "{:>5} {} {:>14} {:>12.4} {:>10} {:>10.2} {:>8.3} {:>5} {:>5}\n",
            r.point,
            vals.iter()
                .map(|v| format!("{v:>12.6}"))
                .collect::<Vec<_>>()
                .join(" "),
            format!("{:?}", r.status),
            r.cost,
            r.t_upright_s.map_or("never".into(), |t| format!("{t:.3}")),
            r.max_abs_theta_deg,
            r.max_abs_v,
            r.iterations,
            r.warm_from.map_or("cold".into(), |j| j.to_string())
        ));
    }
    let io = |p: &Path, e: String| Failure::new(Code::Io, format!("{}: {e}", p.display()));
    let csv_path = dir.join("sweep.csv");
    qube_plant::files::write_file(&csv_path, csv).map_err(|e| io(&csv_path, e.to_string()))?;
    let solved = rows
        .iter()
        .filter(|r| r.status == SqpStatus::Solved)
        .count();
    let summary = serde_json::json!({
        "points": rows.len(),
        "solved": solved,
        "wall_s": wall,
        "threads": rayon::current_num_threads(),
        "keys": keys,
        "rows": rows,
    });
    let json_path = dir.join("sweep.json");
    qube_plant::files::write_file(&json_path, summary.to_string())
        .map_err(|e| io(&json_path, e.to_string()))?;
    let fig = args.plot.clone().unwrap_or_else(|| dir.join("family.png"));
    let members: Vec<Member> = pts
        .iter()
        .zip(&rows)
        .map(|(p, r)| Member {
            tr: &p.tr,
            label: keys
                .iter()
                .map(|k| {
                    let v = r.values[k].as_f64().unwrap_or(f64::NAN);
                    format!("{k}={}", qube_plant::limits::short(v))
                })
                .collect::<Vec<_>>()
                .join(" "),
        })
        .collect();
    plot_trajectories(&members, &fig, "qube fhocp --sweep")
        .map_err(|e| Failure::new(Code::Io, e))?;
    if args.json {
        println!("{summary}");
    } else {
        print!("{table}");
        println!(
            "{solved}/{} solved in {wall:.2} s wall; table {}, {}; figure {}",
            rows.len(),
            csv_path.display(),
            json_path.display(),
            fig.display()
        );
    }
    if solved == rows.len() {
        Ok(())
    } else {
        Err(Failure::new(
            Code::NotConverged,
            format!(
                "{} of {} sweep points ended without a solution (see {})",
                rows.len() - solved,
                rows.len(),
                csv_path.display()
            ),
        ))
    }
}

/// How a checked sequence drives the plant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CheckMode {
    /// The inputs replayed open loop (`[controller.swingup] kind = "replay"`).
    OpenLoop,
    /// Tracked by the LTV-MPC (`kind = "mpc"`, the base's MPC settings if it has them).
    MpcTracked,
}

/// One mode's result over the campaign.
#[derive(Debug, Clone, Serialize)]
pub struct CheckResult {
    pub mode: CheckMode,
    pub runs: u64,
    /// Runs that entered the catch window while the sequence ran (t_catch < idle + horizon).
    pub reached: u64,
    pub reached_rate: f64,
    pub reached_ci95: [f64; 2],
    /// Runs caught at any time (including by the recovery swing-up after the sequence).
    pub caught: u64,
    /// Runs counted successful by the campaign (caught, balancing at the end, no violation).
    pub successes: u64,
    pub success_ci95: [f64; 2],
    pub t_catch_p50_s: Option<f64>,
    pub t_catch_p90_s: Option<f64>,
    pub max_abs_theta_deg_p50: Option<f64>,
    pub max_abs_v_max: Option<f64>,
    pub wall_s: f64,
}

/// The campaign `c` with the swing-up slot of its base scenario driven by `traj` in `mode`.
fn campaign_for(c: &Campaign, traj: &Path, mode: CheckMode) -> Result<Campaign, String> {
    let mut s = c.base.scenario.clone();
    let file = std::path::absolute(traj).map_err(|e| format!("{}: {e}", traj.display()))?;
    s.controller.swingup = Some(match mode {
        CheckMode::OpenLoop => SwingUpSpec::Replay { file },
        CheckMode::MpcTracked => SwingUpSpec::Mpc(match &s.controller.swingup {
            Some(SwingUpSpec::Mpc(m)) => MpcSpec {
                file: Some(file),
                theta_ref: None,
                settings: m.settings.clone(),
            },
            _ => MpcSpec {
                file: Some(file),
                theta_ref: None,
                settings: toml::Table::new(),
            },
        }),
    });
    if let Some(p) = &s.plant.params {
        s.plant.params = Some(c.base.resolve(p));
    }
    let text = toml::to_string(&s).map_err(|e| format!("cannot serialise the scenario: {e}"))?;
    let base = ScenarioFile::from_str(&text, &c.base.path).map_err(|e| e.to_string())?;
    let mut out = c.clone();
    out.base = base;
    Ok(out)
}

/// `--check TRAJ --campaign FILE`: both modes over the campaign's runs, a table (or JSON).
pub fn check(
    traj: &Path,
    campaign_file: &Path,
    runs: Option<u64>,
    json: bool,
    quiet: bool,
) -> Result<(), Failure> {
    let tr = Trajectory::load(traj).map_err(|e| load_failure(&e))?;
    let mut c =
        Campaign::load(campaign_file).map_err(|e| Failure::new(Code::BadInput, e.to_string()))?;
    if let Some(n) = runs {
        if n == 0 {
            return Err(Failure::new(Code::Usage, "--runs: must be >= 1"));
        }
        c.spec.runs = n;
    }
    let stop = qube_runtime::runner::stop_on_signals()?;
    // A catch on the sequence's last tick or later is the hand-over after it ended (or the
    // recovery swing-up's), not the sequence reaching the window.
    let idle = c.base.scenario.supervisor.idle_s;
    let ts = c.base.design.Ts;
    let mut results = Vec::new();
    for mode in [CheckMode::OpenLoop, CheckMode::MpcTracked] {
        let cm = campaign_for(&c, traj, mode).map_err(|e| Failure::new(Code::BadInput, e))?;
        if !quiet {
            eprintln!(
                "check: {:?}, {} runs of {}",
                mode,
                cm.spec.runs,
                campaign_file.display()
            );
        }
        let t0 = Instant::now();
        let outs: Vec<RunOutcome> =
            campaign::run_range(&cm, 0..cm.spec.runs, &stop, &|_| {}).map_err(|e| e.to_string())?;
        if stop.load(Ordering::Relaxed) {
            let sig = qube_runtime::runner::stop_signal().unwrap_or(2);
            return Err(Failure::stopped_by(
                sig,
                format!("interrupted by signal {sig}: the check did not finish"),
            ));
        }
        let agg = campaign::aggregate(&cm.name(), cm.fingerprint, &outs, 0.0);
        let n = outs.len() as u64;
        let reached = outs
            .iter()
            .filter(|o| {
                o.t_catch_s
                    .is_some_and(|t| t < idle + tr.horizon() - 0.5 * ts)
            })
            .count() as u64;
        results.push(CheckResult {
            mode,
            runs: n,
            reached,
            reached_rate: reached as f64 / n.max(1) as f64,
            reached_ci95: campaign::report::wilson95(reached, n),
            caught: agg.caught,
            successes: agg.successes,
            success_ci95: agg.success_ci95,
            t_catch_p50_s: agg.t_catch_s.p50,
            t_catch_p90_s: agg.t_catch_s.p90,
            max_abs_theta_deg_p50: agg.max_abs_theta_deg.p50,
            max_abs_v_max: agg.max_abs_v.max,
            wall_s: t0.elapsed().as_secs_f64(),
        });
    }
    if json {
        println!(
            "{}",
            serde_json::json!({
                "trajectory": traj.display().to_string(),
                "campaign": campaign_file.display().to_string(),
                "horizon_s": tr.horizon(),
                "results": results,
            })
        );
    } else {
        println!(
            "{} over {} ({} runs each; catch window reached while the sequence runs, 95 % Wilson interval)",
            traj.display(),
            campaign_file.display(),
            c.spec.runs
        );
        println!(
            "{:<12} {:>22} {:>8} {:>22} {:>10} {:>10} {:>12}",
            "mode", "reached", "caught", "success", "t_catch50", "t_catch90", "max|th|50"
        );
        let pct = |k: u64, n: u64, ci: [f64; 2]| {
            format!(
                "{:.1} % [{:.1}, {:.1}]",
                100.0 * k as f64 / n.max(1) as f64,
                100.0 * ci[0],
                100.0 * ci[1]
            )
        };
        let s = |v: Option<f64>, unit: &str| v.map_or("-".into(), |v| format!("{v:.2}{unit}"));
        for r in &results {
            println!(
                "{:<12} {:>22} {:>8} {:>22} {:>10} {:>10} {:>12}",
                match r.mode {
                    CheckMode::OpenLoop => "open loop",
                    CheckMode::MpcTracked => "MPC-tracked",
                },
                pct(r.reached, r.runs, r.reached_ci95),
                r.caught,
                pct(r.successes, r.runs, r.success_ci95),
                s(r.t_catch_p50_s, " s"),
                s(r.t_catch_p90_s, " s"),
                s(r.max_abs_theta_deg_p50, " deg")
            );
        }
    }
    Ok(())
}
