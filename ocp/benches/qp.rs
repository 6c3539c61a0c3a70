//! The QP backends on identical pendulum QPs (the report's FHOCP weights, linearised along a
//! swing): N = 20, 50, 100, 250, cold (no warm start) and warm (started from the solution of
//! the same QP with its inputs perturbed, as after one SQP / MPC step). Each backend runs at
//! its default settings; Clarabel ignores warm starts, so only its cold case is measured. The
//! active set's warm start keeps the perturbed solution's saturated inputs (those still at a
//! bound after the 0.05 V shift are clipped back onto it).
//!
//! The active set is fast only when the working set barely changes (the MPC's shifted warm
//! start); here the shift moves hundreds of inputs on and off the bounds. The figures:
//! `docs/benchmarks.md`, "Figures from the code comments".

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use qube_ocp::qp::{
    dense, examples, ClarabelSolver, OcpQp, OcpSolution, QpSolver, QpStatus, RiccatiActiveSet,
    RiccatiIpm,
};
use std::hint::black_box;

const HORIZONS: [usize; 4] = [20, 50, 100, 250];

/// The warm start: the solution of the QP with every input shifted by 0.05 V.
fn warm_start(qp: &OcpQp<4, 1>) -> OcpSolution<4, 1> {
    let n = qp.horizon();
    let mut sol = OcpSolution::new(n);
    let info = ClarabelSolver::default().solve(qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved);
    for u in sol.u.iter_mut() {
        u[0] += 0.05;
    }
    sol
}

fn bench_backend<S: QpSolver<4, 1>>(
    c: &mut Criterion,
    name: &str,
    mut make: impl FnMut(usize) -> S,
    warm: bool,
) {
    let mut group = c.benchmark_group(format!("qp/{name}/{}", if warm { "warm" } else { "cold" }));
    group.sample_size(if warm { 60 } else { 30 });
    for &n in &HORIZONS {
        let qp = examples::pendulum_qp(n, 10);
        let ws = warm_start(&qp);
        let mut solver = make(n);
        let mut sol = OcpSolution::new(n);
        let info = solver.solve(&qp, if warm { Some(&ws) } else { None }, &mut sol);
        assert_eq!(info.status, QpStatus::Solved, "{name} N={n}: {info:?}");
        eprintln!("{name} N={n} warm={warm}: {} iterations", info.iterations);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                let info = solver.solve(
                    black_box(&qp),
                    if warm { Some(&ws) } else { None },
                    &mut sol,
                );
                black_box(info.objective)
            })
        });
    }
    group.finish();
}

fn native(c: &mut Criterion) {
    bench_backend(c, "native", RiccatiIpm::<4, 1>::new, false);
    bench_backend(c, "native", RiccatiIpm::<4, 1>::new, true);
}

/// The active set: cold (zero start: nothing in the working set but what zero touches) and warm
/// (the perturbed solution: its inputs at the bounds start the working set).
fn active_set(c: &mut Criterion) {
    bench_backend(c, "active-set", RiccatiActiveSet::<4, 1>::new, false);
    bench_backend(c, "active-set", RiccatiActiveSet::<4, 1>::new, true);
}

fn clarabel(c: &mut Criterion) {
    bench_backend(c, "clarabel", |_| ClarabelSolver::default(), false);
}

/// The tests' dense KKT reference (equality constraints only, one LU of the whole KKT
/// matrix: 2258 x 2258 at N = 250).
fn dense_reference(c: &mut Criterion) {
    let mut group = c.benchmark_group("qp/dense-kkt-reference");
    group.sample_size(10);
    for n in [50, 250] {
        let qp = examples::pendulum_qp(n, 10);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| black_box(dense::solve_equality_only(black_box(&qp))))
        });
    }
    group.finish();
}

#[cfg(feature = "osqp")]
fn osqp(c: &mut Criterion) {
    use qube_ocp::qp::OsqpSolver;
    bench_backend(c, "osqp", |_| OsqpSolver::default(), false);
    bench_backend(c, "osqp", |_| OsqpSolver::default(), true);
}

#[cfg(not(feature = "osqp"))]
fn osqp(_: &mut Criterion) {}

criterion_group!(benches, native, active_set, clarabel, dense_reference, osqp);
criterion_main!(benches);
