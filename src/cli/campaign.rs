//! `qube campaign FILE [--runs N] [--threads N] [--shard I/N] [--out DIR] [--keep N] [--json]
//! [--quiet]`: run a constraint-satisfaction campaign (see `scenarios/campaigns/README.md`);
//! `qube campaign merge A.json B.json ...`: combine shard results into the aggregate.

use crate::cli::exit::{Code, Failure};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use qube_campaign::{self as campaign, Aggregate, Campaign, RunOutcome, ShardResult};
use qube_runtime::runner::RunResult;
use qube_runtime::scenario::ScenarioFile;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct CampaignArgs {
    #[command(subcommand)]
    pub command: Option<CampaignCommand>,
    /// Campaign file (TOML).
    pub file: Option<PathBuf>,
    /// Override the number of runs.
    #[arg(long, value_parser = super::flags::runs)]
    pub runs: Option<u64>,
    /// Worker threads (default: all cores).
    #[arg(long, value_parser = super::flags::threads)]
    pub threads: Option<usize>,
    /// Run only shard I of N (0-based), e.g. `--shard 0/4`; writes a shard result JSON.
    #[arg(long)]
    pub shard: Option<String>,
    /// Output directory (default: out/campaigns/NAME, the campaign's name).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Failing runs kept as artefacts (default: the campaign's `keep_failures`).
    #[arg(long, value_parser = super::flags::keep)]
    pub keep: Option<usize>,
    /// Print the aggregate as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Subcommand)]
pub enum CampaignCommand {
    /// Combine shard result JSON files into the campaign's aggregate.
    Merge {
        /// Shard results (`shard_I_of_N.json`).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Print the aggregate as JSON.
        #[arg(long)]
        json: bool,
        /// Also write the merged aggregate here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn parse_shard(s: &str) -> Result<(u64, u64), String> {
    let bad = || format!("--shard: expected I/N with 0 <= I < N, got `{s}`");
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let i: u64 = i.trim().parse().map_err(|_| bad())?;
    let n: u64 = n.trim().parse().map_err(|_| bad())?;
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

fn print(a: &Aggregate, json: bool) -> Result<(), String> {
    if json {
        println!("{}", serde_json::to_string(a).map_err(|e| e.to_string())?);
    } else {
        print!("{}", a.table());
    }
    Ok(())
}

/// `merge` exits [`Code::Partial`] without an aggregate when runs of the campaign are in none
/// of the shards given.
pub fn run(a: CampaignArgs) -> Result<(), Failure> {
    if let Some(CampaignCommand::Merge { files, json, out }) = a.command {
        let shards = files
            .iter()
            .map(|f| ShardResult::load(f))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| Failure::new(Code::BadInput, e.to_string()))?;
        let agg =
            campaign::merge(&shards).map_err(|e| Failure::new(Code::BadInput, e.to_string()))?;
        let (missing, first) = campaign::report::missing_runs(&shards, 5);
        if missing > 0 {
            return Err(Failure::new(
                Code::Partial,
                format!(
                    "merge: {missing} of the campaign's {} runs are in none of the {} shard(s) given (first missing: {first:?}); no aggregate of a partial campaign: give every shard",
                    agg.runs + missing,
                    shards.len()
                ),
            ));
        }
        if let Some(o) = out {
            let t = serde_json::to_string_pretty(&agg).map_err(|e| e.to_string())?;
            qube_plant::files::write_file(&o, t)
                .map_err(|e| Failure::new(Code::Io, e.to_string()))?;
        }
        return Ok(print(&agg, json)?);
    }
    run_campaign(a)
}

fn run_campaign(a: CampaignArgs) -> Result<(), Failure> {
    let file = a.file.ok_or(Failure::new(
        Code::Usage,
        "give a campaign file (or `merge FILES...`)",
    ))?;
    let mut c = Campaign::load(&file).map_err(|e| crate::cli::exit::load_failure(&e))?;
    if let Some(n) = a.runs {
        if n == 0 {
            return Err("--runs: must be >= 1".into());
        }
        c.spec.runs = n;
    }
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    let threads = match a.threads {
        Some(0) => return Err("--threads: must be >= 1".into()),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| format!("cannot start {threads} threads: {e}"))?;
    let out = a.out.unwrap_or_else(|| campaign::report::default_out(&c));
    let range = campaign::shard_range(c.spec.runs, shard);
    let n = range.end - range.start;
    let pb = ProgressBar::with_draw_target(
        Some(n),
        if a.quiet || !std::io::stderr().is_terminal() {
            ProgressDrawTarget::hidden()
        } else {
            ProgressDrawTarget::stderr()
        },
    );
    pb.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} runs  {per_sec}  ETA {eta}  failures {msg}",
        )
        .map_err(|e| e.to_string())?,
    );
    pb.set_message("0");
    let failures = AtomicU64::new(0);
    let stop = qube_runtime::runner::stop_on_signals()?;
    let t0 = Instant::now();
    let progress = |ok: bool| {
        if !ok {
            let f = failures.fetch_add(1, Ordering::Relaxed) + 1;
            pb.set_message(f.to_string());
        }
        pb.inc(1);
    };
    let outs: Vec<RunOutcome> = pool
        .install(|| campaign::run_range(&c, range, &stop, &progress))
        .map_err(|e| e.to_string())?;
    pb.finish_and_clear();
    if stop.load(Ordering::Relaxed) {
        let sig = qube_runtime::runner::stop_signal().unwrap_or(2);
        return Err(Failure::stopped_by(
            sig,
            format!("interrupted by signal {sig}: the campaign did not finish"),
        ));
    }
    let wall = t0.elapsed().as_secs_f64();
    let keep = a.keep.unwrap_or(c.spec.keep_failures);
    let arts = campaign::keep_failures(&c, &outs, &out, keep).map_err(|e| e.to_string())?;
    let mut agg = campaign::aggregate(&c.name(), c.fingerprint, &outs, wall);
    agg.failures = arts.clone();
    let sr = ShardResult {
        campaign: c.name(),
        campaign_file: c.path.display().to_string(),
        fingerprint: format!("{:016x}", c.fingerprint),
        runs_total: c.spec.runs,
        shard: shard.map(|(i, n)| [i, n]),
        wall_s: wall,
        outcomes: outs.clone(),
        failures: arts,
    };
    let name = match shard {
        Some((i, n)) => format!("shard_{i}_of_{n}.json"),
        None => "result.json".to_string(),
    };
    sr.save(&out.join(name)).map_err(|e| e.to_string())?;
    if shard.is_none() {
        let t = serde_json::to_string_pretty(&agg).map_err(|e| e.to_string())?;
        let p = out.join("aggregate.json");
        qube_plant::files::write_file(&p, t).map_err(|e| e.to_string())?;
        crate::figures::campaign::plot_summary(&agg, &outs, &out.join("summary.png"))?;
    }
    Ok(print(&agg, a.json)?)
}

/// `qube run --from-campaign FILE --index I`: run `I` of the campaign alone, with its faults,
/// logged to `log`; bit for bit the run of the campaign (same trace hash).
pub fn replay(
    file: &Path,
    index: u64,
    log: &Path,
) -> Result<(ScenarioFile, RunResult, RunOutcome), String> {
    // Any index is a well-defined run (a campaign run with `--runs N` beyond the file's count
    // replays the same way).
    let c = Campaign::load(file).map_err(|e| e.to_string())?;
    let stop = qube_runtime::runner::stop_on_signals().map_err(|e| e.to_string())?;
    let plan = c.plan(index);
    let e = campaign::execute(&c, &plan, Some(log), &stop).map_err(|e| e.to_string())?;
    Ok((e.scenario, e.result, e.outcome))
}
