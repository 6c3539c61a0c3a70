//! Aggregates of a campaign (success rate with a Wilson 95 % interval, quantiles, worst
//! cases, fallbacks and faults by kind), shard results and their merge, failure artefacts,
//! the summary table and plot.
//!
//! The aggregate is a pure function of the per-run outcomes sorted by index, so merging the
//! shards of a campaign gives exactly the unsharded aggregate (apart from `wall_s`).

use crate::exec::{execute, InjectedFault, RunOutcome};
use crate::spec::{Campaign, CampaignError, FaultKind};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// Wilson score interval for `k` successes in `n` trials at z = 1.96 (95 %).
pub fn wilson95(k: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054_f64;
    let n_f = n as f64;
    let p = k as f64 / n_f;
    let z2 = z * z;
    let den = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / den;
    let half = z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / den;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Nearest-rank quantiles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quantiles {
    /// Median (`None`: no values).
    pub p50: Option<f64>,
    /// 90th percentile.
    pub p90: Option<f64>,
    /// 99th percentile.
    pub p99: Option<f64>,
    /// Largest value.
    pub max: Option<f64>,
}

impl Quantiles {
    /// The quantiles of `v` (NaNs sort last).
    pub fn of(mut v: Vec<f64>) -> Self {
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| {
            if v.is_empty() {
                None
            } else {
                Some(qube_runtime::rt::percentile(&v, p))
            }
        };
        Quantiles {
            p50: q(50.0),
            p90: q(90.0),
            p99: q(99.0),
            max: v.last().copied(),
        }
    }
}

/// A kept failing run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Artefact {
    /// Index of the run.
    pub index: u64,
    /// Directory the artefact was written to.
    pub dir: String,
    /// The run's scenario (plant, initial state, simulator seed) as a scenario file.
    pub scenario: String,
    /// The run's MCAP log.
    pub log: String,
    /// `run.json`: the drawn plan and the outcome.
    pub run: String,
    /// Command that replays the run including its injected faults.
    pub replay: String,
    /// Why the run failed (the failed conditions, one phrase each).
    pub why: String,
    /// The logged re-run reproduced the campaign's run bit for bit (same trace hash).
    pub replay_identical: bool,
}

/// Worst runs by one measure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Worst {
    /// Index of the run.
    pub index: u64,
    /// The measure's value for it.
    pub value: f64,
}

/// Longest fault, in ticks, that still counts as transient (dropout, NaN, frozen count, late
/// solver): the issue's definition, equal to the default ride-through window of the runtime's
/// measurement validation (`[safety] ride_through_ticks`, 20 ms). A voltage pulse is always
/// transient.
pub const TRANSIENT_TICKS: u64 = 10;

/// Which faults a run got: none, only transient ones, or at least one persistent one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultClass {
    /// No injected fault.
    None,
    /// Every injected fault lasts at most [`TRANSIENT_TICKS`] or is a voltage pulse.
    Transient,
    /// At least one longer fault.
    Persistent,
}

impl FaultClass {
    /// Every class, in the order of the table.
    pub const ALL: [FaultClass; 3] = [
        FaultClass::None,
        FaultClass::Transient,
        FaultClass::Persistent,
    ];

    /// The class of a run's injected faults (as planned, whether or not they fired).
    pub fn of(faults: &[InjectedFault]) -> Self {
        if faults.is_empty() {
            FaultClass::None
        } else if faults
            .iter()
            .all(|f| f.kind == FaultKind::Voltage || f.ticks <= TRANSIENT_TICKS)
        {
            FaultClass::Transient
        } else {
            FaultClass::Persistent
        }
    }

    /// The class's name in the aggregate (`no_fault`, `transient`, `persistent`).
    pub fn as_str(self) -> &'static str {
        match self {
            FaultClass::None => "no_fault",
            FaultClass::Transient => "transient",
            FaultClass::Persistent => "persistent",
        }
    }
}

/// Success and safety of the runs of one [`FaultClass`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassStats {
    /// Runs of this class.
    pub runs: u64,
    /// Successful runs of this class.
    pub successes: u64,
    /// 0 when there are no runs.
    pub success_rate: f64,
    /// Wilson score interval ([0, 1] when there are no runs).
    pub success_ci95: [f64; 2],
    /// Runs of this class ending in a safe state without violation.
    pub safe_runs: u64,
    /// Runs of this class with any constraint violation.
    pub constraint_violations: u64,
    /// The failed runs by final state (`balanced` means caught and balancing but with a
    /// violation).
    pub failures: BTreeMap<String, u64>,
}

