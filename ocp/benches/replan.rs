//! Re-plans of `qube_ocp::fhocp::replan` (the 2 s re-planning problem, native Riccati IPM,
//! one thread), one solve per criterion iteration cycling through a fixed seeded set of
//! states, and each solve's own time collected so that the distribution over states
//! (median, p99, max) is printed after each benchmark:
//! - `replan_warm_near_plan`: the plan from rest shifted to a time uniform in [0, 1.8] s,
//!   its state perturbed by up to 10 deg in each angle and 1 rad/s in each rate;
//! - `replan_cold_arbitrary`: `|theta| <= 90 deg`, any alpha, `|rates| <= 10 rad/s`, from
//!   the plan library (the seed plan and 48 anchor plans).
//!
//! Criterion measures each solve's thread CPU time (`CLOCK_THREAD_CPUTIME_ID`), and the
//! printed distributions give wall and CPU time. Why CPU time: on a machine shared with
//! other work (the figures in `docs/benchmarks.md` were taken at a load of 9-12 on 2 CPUs)
//! the wall time is mostly waiting for a CPU, which a planner thread on a lab PC does not.
//! Every solve must be `Solved` (the bench panics otherwise). The 1000-state sweeps are
//! `examples/replan_sweep.rs`.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector4;
use qube_ocp::fhocp::library::anchor_states;
use qube_ocp::fhocp::{Problem, ReplanSettings, ReplanStatus, Replanner, Request, Start};
use qube_plant::{Params, State};
use qube_testkit::replan_states;
use rand::{Rng, SeedableRng};
use std::time::{Duration, Instant};

const STATES: usize = 200;

fn thread_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec for the call to write.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// One timed solve: (wall, thread CPU).
fn timed(f: impl FnOnce()) -> (Duration, Duration) {
    let (w, c) = (Instant::now(), thread_cpu());
    f();
    (w.elapsed(), thread_cpu() - c)
}

fn print_distribution(name: &str, times: Vec<(Duration, Duration)>) {
    for (what, mut d) in [
        ("wall", times.iter().map(|t| t.0).collect::<Vec<_>>()),
        ("cpu", times.iter().map(|t| t.1).collect()),
    ] {
        d.sort();
        let n = d.len();
        let q = |p: f64| d[((n as f64 * p).ceil() as usize).clamp(1, n) - 1].as_secs_f64() * 1e3;
        println!(
            "{name}: {n} solves, {what}: median {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            q(0.5),
            q(0.9),
            q(0.99),
            q(1.0)
        );
    }
}

fn bench_replan(c: &mut Criterion) {
    let params = Params::default();
    let mut rp = Replanner::new(&Problem::replanning(), &params, ReplanSettings::default())
        .expect("the seed plan solves");
    let mut plan = rp.new_plan();
    let o = rp.replan(&Request::new(Vector4::zeros(), Start::Library), &mut plan);
    assert_eq!(o.status, ReplanStatus::Solved);
    let mut out = rp.new_plan();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let warm: Vec<(f64, State)> = (0..STATES)
        .map(|_| {
            let te = rng.random_range(0.0..1.8);
            let d = Vector4::from(replan_states::perturbation(&mut rng));
            (te, Vector4::from(plan.state_at(te)) + d)
        })
        .collect();
    let mut times = Vec::new();
    let mut i = 0;
    c.bench_function("replan_warm_near_plan", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let (te, x0) = warm[i % STATES];
                i += 1;
                let start = Start::Shifted {
                    plan: &plan,
                    elapsed: te,
                };
                let mut o = None;
                let d = timed(|| o = Some(rp.replan(&Request::new(x0, start), &mut out)));
                let o = o.unwrap();
                assert_eq!(o.status, ReplanStatus::Solved, "{x0:?}: {o:?}");
                total += d.1;
                times.push(d);
            }
            total
        })
    });
    print_distribution("replan_warm_near_plan", std::mem::take(&mut times));

    rp.extend_library(&anchor_states(48, 90f64.to_radians(), 10.0));
    let cold: Vec<State> = (0..STATES)
        .map(|_| State::from(replan_states::arbitrary_state(&mut rng)))
        .collect();
    let mut g = c.benchmark_group("replan_cold");
    g.sample_size(20);
    let mut i = 0;
    g.bench_function("replan_cold_arbitrary", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let x0 = cold[i % STATES];
                i += 1;
                let mut o = None;
                let d = timed(|| o = Some(rp.replan(&Request::new(x0, Start::Library), &mut out)));
                let o = o.unwrap();
                assert_eq!(o.status, ReplanStatus::Solved, "{x0:?}: {o:?}");
                total += d.1;
                times.push(d);
            }
            total
        })
    });
    g.finish();
    print_distribution("replan_cold_arbitrary", times);
}

criterion_group!(benches, bench_replan);
criterion_main!(benches);
