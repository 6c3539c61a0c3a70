//! `qube-campaign`: constraint-satisfaction campaigns: thousands of randomised closed-loop runs of a scenario
//! in simulated time, in parallel, with injected faults, to show before touching hardware
//! that a controller stack keeps |V| <= 10 V and |theta| <= 120 deg and catches the pendulum.
//!
//! * [`spec`]: the campaign file (base scenario, distributions, faults), per-run draws keyed
//!   by `(seed, index)`;
//! * [`fault`]: fault injection as wrappers (device, simulator disturbance, measurement hook,
//!   controller), so the runtime's own safety layer and supervisor handle the faults;
//! * [`exec`]: one run -> [`RunOutcome`]; a range of runs on the rayon pool;
//! * [`report`]: aggregate (Wilson interval, success by fault class, quantiles, worst cases),
//!   shards and merge,
//!   failure artefacts and the table (the summary figure is drawn by the CLI,
//!   `src/figures/campaign.rs`).
//!
//! Typical use (what `qube campaign` does; here the first 4 of the shipped swing-up
//! campaign's 1000 runs): every run keeps `|V| <= 10 V`, and a run is reproducible from its
//! index alone (same trace hash when run again).
//! ```
//! use qube_campaign::{self as campaign, Campaign};
//! let c = Campaign::load("../scenarios/campaigns/swingup_energy.toml".as_ref()).unwrap();
//! let stop = std::sync::atomic::AtomicBool::new(false);
//! let outs = campaign::run_range(&c, 0..4, &stop, &|_| {}).unwrap();
//! let agg = campaign::aggregate(&c.name(), c.fingerprint, &outs, 0.0);
//! assert_eq!(agg.runs, 4);
//! assert!(agg.worst_abs_v <= 10.0 + 1e-9);
//! let again = campaign::run_range(&c, 2..3, &stop, &|_| {}).unwrap();
//! let first = outs.iter().find(|o| o.index == 2).unwrap();
//! assert_eq!(again[0].trace_hash, first.trace_hash);
//! println!("{}", agg.table());
//! ```

#![warn(missing_docs)]
// `!(x > 0.0)` is deliberate in validation code: it rejects NaN as well.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod exec;
pub mod fault;
pub mod report;
pub mod spec;

pub use exec::{
    execute, execute_with, run_range, run_range_with, shard_range, Executed, HookError,
    InjectedFault, RunOutcome, StackHook,
};
pub use report::{
    aggregate, keep_failures, merge, wilson95, Aggregate, Artefact, ClassStats, FaultClass,
    Quantiles, ShardError, ShardResult, TRANSIENT_TICKS,
};
pub use spec::{run_rng, Campaign, CampaignError, CampaignSpec, Dist, FaultKind, RunPlan};
