//! The report's FHOCP: one SQP iteration's parts (interval sensitivities with the exact
//! Hessian, the QP) and the whole solve from the alpha-ramp cold start.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector4;
use qube_ocp::fhocp::{solve, solve_default, Init, Problem};
use qube_ocp::nlp::shooting::{eval_interval, IntervalWorkspace};
use qube_ocp::nlp::SqpSettings;
use qube_ocp::qp::ClarabelSolver;
use qube_plant::Params;

fn bench_fhocp(c: &mut Criterion) {
    let p = Problem::default();
    let ocp = p.ocp(&Params::default());
    let mut ws = IntervalWorkspace::new(ocp.spec.substeps);
    let x = Vector4::new(0.3, 2.2, -1.5, 6.0);
    let lam = Vector4::new(3.0, -20.0, 0.7, -1.1);
    c.bench_function("fhocp_interval_sens_first_order", |b| {
        b.iter(|| {
            eval_interval(
                &ocp.model,
                &ocp.spec,
                &ocp.stage_cost,
                black_box(&x),
                4.0,
                None,
                &mut ws,
            )
        })
    });
    c.bench_function("fhocp_interval_sens_exact_hessian", |b| {
        b.iter(|| {
            eval_interval(
                &ocp.model,
                &ocp.spec,
                &ocp.stage_cost,
                black_box(&x),
                4.0,
                Some(&lam),
                &mut ws,
            )
        })
    });
    // All 250 intervals with the exact Hessian = the sensitivity part of one SQP iteration.
    let xs = ocp.rollout(
        &(0..p.intervals)
            .map(|k| 5.0 * (k as f64 * 0.3).sin())
            .collect::<Vec<_>>(),
    );
    c.bench_function("fhocp_all_intervals_exact_hessian_n250", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for xk in xs.iter().take(p.intervals) {
                acc += eval_interval(
                    &ocp.model,
                    &ocp.spec,
                    &ocp.stage_cost,
                    xk,
                    1.0,
                    Some(&lam),
                    &mut ws,
                )
                .cost;
            }
            acc
        })
    });
    let mut g = c.benchmark_group("fhocp_solve");
    g.sample_size(10);
    g.bench_function("report_problem_ramp_clarabel", |b| {
        b.iter(|| {
            solve(
                &p,
                &Params::default(),
                &Init::Ramp,
                SqpSettings::default(),
                ClarabelSolver::default(),
                |_| {},
            )
            .unwrap()
        })
    });
    g.bench_function("report_problem_ramp_native_fallback", |b| {
        b.iter(|| {
            solve_default(
                &p,
                &Params::default(),
                &Init::Ramp,
                SqpSettings::default(),
                |_| {},
            )
            .unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench_fhocp);
criterion_main!(benches);
