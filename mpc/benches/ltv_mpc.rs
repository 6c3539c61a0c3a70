//! LTV-MPC speed.
//!
//! 1. `ltv_tick/*`: one full real-time-iteration tick (feedback: insert the estimate, solve;
//!    preparation: shift, linearise with exact RK4 sensitivities, rebuild the QP, solver
//!    preparation) with N = 50 on the 2 ms grid, along a closed-loop swing-up (mismatched
//!    plant tracking the swing-up reference). Solvers: the default chain (warm-started active
//!    set, then IPM, then Clarabel), the IPM-first chain (IPM, then Clarabel), the bare IPM
//!    and the bare active set. Besides criterion's estimate, the bench prints the per-tick
//!    distribution (p50, p90, p99, max) over the whole swing-up, since the tail is what matters
//!    for a 2 ms deadline, with the QP iterations and the fallbacks by reason. The default
//!    linearisation (the shifted Jacobian refresh, `JacobianRefresh::Shifted`) and the exact
//!    one of every stage at every tick (`every_tick`) side by side.
//! 2. `qp_backend/*`: native IPM / active set / Clarabel / OSQP (feature `osqp`) on identical
//!    QPs captured along the same swing-up, N = 20, 50, 100. The QPs are in deviations from
//!    the nominal, so the active set's zero start is the MPC's warm start (the nominal's
//!    saturated inputs are its start working set); the others start cold.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::Vector4;
use qube_mpc::ltv::FallbackReason;
use qube_mpc::ltv::{
    BudgetedSolver, JacobianRefresh, LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory,
    Reference, TickOutcome,
};
use qube_ocp::qp::{ClarabelSolver, OcpQp, OcpSolution, QpSolver, RiccatiActiveSet, RiccatiIpm};
use qube_plant::integrate::{step, steps_sens};
use qube_plant::{Method, Model, Params, State};
use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::time::{Duration, Instant};

const TS: f64 = 2e-3;

/// The swing-up reference of the tests (`mpc/tests/common`): energy pumping with the arm
/// acceleration commanded through the design model, LQR within 20 deg of upright.
fn swing_up_reference(duration: f64) -> (Vec<f64>, Vec<State>, Vec<f64>) {
    let m = Model::new(&Params::default());
    let s = steps_sens(
        &m,
        Method::Rk4,
        &Vector4::new(0.0, PI, 0.0, 0.0),
        0.0,
        TS,
        1,
    );
    let q = nalgebra::Matrix4::from_diagonal(&Vector4::new(1.0 / 45.0, 0.5, 0.01, 1.0 / 3.0)) * TS;
    let k = qube_mpc::ltv::dare(&s.a, &s.b, &q, TS).unwrap().k;
    let e_up = m.upright_energy();
    let (vmax, ke, kc) = (8.0, 60.0, 80.0);
    let wrap = |a: f64| a - 2.0 * PI * ((a + PI) / (2.0 * PI)).floor();
    let mut x = Vector4::zeros();
    let (mut t, mut xs, mut us) = (Vec::new(), Vec::new(), Vec::new());
    let mut caught = false;
    for i in 0..=(duration / TS).round() as usize {
        caught |= wrap(x[1] - PI).abs() < 20f64.to_radians();
        let u = if caught {
            let e = Vector4::new(x[0], wrap(x[1] - PI), x[2], x[3]);
            (-(k * e)[0]).clamp(-vmax, vmax)
        } else {
            let s = (x[3] * x[1].cos()).signum();
            let a = (-ke * 20.0 * (e_up - m.pendulum_energy(&x)) / e_up * s).clamp(-ke, ke)
                - kc * x[0]
                - 0.5 * kc.sqrt() * x[2];
            let f0 = m.f(&x, 0.0)[2];
            ((a - f0) / (m.f(&x, 1.0)[2] - f0)).clamp(-vmax, vmax)
        };
        t.push(i as f64 * TS);
        xs.push(x);
        us.push(u);
        x = step(&m, Method::Rk4, &x, u, TS);
    }
    (t, xs, us)
}

