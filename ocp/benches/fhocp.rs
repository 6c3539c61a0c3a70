//! The report's FHOCP: the whole solve from each cold start (alpha ramp, zero; default
//! settings, single-threaded) and one SQP iteration's parts at a mid-solve iterate
//! (interval sensitivities with the exact Hessian, the equality-constrained Riccati step, the
//! QP backend on the same subproblem, one whole iteration).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector4;
use qube_ocp::fhocp::{initial_guess, solve_default, Init, NativeWithFallback, Problem};
use qube_ocp::nlp::shooting::{eval_interval, IntervalWorkspace};
use qube_ocp::nlp::{Sqp, SqpSettings};
use qube_ocp::qp::{
    ClarabelLdl, ClarabelSettings, ClarabelSolver, OcpSolution, QpSolver, QpStatus, RiccatiIpm,
};
use qube_plant::Params;

fn bench_fhocp(c: &mut Criterion) {
    let p = Problem::default();
    let params = Params::default();
    let ocp = p.ocp(&params);
    let mut ws = IntervalWorkspace::new(ocp.spec.substeps);
    let x = Vector4::new(0.3, 2.2, -1.5, 6.0);
    let lam = Vector4::new(3.0, -20.0, 0.7, -1.1);
    for (name, lam) in [("first_order", None), ("exact_hessian", Some(&lam))] {
        c.bench_function(&format!("fhocp_interval_sens_{name}"), |b| {
            b.iter(|| {
                eval_interval(
                    &ocp.model,
                    &ocp.spec,
                    &ocp.stage_cost,
                    black_box(&x),
                    4.0,
                    lam,
                    &mut ws,
                )
            })
        });
    }

    // A mid-solve iterate: 20 SQP iterations on the full horizon from the ramp.
    let (x0, u0) = initial_guess(&p, &Init::Ramp).unwrap();
    let sqp_with = |max_iter| {
        Sqp::new(
            ocp.clone(),
            SqpSettings {
                max_iter,
                ..SqpSettings::default()
            },
            NativeWithFallback::new(p.intervals),
        )
        .unwrap()
    };
    let mut sqp = sqp_with(20);
    sqp.set_guess(&x0, &u0, None).unwrap();
    sqp.solve(|_| {});
    let (xm, um, lm) = (sqp.x().to_vec(), sqp.u().to_vec(), sqp.lam().to_vec());
    c.bench_function("fhocp_iter_linearize_n250", |b| b.iter(|| sqp.linearize()));
    sqp.linearize();
    c.bench_function("fhocp_iter_equality_step_n250", |b| {
        b.iter(|| sqp.equality_step())
    });
    let (delta, _) = sqp.equality_step().unwrap();
    let qp = sqp.subproblem(delta).clone();
    let mut ipm = RiccatiIpm::<4, 1>::new(p.intervals);
    let mut sol = OcpSolution::new(p.intervals);
    c.bench_function("fhocp_iter_qp_riccati_ipm_n250", |b| {
        b.iter(|| ipm.solve(black_box(&qp), None, &mut sol))
    });
    // Clarabel on the same subproblem with each of its sparse LDL backends (faer only with
    // the `clarabel-faer` feature).
    let ldls = [
        ("qdldl", ClarabelLdl::Qdldl),
        #[cfg(feature = "clarabel-faer")]
        ("faer", ClarabelLdl::Faer),
    ];
    for (name, ldl) in ldls {
        let mut cl = ClarabelSolver::new(ClarabelSettings {
            ldl,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(cl.solve(&qp, None, &mut sol).status, QpStatus::Solved);
        c.bench_function(&format!("fhocp_iter_qp_clarabel_{name}_n250"), |b| {
            b.iter(|| cl.solve(black_box(&qp), None, &mut sol))
        });
    }
    let mut one = sqp_with(1);
    c.bench_function("fhocp_one_sqp_iteration_n250", |b| {
        b.iter(|| {
            one.set_guess(&xm, &um, Some(&lm)).unwrap();
            one.solve(|_| {})
        })
    });

    let mut g = c.benchmark_group("fhocp_solve");
    g.sample_size(10);
    for (name, init) in [("cold_ramp", Init::Ramp), ("cold_zero", Init::Zero)] {
        g.bench_function(name, |b| {
            b.iter(|| solve_default(&p, &params, &init, SqpSettings::default(), |_| {}).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench_fhocp);
criterion_main!(benches);