impl ClassStats {
    fn of<'a>(outs: impl Iterator<Item = &'a RunOutcome>) -> Self {
        let (mut n, mut k, mut safe, mut viol) = (0, 0, 0, 0);
        let mut failures = BTreeMap::new();
        for o in outs {
            n += 1;
            k += o.success as u64;
            safe += o.safe as u64;
            viol += (o.violation_ticks > 0) as u64;
            if !o.success {
                let why = match &o.latched_fault {
                    Some(f) => format!("latched:{f}"),
                    None => o.final_state.clone(),
                };
                *failures.entry(why).or_insert(0) += 1;
            }
        }
        ClassStats {
            runs: n,
            successes: k,
            success_rate: if n == 0 { 0.0 } else { k as f64 / n as f64 },
            success_ci95: wilson95(k, n),
            safe_runs: safe,
            constraint_violations: viol,
            failures,
        }
    }
}

/// The bound of [`Recovery::recaught_within`] \[s\] (issue 17: caught again within 3 s of
/// the fall).
pub const RECATCH_WITHIN_S: f64 = 3.0;

/// How the runs that fell recovered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    /// Runs with at least one fall.
    pub runs_fell: u64,
    /// Of those, runs handed to the stabiliser again after their first fall.
    pub recaught: u64,
    /// Of those, within [`RECATCH_WITHIN_S`] of the fall.
    pub recaught_within: u64,
    /// Time from the first fall to the next catch \[s\] of the runs caught again.
    pub recatch_s: Quantiles,
}

impl Recovery {
    fn of(outs: &[RunOutcome]) -> Option<Self> {
        let fell: Vec<&RunOutcome> = outs.iter().filter(|o| o.falls > 0).collect();
        if fell.is_empty() {
            return None;
        }
        let times: Vec<f64> = fell.iter().filter_map(|o| o.recatch_s).collect();
        Some(Recovery {
            runs_fell: fell.len() as u64,
            recaught: times.len() as u64,
            recaught_within: times.iter().filter(|t| **t <= RECATCH_WITHIN_S).count() as u64,
            recatch_s: Quantiles::of(times),
        })
    }
}

/// The campaign aggregate (`--json` prints it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    /// The campaign's name.
    pub campaign: String,
    /// FNV-1a of the campaign and base scenario texts (shards must agree on it).
    pub fingerprint: String,
    /// Runs aggregated.
    pub runs: u64,
    /// Successful runs (caught, balancing at the end, no fault latched, no violation).
    pub successes: u64,
    /// `successes / runs`.
    pub success_rate: f64,
    /// Wilson score 95 % interval of the success rate.
    pub success_ci95: [f64; 2],
    /// Success split by the class of the injected faults: `no_fault`, `transient`,
    /// `persistent` (see [`FaultClass`]); every class is present, possibly with 0 runs.
    pub by_fault_class: BTreeMap<String, ClassStats>,
    /// Runs ending balanced or with a latched fault, without violation.
    pub safe_runs: u64,
    /// Runs with any constraint violation.
    pub constraint_violations: u64,
    /// Ticks violating a constraint, over every run.
    pub violation_ticks: u64,
    /// Worst excess of |theta| over the trip angle without a trip \[deg\].
    pub worst_theta_excess_deg: f64,
    /// Largest |theta| of any run \[deg\] (including coasting after a trip).
    pub worst_abs_theta_deg: f64,
    /// Largest |theta| of any run while no fault was latched \[deg\].
    pub worst_abs_theta_deg_before_trip: f64,
    /// Largest |V| written by any run \[V\].
    pub worst_abs_v: f64,
    /// Runs that caught the pendulum.
    pub caught: u64,
    /// Catch times \[s\] of the runs that caught.
    pub t_catch_s: Quantiles,
    /// Per-run largest |theta| \[deg\].
    pub max_abs_theta_deg: Quantiles,
    /// Per-run largest |V| \[V\].
    pub max_abs_v: Quantiles,
    /// Falls over every run.
    pub falls: u64,
    /// The runs that fell and how they recovered (None when no run fell).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recovery: Option<Recovery>,
    /// Supervisor fallbacks by reason (count of events).
    pub fallbacks: BTreeMap<String, u64>,
    /// Injected faults by kind (runs that got one).
    pub faults: BTreeMap<String, u64>,
    /// How each kind of fault was handled: kind -> handling -> runs.
    pub fault_handling: BTreeMap<String, BTreeMap<String, u64>>,
    /// Injected-fault runs that did not end in a safe state.
    pub unsafe_fault_runs: u64,
    /// Latched safety faults by kind (runs).
    pub latched: BTreeMap<String, u64>,
    /// Final states (runs).
    pub final_states: BTreeMap<String, u64>,
    /// The runs with the largest |theta|.
    pub worst_theta: Vec<Worst>,
    /// The runs that caught slowest.
    pub slowest_catch: Vec<Worst>,
    /// The first failed runs' indices.
    pub failed_indices_first: Vec<u64>,
    /// Per-tick compute time over all runs (max of the per-run p99 / max) \[us\].
    pub tick_us_p99_max: f64,
    /// Largest per-tick compute time of any run \[us\].
    pub tick_us_max: f64,
    /// Wall time of the campaign \[s\].
    pub wall_s: f64,
    /// The kept failing runs.
    pub failures: Vec<Artefact>,
}

