//! Per-run cost of a campaign run: `scenarios/campaigns/swingup_energy.toml` (10 s energy
//! swing-up + LQR + Kalman, 5000 ticks with 4 RK4 substeps each, faults as drawn),
//! `swingup_mpc.toml` (10 s FHOCP swing-up tracked by the LTV-MPC, N = 50, then the LQR), and
//! one run of the balance campaign. Each iteration runs the next of the campaign's first 64
//! runs, so the figure is the mean over a fixed mix of draws and faults. The whole-campaign
//! CPU time is `runs x per-run`; the wall time on `T` idle cores is that over `T`
//! (`docs/benchmarks.md`).

use criterion::{criterion_group, criterion_main, Criterion};
use qube_campaign::{execute, Campaign};
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn load(name: &str) -> Campaign {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios/campaigns")
        .join(name);
    Campaign::load(&p).expect("shipped campaign loads")
}

fn bench(c: &mut Criterion) {
    let stop = AtomicBool::new(false);
    let mut g = c.benchmark_group("campaign_run");
    g.sample_size(20);
    for name in [
        "swingup_energy.toml",
        "swingup_mpc.toml",
        "balance_kalman_lqr.toml",
    ] {
        let camp = load(name);
        let mut i = 0u64;
        g.bench_function(name, |b| {
            b.iter(|| {
                let plan = camp.plan(i % 64);
                i += 1;
                execute(&camp, &plan, None, &stop)
                    .expect("run")
                    .outcome
                    .trace_hash
            })
        });
    }
    // The fixed per-run setup (gain design, estimator construction, buffers) alone.
    let camp = load("swingup_energy.toml");
    g.bench_function("setup_only", |b| {
        b.iter(|| {
            let sf = camp.scenario_for(&camp.plan(0), false);
            let (e, _) = sf.build_estimators().expect("estimators");
            let c = sf.build_controllers().expect("controllers");
            (e.name().len(), c.stabiliser.is_some())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
