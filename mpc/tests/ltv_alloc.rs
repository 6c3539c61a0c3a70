//! The per-tick path (prepare + feedback) allocates nothing: a counting global allocator over
//! many warm ticks along a swing-up reference, on the 2 ms grid and on a coarse grid, with the
//! native IPM and with the default chain (active set first, its `prepare` included).

mod common;
use common::*;
use qube_mpc::ltv::{
    BudgetedSolver, LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference,
};
use qube_ocp::qp::RiccatiIpm;
use qube_plant::{Model, Params};

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

#[test]
fn prepare_and_feedback_do_not_allocate() {
    let r = swing_up_reference(3.0);
    let m = Model::new(&Params::default());
    let tr = RefTrajectory::new(&m, &r.t, &r.x, &r.u).unwrap();
    for (ticks, n) in [(1, 50), (5, 40)] {
        // realtime: the time-limit path (Instant) is exercised too
        let s = LtvSettings {
            stage_ticks: ticks,
            horizon: n,
            ..Default::default()
        };
        let ipm = LtvMpc::new(m, s, Reference::Trajectory(tr.clone()), RiccatiIpm::new(n)).unwrap();
        check_ticks(ipm, &r, ticks, n);
        let chain = LtvMpc::new(
            m,
            s,
            Reference::Trajectory(tr.clone()),
            NativeWithRescue::new(n),
        )
        .unwrap();
        check_ticks(chain, &r, ticks, n);
    }
}

fn check_ticks<S: BudgetedSolver>(mut mpc: LtvMpc<S>, r: &SwingRef, ticks: usize, n: usize) {
    {
        mpc.reset(0.0, &r.x[0]).unwrap();
        // warm up: the first solves may size lazily
        for i in 0..20 {
            mpc.feedback(&r.x[i]);
            mpc.prepare();
        }
        let before = qube_testkit::thread_allocations();
        for i in 20..400 {
            let x = r.x[i] + nalgebra::Vector4::new(1e-3, -2e-3, 0.01, -0.02);
            let _ = std::hint::black_box(mpc.feedback(&x));
            mpc.prepare();
        }
        // a NaN tick too
        let _ = mpc.feedback(&nalgebra::Vector4::new(f64::NAN, 0.0, 0.0, 0.0));
        mpc.prepare();
        let after = qube_testkit::thread_allocations();
        assert_eq!(
            after - before,
            0,
            "{} allocations in 380 ticks (stage_ticks {ticks}, N {n}, {})",
            after - before,
            mpc.solver().name()
        );
    }
}