fn mismatched_model() -> Model {
    let mut p = Params::default();
    p.mp *= 1.1;
    p.Jp *= 1.1;
    p.Br *= 1.1;
    p.Ks *= 1.1;
    Model::new(&p)
}

fn reference() -> Reference {
    let (t, x, u) = swing_up_reference(3.0);
    let m = Model::new(&Params::default());
    Reference::Trajectory(RefTrajectory::new(&m, &t, &x, &u).unwrap())
}

/// The closed-loop estimates of a swing-up (mismatched plant, exact state), recorded once so
/// every timed tick sees the same sequence.
fn closed_loop_estimates(settings: LtvSettings, ticks: usize) -> Vec<State> {
    let m = Model::new(&Params::default());
    let mut mpc = LtvMpc::new(
        m,
        settings,
        reference(),
        NativeWithRescue::new(settings.horizon),
    )
    .unwrap();
    let plant = mismatched_model();
    let mut x = Vector4::zeros();
    mpc.reset(0.0, &x).unwrap();
    let mut out = Vec::with_capacity(ticks);
    for _ in 0..ticks {
        out.push(x);
        let u = mpc.feedback(&x).input().unwrap_or(0.0);
        x = step(&plant, Method::Rk4, &x, u, TS);
        mpc.prepare();
    }
    out
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Time every tick of `runs` passes over the swing-up and print the distribution. Returns the
/// controller (for the solver's counters).
fn tick_distribution<S: BudgetedSolver>(
    label: &str,
    mut mpc: LtvMpc<S>,
    est: &[State],
    runs: usize,
) -> LtvMpc<S> {
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    let mut times = Vec::with_capacity(est.len() * runs);
    let mut prep = Vec::with_capacity(est.len() * runs);
    let mut fb = Vec::with_capacity(est.len() * runs);
    let mut fallbacks = 0;
    let mut iters = 0;
    let mut max_iters = 0;
    for _ in 0..runs {
        mpc.reset(0.0, &est[0]).unwrap();
        mpc.prepare();
        for x in est {
            let t0 = Instant::now();
            let o = mpc.feedback(x);
            let t1 = Instant::now();
            mpc.prepare();
            let t2 = Instant::now();
            times.push(t2 - t0);
            fb.push(t1 - t0);
            prep.push(t2 - t1);
            match o {
                TickOutcome::Solved { iterations, .. } => {
                    iters += iterations;
                    max_iters = max_iters.max(iterations);
                }
                TickOutcome::Fallback { reason } => {
                    fallbacks += 1;
                    let r: FallbackReason = reason;
                    *reasons.entry(format!("{r:?}")).or_default() += 1;
                }
            }
        }
    }
    times.sort();
    prep.sort();
    fb.sort();
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    println!(
        "{label}: preparation (shift + linearise + build) p50 {:.1} us, p99 {:.1} us; feedback (QP solve) p50 {:.1} us, p99 {:.1} us",
        us(percentile(&prep, 0.5)),
        us(percentile(&prep, 0.99)),
        us(percentile(&fb, 0.5)),
        us(percentile(&fb, 0.99)),
    );
    println!(
        "{label}: {} ticks: p50 {:.1} us, p90 {:.1} us, p99 {:.1} us, max {:.1} us; mean QP iterations {:.1} (max {max_iters}); fallbacks {fallbacks}",
        times.len(),
        us(percentile(&times, 0.5)),
        us(percentile(&times, 0.9)),
        us(percentile(&times, 0.99)),
        us(*times.last().unwrap()),
        iters as f64 / (times.len() - fallbacks).max(1) as f64,
    );
    if !reasons.is_empty() {
        println!("{label}: fallbacks by reason {reasons:?}");
    }
    let c = mpc.jacobian_counts();
    println!(
        "{label}: stage sensitivities recomputed {} of {} ({:.1} %)",
        c.refreshed,
        c.stages,
        100.0 * c.refreshed as f64 / c.stages.max(1) as f64
    );
    mpc
}

fn bench_tick(c: &mut Criterion) {
    let m = Model::new(&Params::default());
    let settings = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    let est = closed_loop_estimates(settings, 1500);
    let chain = tick_distribution(
        "ltv_tick N=50 x 2 ms, active set + IPM + Clarabel (default)",
        LtvMpc::new(m, settings, reference(), NativeWithRescue::new(50)).unwrap(),
        &est,
        3,
    );
    println!(
        "  (chain: IPM took over {} times, Clarabel rescued {} times)",
        chain.solver().ipm_rescues(),
        chain.solver().rescues()
    );
    let every = LtvSettings {
        jacobian_refresh: JacobianRefresh::EveryTick,
        ..settings
    };
    tick_distribution(
        "ltv_tick N=50 x 2 ms, default chain, every_tick Jacobians",
        LtvMpc::new(m, every, reference(), NativeWithRescue::new(50)).unwrap(),
        &est,
        3,
    );
    tick_distribution(
        "ltv_tick N=50 x 2 ms, active set alone",
        LtvMpc::new(m, settings, reference(), RiccatiActiveSet::new(50)).unwrap(),
        &est,
        3,
    );
    let chain = tick_distribution(
        "ltv_tick N=50 x 2 ms, IPM + Clarabel",
        LtvMpc::new(m, settings, reference(), NativeWithRescue::ipm_first(50)).unwrap(),
        &est,
        3,
    );
    println!(
        "  (chain: Clarabel rescued {} times)",
        chain.solver().rescues()
    );
    tick_distribution(
        "ltv_tick N=50 x 2 ms, IPM alone",
        LtvMpc::new(m, settings, reference(), RiccatiIpm::new(50)).unwrap(),
        &est,
        3,
    );
    // Stress: |V| <= 5 V against the 8 V reference, theta bound 50 deg, no catch-set check:
    // the inputs saturate in long arcs and the theta bound binds, so the working set changes
    // from tick to tick (the bench's default swing-up rarely saturates).
    let stress = LtvSettings {
        realtime: false,
        vsat: 5.0,
        theta_max: 50f64.to_radians(),
        max_alpha_error: None,
        ..Default::default()
    };
    let est_s = closed_loop_estimates(stress, 1500);
    let chain = tick_distribution(
        "ltv_tick N=50 x 2 ms, |V| <= 5 V stress, active set + IPM + Clarabel (default)",
        LtvMpc::new(m, stress, reference(), NativeWithRescue::new(50)).unwrap(),
        &est_s,
        3,
    );
    println!(
        "  (chain: IPM took over {} times, Clarabel rescued {} times)",
        chain.solver().ipm_rescues(),
        chain.solver().rescues()
    );
    tick_distribution(
        "ltv_tick N=50 x 2 ms, |V| <= 5 V stress, IPM alone",
        LtvMpc::new(m, stress, reference(), RiccatiIpm::new(50)).unwrap(),
        &est_s,
        3,
    );
    let coarse = LtvSettings {
        realtime: false,
        stage_ticks: 5,
        horizon: 40,
        ..Default::default()
    };
    let est_c = closed_loop_estimates(coarse, 1500);
    tick_distribution(
        "ltv_tick N=40 x 10 ms, active set + IPM + Clarabel (default)",
        LtvMpc::new(m, coarse, reference(), NativeWithRescue::new(40)).unwrap(),
        &est_c,
        3,
    );
    tick_distribution(
        "ltv_tick N=40 x 10 ms, IPM alone",
        LtvMpc::new(m, coarse, reference(), RiccatiIpm::new(40)).unwrap(),
        &est_c,
        3,
    );

    // the swing-up campaign's controller (scenarios/swingup_mpc.toml): 25 stages of 4 ms,
    // one RK4 step a stage
    let grid4 = LtvSettings {
        realtime: false,
        stage_ticks: 2,
        stage_steps: Some(1),
        horizon: 25,
        ..Default::default()
    };
    let est_4 = closed_loop_estimates(grid4, 1500);

    let mut g = c.benchmark_group("ltv_tick");
    for (id, name, s, e) in [
        ("default", "n50_2ms", settings, &est),
        ("every_tick", "n50_2ms", every, &est),
        ("default", "n25_4ms_1step", grid4, &est_4),
        ("default", "n40_10ms", coarse, &est_c),
    ] {
        let mut mpc = LtvMpc::new(m, s, reference(), NativeWithRescue::new(s.horizon)).unwrap();
        g.bench_function(BenchmarkId::new(id, name), |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                let mut i = 0usize;
                mpc.reset(0.0, &e[0]).unwrap();
                mpc.prepare();
                for _ in 0..iters {
                    if i == e.len() {
                        i = 0;
                        mpc.reset(0.0, &e[0]).unwrap();
                        mpc.prepare();
                    }
                    let t0 = Instant::now();
                    black_box(mpc.feedback(&e[i]));
                    mpc.prepare();
                    total += t0.elapsed();
                    i += 1;
                }
                total
            })
        });
    }
    g.finish();
}

