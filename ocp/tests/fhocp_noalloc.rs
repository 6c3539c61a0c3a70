//! `Sqp::solve` does not allocate once its workspace and the QP backend's match the
//! horizon: a counting global allocator (this test binary only) sees zero allocations over
//! SQP iterations on the report's problem from the ramp (which include both the fast
//! Riccati path and the native QP solver for steps that leave an input bound).

use qube_ocp::fhocp::{initial_guess, Init, Problem};
use qube_ocp::nlp::{Sqp, SqpSettings};
use qube_ocp::qp::RiccatiIpm;
use qube_plant::Params;

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

#[test]
fn sqp_iterations_do_not_allocate() {
    let p = Problem::default();
    let ocp = p.ocp(&Params::default());
    let (x, u) = initial_guess(&p, &Init::Ramp).unwrap();
    let settings = SqpSettings {
        max_iter: 40,
        ..SqpSettings::default()
    };
    let mut sqp = Sqp::new(ocp, settings, RiccatiIpm::<4, 1>::new(p.intervals)).unwrap();
    sqp.set_guess(&x, &u, None).unwrap();
    let mut full_qp = 0;
    let mut fast = 0;
    let before = qube_testkit::thread_allocations();
    sqp.solve(|l| {
        if l.iter > 0 {
            if l.full_qp {
                full_qp += 1;
            } else {
                fast += 1;
            }
        }
    });
    let after = qube_testkit::thread_allocations();
    assert_eq!(after - before, 0, "allocations in Sqp::solve");
    // Both paths were exercised.
    assert!(full_qp > 0 && fast > 0, "full QP {full_qp}, fast {fast}");
}