fn top(outs: &[RunOutcome], f: impl Fn(&RunOutcome) -> Option<f64>, n: usize) -> Vec<Worst> {
    let mut v: Vec<Worst> = outs
        .iter()
        .filter_map(|o| {
            f(o).map(|value| Worst {
                index: o.index,
                value,
            })
        })
        .collect();
    v.sort_by(|a, b| b.value.total_cmp(&a.value).then(a.index.cmp(&b.index)));
    v.truncate(n);
    v
}

/// Aggregate outcomes (any order; sorted by index here).
pub fn aggregate(c_name: &str, fingerprint: u64, outs: &[RunOutcome], wall_s: f64) -> Aggregate {
    let mut outs = outs.to_vec();
    outs.sort_by_key(|o| o.index);
    let n = outs.len() as u64;
    let k = outs.iter().filter(|o| o.success).count() as u64;
    let mut fallbacks = BTreeMap::new();
    let mut faults = BTreeMap::new();
    let mut handling: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
    let mut latched = BTreeMap::new();
    let mut finals = BTreeMap::new();
    let mut unsafe_fault = 0;
    for o in &outs {
        for (r, c) in &o.fallbacks {
            *fallbacks.entry(r.clone()).or_insert(0) += *c as u64;
        }
        for f in &o.faults {
            *faults.entry(f.kind.as_str().to_string()).or_insert(0) += 1;
            *handling
                .entry(f.kind.as_str().to_string())
                .or_default()
                .entry(f.handled.clone())
                .or_insert(0) += 1;
        }
        if !o.faults.is_empty() && !o.safe {
            unsafe_fault += 1;
        }
        if let Some(l) = &o.latched_fault {
            *latched.entry(l.clone()).or_insert(0) += 1;
        }
        *finals.entry(o.final_state.clone()).or_insert(0) += 1;
    }
    let maxf = |f: &dyn Fn(&RunOutcome) -> f64| outs.iter().map(f).fold(0.0, f64::max);
    Aggregate {
        campaign: c_name.to_string(),
        fingerprint: format!("{fingerprint:016x}"),
        runs: n,
        successes: k,
        success_rate: if n == 0 { 0.0 } else { k as f64 / n as f64 },
        success_ci95: wilson95(k, n),
        by_fault_class: FaultClass::ALL
            .into_iter()
            .map(|c| {
                let st = ClassStats::of(outs.iter().filter(|o| FaultClass::of(&o.faults) == c));
                (c.as_str().to_string(), st)
            })
            .collect(),
        safe_runs: outs.iter().filter(|o| o.safe).count() as u64,
        constraint_violations: outs.iter().filter(|o| o.violation_ticks > 0).count() as u64,
        violation_ticks: outs.iter().map(|o| o.violation_ticks).sum(),
        worst_theta_excess_deg: maxf(&|o| o.worst_theta_excess_deg),
        worst_abs_theta_deg: maxf(&|o| o.max_abs_theta_deg),
        worst_abs_theta_deg_before_trip: maxf(&|o| o.max_abs_theta_deg_before_trip),
        worst_abs_v: maxf(&|o| o.max_abs_v),
        caught: outs.iter().filter(|o| o.caught).count() as u64,
        t_catch_s: Quantiles::of(outs.iter().filter_map(|o| o.t_catch_s).collect()),
        max_abs_theta_deg: Quantiles::of(outs.iter().map(|o| o.max_abs_theta_deg).collect()),
        max_abs_v: Quantiles::of(outs.iter().map(|o| o.max_abs_v).collect()),
        falls: outs.iter().map(|o| o.falls as u64).sum(),
        recovery: Recovery::of(&outs),
        fallbacks,
        faults,
        fault_handling: handling,
        unsafe_fault_runs: unsafe_fault,
        latched,
        final_states: finals,
        worst_theta: top(&outs, |o| Some(o.max_abs_theta_deg_before_trip), 5),
        slowest_catch: top(&outs, |o| o.t_catch_s, 5),
        failed_indices_first: outs
            .iter()
            .filter(|o| !o.success)
            .take(20)
            .map(|o| o.index)
            .collect(),
        tick_us_p99_max: maxf(&|o| o.tick_us_p99),
        tick_us_max: maxf(&|o| o.tick_us_max),
        wall_s,
        failures: Vec::new(),
    }
}

