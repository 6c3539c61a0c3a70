//! `RiccatiIpm::solve` does not allocate once its workspace matches the horizon: a counting
//! global allocator (this test binary only) sees zero allocations across cold and warm solves.

use qube_ocp::qp::{
    examples, ActiveSetSettings, OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, RiccatiActiveSet,
    RiccatiIpm, RiccatiSettings,
};
use std::time::Duration;

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

/// A cold solve, then a warm one from its solution followed by `after_warm` (on the same
/// warm start); the statuses and the allocations counted across each (cold, warm).
fn cold_then_warm<S: QpSolver<4, 1>>(
    solver: &mut S,
    qp: &OcpQp<4, 1>,
    mut after_warm: impl FnMut(&mut S, &OcpSolution<4, 1>, &mut OcpSolution<4, 1>) -> Option<QpInfo>,
) -> ([QpInfo; 2], Option<QpInfo>, usize, usize) {
    let n = qp.horizon();
    let mut sol = OcpSolution::new(n);
    let mut warm = OcpSolution::new(n);
    let before = qube_testkit::thread_allocations();
    let cold = solver.solve(qp, None, &mut sol);
    let after_cold = qube_testkit::thread_allocations();
    // (A derived `clone_from` allocates: copy element-wise.)
    warm.x.copy_from_slice(&sol.x);
    warm.u.copy_from_slice(&sol.u);
    warm.lam.copy_from_slice(&sol.lam);
    let mid = qube_testkit::thread_allocations();
    let hot = solver.solve(qp, Some(&warm), &mut sol);
    let extra = after_warm(solver, &warm, &mut sol);
    let end = qube_testkit::thread_allocations();
    ([cold, hot], extra, after_cold - before, end - mid)
}

#[test]
fn solve_does_not_allocate() {
    for &n in &[50usize, 250] {
        let qp = examples::pendulum_qp(n, 5);
        let settings = RiccatiSettings::builder()
            .time_limit(Some(Duration::from_secs(10)))
            .build()
            .unwrap();
        let mut solver = RiccatiIpm::<4, 1>::with_settings(n, settings).unwrap();
        let ([cold, hot], _, cold_allocs, warm_allocs) =
            cold_then_warm(&mut solver, &qp, |_, _, _| None);
        assert_eq!(cold.status, QpStatus::Solved);
        assert_eq!(hot.status, QpStatus::Solved);
        assert_eq!(cold_allocs, 0, "cold solve allocated (N={n})");
        assert_eq!(warm_allocs, 0, "warm solve allocated (N={n})");
    }
    // The active set: cold, warm, and the real-time split (prepare, then solve).
    for &n in &[50usize, 250] {
        let qp = examples::pendulum_qp(n, 5);
        let settings = ActiveSetSettings {
            time_limit: Some(Duration::from_secs(10)),
            ..Default::default()
        };
        let mut solver = RiccatiActiveSet::<4, 1>::with_settings(n, settings).unwrap();
        let ([cold, hot], split, cold_allocs, warm_allocs) =
            cold_then_warm(&mut solver, &qp, |solver, warm, sol| {
                solver.prepare(&qp, Some(warm));
                Some(solver.solve(&qp, Some(warm), sol))
            });
        let split = split.expect("the split solve ran");
        assert_eq!(cold.status, QpStatus::Solved);
        assert_eq!(hot.status, QpStatus::Solved);
        assert_eq!(split.status, QpStatus::Solved);
        assert!(
            cold.iterations > 1,
            "the cold solve should change the working set"
        );
        assert_eq!(cold_allocs, 0, "active set: cold solve allocated (N={n})");
        assert_eq!(warm_allocs, 0, "active set: warm solve allocated (N={n})");
    }
    // Sanity check of the counter itself: a Vec allocates.
    let before = qube_testkit::thread_allocations();
    let v: Vec<u64> = Vec::with_capacity(16);
    std::hint::black_box(&v);
    assert!(qube_testkit::thread_allocations() > before);
}
