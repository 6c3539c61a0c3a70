//! A family of the report's swing-up (`qube fhocp --sweep`): the 5 x 5 grid of `mp` x `Km`
//! at +-10 % of the report's values, the full section-12 problem (5 s, 250 intervals, 2 ms
//! RK4) at every point:
//! - `sweep_5x5/warm_parallel_2_threads`: [`qube_ocp::fhocp::sweep::solve_grid`] on a rayon
//!   pool of 2 threads (the centre cold, the rest in generations, each point warm from a solved
//!   neighbour);
//! - `sweep_5x5/warm_1_thread`: the same on one thread (the warm starts' share of the
//!   speed-up without the parallelism's; the grid is the same on any number of threads);
//! - `sweep_5x5/cold_sequential`: every point solved cold (alpha ramp, horizon continuation)
//!   one after the other on one thread.
//!
//! Wall time (criterion's default clock): the speed-up of the first over the last is what a
//! user waits less. Every point must end `Solved` (the bench panics otherwise); the SQP
//! iterations per point and the largest cost difference to the cold solves are printed once.
//! Figures in `docs/benchmarks.md`.

use criterion::{criterion_group, criterion_main, Criterion};
use qube_ocp::fhocp::sweep::{parse_axes, solve_grid, Axis};
use qube_ocp::fhocp::{solve_default, Init, Problem};
use qube_ocp::nlp::{SqpSettings, SqpStatus};
use qube_plant::Params;
use std::time::Duration;

fn axes(p: &Problem, pa: &Params) -> Vec<Axis> {
    let spec = |k: &str, v: f64| format!("{k}={}:{}:5", 0.9 * v, 1.1 * v);
    parse_axes(&[spec("mp", pa.mp), spec("Km", pa.Km)], p, pa).unwrap()
}

fn cold_sequential(p: &Problem, pa: &Params, axes: &[Axis]) -> Vec<(SqpStatus, usize, f64)> {
    let mut out = Vec::new();
    for &mp in &axes[0].values {
        for &km in &axes[1].values {
            let q = Params { mp, Km: km, ..*pa };
            let tr = solve_default(p, &q, &Init::Ramp, SqpSettings::default(), |_| {}).unwrap();
            out.push((tr.status, tr.iterations, tr.cost));
        }
    }
    out
}

fn bench(c: &mut Criterion) {
    let (p, pa) = (Problem::default(), Params::default());
    let axes = axes(&p, &pa);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let warm = pool
        .install(|| solve_grid(&p, &pa, &axes, &Init::Ramp, SqpSettings::default()))
        .unwrap();
    assert!(warm.iter().all(|q| q.tr.status == SqpStatus::Solved));
    let cold = cold_sequential(&p, &pa, &axes);
    assert!(
        cold.iter().all(|(s, _, _)| *s == SqpStatus::Solved),
        "{cold:?}"
    );
    // The grid's order is the cold loop's (mp outer, Km inner).
    let warm_pts: Vec<_> = warm.iter().filter(|q| q.warm_from.is_some()).collect();
    let wi: usize = warm_pts.iter().map(|q| q.tr.iterations).sum();
    let ci: usize = cold.iter().map(|(_, i, _)| i).sum();
    let fallbacks = warm.iter().filter(|q| q.cold_fallback).count();
    // Cost of every point against its cold solve: relative difference, positive = warm worse.
    let rel: Vec<f64> = warm
        .iter()
        .zip(&cold)
        .map(|(q, (_, _, cc))| (q.tr.cost - cc) / cc)
        .collect();
    for (q, r) in warm.iter().zip(&rel) {
        println!(
            "sweep_5x5: point {:?} from {:?}: {} iterations, cost {:.6}, vs cold {r:+.2e}",
            q.index, q.warm_from, q.tr.iterations, q.tr.cost
        );
    }
    let worse = rel.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let better = rel.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "sweep_5x5: 25/25 Solved both ways; SQP iterations per point: warm {:.1} over the {} warm points (max {}; centre cold {}; cold fallbacks {fallbacks}), cold {:.1}",
        wi as f64 / warm_pts.len() as f64,
        warm_pts.len(),
        warm_pts.iter().map(|q| q.tr.iterations).max().unwrap_or(0),
        warm.iter().find(|q| q.warm_from.is_none()).map_or(0, |q| q.tr.iterations),
        ci as f64 / cold.len() as f64,
    );
    println!(
        "sweep_5x5: cost warm vs cold, relative: max {worse:+.3e} (warm higher), min {better:+.3e} (warm lower)"
    );
    let mut g = c.benchmark_group("sweep_5x5");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(20));
    g.bench_function("warm_parallel_2_threads", |b| {
        b.iter(|| {
            pool.install(|| solve_grid(&p, &pa, &axes, &Init::Ramp, SqpSettings::default()))
                .unwrap()
        })
    });
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    g.bench_function("warm_1_thread", |b| {
        b.iter(|| {
            one.install(|| solve_grid(&p, &pa, &axes, &Init::Ramp, SqpSettings::default()))
                .unwrap()
        })
    });
    g.bench_function("cold_sequential", |b| {
        b.iter(|| cold_sequential(&p, &pa, &axes))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