impl Aggregate {
    /// Equal apart from wall-clock fields (wall time, tick timing) and the artefact list.
    pub fn same_results(&self, o: &Aggregate) -> bool {
        let strip = |a: &Aggregate| {
            let mut a = a.clone();
            a.wall_s = 0.0;
            a.tick_us_max = 0.0;
            a.tick_us_p99_max = 0.0;
            a.failures.clear();
            a
        };
        strip(self) == strip(o)
    }

    /// The human-readable table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let o = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
        let _ = writeln!(s, "campaign                 {}", self.campaign);
        let _ = writeln!(s, "runs                     {}", self.runs);
        let _ = writeln!(
            s,
            "success_rate             {:.4}  (95% CI {:.4} .. {:.4}; {} runs)",
            self.success_rate, self.success_ci95[0], self.success_ci95[1], self.successes
        );
        for c in FaultClass::ALL {
            if let Some(st) = self.by_fault_class.get(c.as_str()) {
                let _ = writeln!(
                    s,
                    "  {:<22} {:.4}  (95% CI {:.4} .. {:.4}; {}/{} runs, {} safe)",
                    c.as_str(),
                    st.success_rate,
                    st.success_ci95[0],
                    st.success_ci95[1],
                    st.successes,
                    st.runs,
                    st.safe_runs
                );
                if !st.failures.is_empty() {
                    let _ = writeln!(s, "    failures {:?}", st.failures);
                }
            }
        }
        let _ = writeln!(s, "safe_runs                {}", self.safe_runs);
        let _ = writeln!(
            s,
            "constraint_violations    {} runs ({} ticks, worst theta excess {:.2} deg)",
            self.constraint_violations, self.violation_ticks, self.worst_theta_excess_deg
        );
        let _ = writeln!(
            s,
            "worst_abs_theta_deg      {:.2} (before any trip {:.2})",
            self.worst_abs_theta_deg, self.worst_abs_theta_deg_before_trip
        );
        let _ = writeln!(s, "worst_abs_v              {:.3}", self.worst_abs_v);
        let _ = writeln!(s, "caught                   {}", self.caught);
        let q = |name: &str, q: &Quantiles, s: &mut String| {
            let _ = writeln!(
                s,
                "{name:<24} p50 {}  p90 {}  p99 {}  max {}",
                o(q.p50),
                o(q.p90),
                o(q.p99),
                o(q.max)
            );
        };
        q("t_catch_s", &self.t_catch_s, &mut s);
        q("max_abs_theta_deg", &self.max_abs_theta_deg, &mut s);
        q("max_abs_v", &self.max_abs_v, &mut s);
        let _ = writeln!(s, "falls                    {}", self.falls);
        if let Some(r) = &self.recovery {
            let _ = writeln!(
                s,
                "recovery                 {} runs fell, {} caught again, {} within {} s",
                r.runs_fell, r.recaught, r.recaught_within, RECATCH_WITHIN_S
            );
            q("recatch_s", &r.recatch_s, &mut s);
        }
        let _ = writeln!(s, "final_states             {:?}", self.final_states);
        let _ = writeln!(s, "latched_faults           {:?}", self.latched);
        let _ = writeln!(s, "fallbacks                {:?}", self.fallbacks);
        let _ = writeln!(
            s,
            "faults injected          {:?} ({} fault runs not safe)",
            self.faults, self.unsafe_fault_runs
        );
        for (k, h) in &self.fault_handling {
            for (how, n) in h {
                let _ = writeln!(s, "  {k:<15} {n:>6}  {how}");
            }
        }
        let w: Vec<String> = self
            .worst_theta
            .iter()
            .map(|w| format!("#{} {:.1}", w.index, w.value))
            .collect();
        let _ = writeln!(s, "worst |theta| runs       {}", w.join(", "));
        let w: Vec<String> = self
            .slowest_catch
            .iter()
            .map(|w| format!("#{} {:.2} s", w.index, w.value))
            .collect();
        let _ = writeln!(s, "slowest catches          {}", w.join(", "));
        let _ = writeln!(
            s,
            "tick_us                  max p99 {:.1}  max {:.1}",
            self.tick_us_p99_max, self.tick_us_max
        );
        let _ = writeln!(s, "wall_s                   {:.2}", self.wall_s);
        let _ = writeln!(s, "failures kept            {}", self.failures.len());
        for a in &self.failures {
            let _ = writeln!(
                s,
                "  #{:<7} {}  {}  (replay identical: {})",
                a.index, a.why, a.dir, a.replay_identical
            );
        }
        s
    }
}