/// QPs captured every 25 ticks along the closed-loop swing-up, with horizon `n` on the 2 ms grid.
fn captured_qps(n: usize) -> Vec<OcpQp<4, 1>> {
    let m = Model::new(&Params::default());
    let s = LtvSettings {
        realtime: false,
        horizon: n,
        ..Default::default()
    };
    let est = closed_loop_estimates(s, 1500);
    let mut mpc = LtvMpc::new(m, s, reference(), NativeWithRescue::new(n)).unwrap();
    mpc.reset(0.0, &est[0]).unwrap();
    let mut qps = Vec::new();
    for (i, x) in est.iter().enumerate() {
        mpc.feedback(x);
        if i % 25 == 0 {
            qps.push(mpc.qp().clone());
        }
        mpc.prepare();
    }
    qps
}

fn bench_backends(c: &mut Criterion) {
    let mut g = c.benchmark_group("qp_backend");
    g.sample_size(20);
    for n in [20, 50, 100] {
        let qps = captured_qps(n);
        let mut sol = OcpSolution::new(n);
        let mut run = |name: &str, solver: &mut dyn QpSolver<4, 1>| {
            // per-QP distribution over the captured set
            let (mut unsolved, mut iters) = (0, 0);
            let mut times: Vec<Duration> = qps
                .iter()
                .map(|qp| {
                    let t0 = Instant::now();
                    let info = solver.solve(qp, None, &mut sol);
                    let t = t0.elapsed();
                    iters += info.iterations;
                    unsolved += usize::from(info.status != qube_ocp::qp::QpStatus::Solved);
                    t
                })
                .collect();
            times.sort();
            println!(
                "qp_backend {name} N={n}: {} QPs: p50 {:.1} us, p99 {:.1} us, max {:.1} us; mean iterations {:.1}; not solved {unsolved}",
                times.len(),
                percentile(&times, 0.5).as_secs_f64() * 1e6,
                percentile(&times, 0.99).as_secs_f64() * 1e6,
                times.last().unwrap().as_secs_f64() * 1e6,
                iters as f64 / qps.len() as f64,
            );
            g.bench_function(BenchmarkId::new(name.to_string(), n), |b| {
                let mut i = 0;
                b.iter(|| {
                    i = (i + 1) % qps.len();
                    black_box(solver.solve(&qps[i], None, &mut sol))
                })
            });
        };
        run("native", &mut RiccatiIpm::<4, 1>::new(n));
        run("active-set", &mut RiccatiActiveSet::<4, 1>::new(n));
        run("clarabel", &mut ClarabelSolver::default());
        #[cfg(feature = "osqp")]
        run("osqp", &mut qube_ocp::qp::OsqpSolver::default());
    }
    g.finish();
}

criterion_group!(benches, bench_tick, bench_backends);
criterion_main!(benches);