/// What one shard (or an unsharded run) writes: enough to merge into the full aggregate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardResult {
    /// The campaign's name.
    pub campaign: String,
    /// The campaign file, as given.
    pub campaign_file: String,
    /// FNV-1a of the campaign and base scenario texts (merging checks it).
    pub fingerprint: String,
    /// Runs of the whole campaign (all shards).
    pub runs_total: u64,
    /// `[i, n]`, or None for an unsharded run.
    pub shard: Option<[u64; 2]>,
    /// Wall time of this shard \[s\].
    pub wall_s: f64,
    /// Every run of this shard.
    pub outcomes: Vec<RunOutcome>,
    /// The failing runs this shard kept.
    pub failures: Vec<Artefact>,
}

/// A shard result that cannot be read, written or merged.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    /// The file is not a shard result's JSON.
    #[error("{}: not a shard result: {message}", file.display())]
    Parse {
        /// The shard result file.
        file: PathBuf,
        /// The JSON error.
        message: String,
    },
    /// The directory of the file could not be created.
    #[error("{}: cannot create the directory: {source}", dir.display())]
    CreateDir {
        /// The directory.
        dir: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The shard result could not be encoded.
    #[error(transparent)]
    Encode(#[from] serde_json::Error),
    /// The file could not be written.
    #[error(transparent)]
    Write(#[from] qube_plant::files::WriteError),
    /// [`merge`] was given nothing.
    #[error("merge: no shard results given")]
    NoShards,
    /// A shard of another campaign (or of another run count) than the first.
    #[error("merge: shard {shard:?} of {file} (fingerprint {fingerprint}) is not from the same campaign as {first_file} ({first_fingerprint})")]
    Foreign {
        /// The shard's `[index, count]`.
        shard: Option<[u64; 2]>,
        /// Its campaign file.
        file: String,
        /// Its fingerprint.
        fingerprint: String,
        /// The first shard's campaign file.
        first_file: String,
        /// The first shard's fingerprint.
        first_fingerprint: String,
    },
    /// A run in two shards.
    #[error("merge: run {0} appears in two shards")]
    Overlap(u64),
}

impl ShardResult {
    /// Read a shard result (JSON).
    pub fn load(path: &Path) -> Result<Self, ShardError> {
        let t = qube_plant::files::read_text(path, qube_plant::files::JSON_LIMIT)?;
        serde_json::from_str(&t).map_err(|e| ShardError::Parse {
            file: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Write the shard result as JSON (the parent directory is created).
    pub fn save(&self, path: &Path) -> Result<(), ShardError> {
        if let Some(d) = path.parent() {
            if !d.as_os_str().is_empty() {
                std::fs::create_dir_all(d).map_err(|source| ShardError::CreateDir {
                    dir: d.to_path_buf(),
                    source,
                })?;
            }
        }
        let t = serde_json::to_string(self)?;
        Ok(qube_plant::files::write_file(path, t)?)
    }
}

/// Merge shard results of one campaign into its aggregate. Errors on shards of different
/// campaigns and on overlapping indices; `wall_s` is the sum of the shards' wall times.
/// The runs of the campaign that none of `shards` holds (by index, at most `limit` of them)
/// and their count: a merge of 1 shard of 2 is not the campaign's aggregate.
pub fn missing_runs(shards: &[ShardResult], limit: usize) -> (u64, Vec<u64>) {
    let total = shards.iter().map(|s| s.runs_total).max().unwrap_or(0);
    let seen: std::collections::BTreeSet<u64> = shards
        .iter()
        .flat_map(|s| s.outcomes.iter().map(|o| o.index))
        .filter(|&i| i < total)
        .collect();
    let missing = total - seen.len() as u64;
    let first = (0..total)
        .filter(|i| !seen.contains(i))
        .take(limit)
        .collect();
    (missing, first)
}

/// The aggregate of the shards of one campaign: checks they share the fingerprint, cover
/// every run once, then aggregates as one unsharded run would (identical result).
pub fn merge(shards: &[ShardResult]) -> Result<Aggregate, ShardError> {
    let first = shards.first().ok_or(ShardError::NoShards)?;
    let mut outs = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    let mut wall = 0.0;
    let mut failures = Vec::new();
    for s in shards {
        if s.fingerprint != first.fingerprint || s.runs_total != first.runs_total {
            return Err(ShardError::Foreign {
                shard: s.shard,
                file: s.campaign_file.clone(),
                fingerprint: s.fingerprint.clone(),
                first_file: first.campaign_file.clone(),
                first_fingerprint: first.fingerprint.clone(),
            });
        }
        for o in &s.outcomes {
            if !seen.insert(o.index) {
                return Err(ShardError::Overlap(o.index));
            }
        }
        outs.extend(s.outcomes.iter().cloned());
        failures.extend(s.failures.iter().cloned());
        wall += s.wall_s;
    }
    let fp = u64::from_str_radix(&first.fingerprint, 16).unwrap_or(0);
    let mut a = aggregate(&first.campaign, fp, &outs, wall);
    failures.sort_by_key(|f| f.index);
    a.failures = failures;
    Ok(a)
}

/// Re-run up to `max` failing runs (unsafe ones first, then by index) with an MCAP log and
/// keep them in `out/run_<index>/`: `scenario.toml`, `run.mcap`, `run.json`.
pub fn keep_failures(
    c: &Campaign,
    outs: &[RunOutcome],
    out: &Path,
    max: usize,
) -> Result<Vec<Artefact>, CampaignError> {
    let mut fails: Vec<&RunOutcome> = outs.iter().filter(|o| !o.success).collect();
    fails.sort_by_key(|o| (o.safe, o.index));
    fails.truncate(max);
    let stop = AtomicBool::new(false);
    let io = |p: &Path, e: std::io::Error| CampaignError::Io {
        file: p.display().to_string(),
        message: e.to_string(),
    };
    let mut arts = Vec::new();
    for o in fails {
        let dir = out.join(format!("run_{}", o.index));
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let log = dir.join("run.mcap");
        let plan = c.plan(o.index);
        let e = execute(c, &plan, Some(&log), &stop)?;
        let sc = dir.join("scenario.toml");
        std::fs::write(&sc, &e.scenario.text).map_err(|er| io(&sc, er))?;
        let why = if o.violation_ticks > 0 {
            format!("constraint violation ({} ticks)", o.violation_ticks)
        } else if let Some(f) = &o.latched_fault {
            format!("fault latched: {f}")
        } else if !o.caught {
            "not caught".to_string()
        } else {
            format!("ended {}", o.final_state)
        };
        let replay = format!(
            "qube run --from-campaign {} --index {}",
            c.path.display(),
            o.index
        );
        let rj = dir.join("run.json");
        let body = serde_json::json!({
            "campaign": c.path.display().to_string(),
            "campaign_seed": c.spec.seed,
            "index": o.index,
            "replay": replay,
            "plan": plan,
            "outcome": o,
        });
        std::fs::write(&rj, serde_json::to_string_pretty(&body).unwrap_or_default())
            .map_err(|er| io(&rj, er))?;
        arts.push(Artefact {
            index: o.index,
            dir: dir.display().to_string(),
            scenario: sc.display().to_string(),
            log: log.display().to_string(),
            run: rj.display().to_string(),
            replay,
            why,
            replay_identical: e.outcome.trace_hash == o.trace_hash,
        });
    }
    Ok(arts)
}

/// Default output directory of a campaign: `out/campaigns/<name>`.
pub fn default_out(c: &Campaign) -> PathBuf {
    PathBuf::from("out").join("campaigns").join(c.name())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fault(kind: FaultKind, ticks: u64) -> InjectedFault {
        InjectedFault {
            kind,
            t_s: 1.0,
            ticks,
            fired_ticks: ticks,
            handled: "none -> balanced".into(),
        }
    }

    fn run(index: u64, success: bool, faults: Vec<InjectedFault>) -> RunOutcome {
        RunOutcome {
            index,
            success,
            safe: true,
            caught: true,
            t_catch_s: Some(1.0),
            final_state: if success { "balanced" } else { "fault_latched" }.into(),
            latched_fault: (!success).then(|| "stale_measurement".to_string()),
            max_abs_theta_deg: 10.0,
            max_abs_theta_deg_before_trip: 10.0,
            max_abs_v: 5.0,
            violation_ticks: 0,
            worst_theta_excess_deg: 0.0,
            worst_v_excess: 0.0,
            falls: 0,
            recatch_s: None,
            faults,
            fallbacks: BTreeMap::new(),
            tick_us_p99: 1.0,
            tick_us_max: 2.0,
            trace_hash: index,
        }
    }

    #[test]
    fn fault_classes_follow_the_issue_definition() {
        use FaultKind::*;
        assert_eq!(FaultClass::of(&[]), FaultClass::None);
        for k in [Dropout, StuckEncoder, Nan, SolverTimeout] {
            assert_eq!(FaultClass::of(&[fault(k, 10)]), FaultClass::Transient);
            assert_eq!(FaultClass::of(&[fault(k, 11)]), FaultClass::Persistent);
        }
        // A voltage pulse is transient whatever its length; one long fault makes the run
        // persistent.
        assert_eq!(
            FaultClass::of(&[fault(Voltage, 50), fault(Nan, 2)]),
            FaultClass::Transient
        );
        assert_eq!(
            FaultClass::of(&[fault(Voltage, 5), fault(StuckEncoder, 200)]),
            FaultClass::Persistent
        );
    }

    #[test]
    fn aggregate_splits_success_by_fault_class_with_wilson_intervals() {
        let mut outs = Vec::new();
        for i in 0..10 {
            outs.push(run(i, i != 0, vec![]));
        }
        for i in 10..14 {
            outs.push(run(i, i < 13, vec![fault(FaultKind::Nan, 2)]));
        }
        outs.push(run(14, false, vec![fault(FaultKind::StuckEncoder, 300)]));
        let a = aggregate("t", 0, &outs, 0.0);
        let c = &a.by_fault_class;
        assert_eq!(c.len(), 3);
        let none = &c["no_fault"];
        assert_eq!((none.runs, none.successes), (10, 9));
        assert_eq!(none.success_ci95, wilson95(9, 10));
        assert_eq!(none.failures["latched:stale_measurement"], 1);
        assert_eq!((c["transient"].runs, c["transient"].successes), (4, 3));
        let p = &c["persistent"];
        assert_eq!((p.runs, p.successes, p.success_rate), (1, 0, 0.0));
        // The classes partition the runs.
        let total: u64 = c.values().map(|s| s.runs).sum();
        assert_eq!(total, a.runs);
        let t = a.table();
        assert!(t.contains("transient") && t.contains("persistent"), "{t}");
        // An empty class reports its interval as [0, 1].
        let a = aggregate("t", 0, &outs[..10], 0.0);
        assert_eq!(a.by_fault_class["persistent"].runs, 0);
        assert_eq!(a.by_fault_class["persistent"].success_ci95, [0.0, 1.0]);
    }
}
