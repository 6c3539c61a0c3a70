//! `Replanner::replan` does not allocate after setup: warm re-plans from perturbed states
//! with the current plan shifted (horizon kept, native QP solver) under a counting global
//! allocator (this test binary only).

use nalgebra::Vector4;
use qube_ocp::fhocp::{Problem, ReplanSettings, ReplanStatus, Replanner, Request, Start};
use qube_plant::Params;

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

#[test]
fn warm_replans_do_not_allocate() {
    let mut rp = Replanner::new(
        &Problem::replanning(),
        &Params::default(),
        ReplanSettings::default(),
    )
    .unwrap();
    let mut plan = rp.new_plan();
    let o = rp.replan(&Request::new(Vector4::zeros(), Start::Library), &mut plan);
    assert_eq!(o.status, ReplanStatus::Solved);
    let mut out = rp.new_plan();
    let states: Vec<(f64, Vector4<f64>)> = (0..6)
        .map(|i| {
            let te = 0.2 + 0.25 * i as f64;
            let x = Vector4::from(plan.state_at(te));
            let s = if i % 2 == 0 { 1.0 } else { -1.0 };
            (te, x + Vector4::new(0.05 * s, -0.08 * s, 0.4, -0.6 * s))
        })
        .collect();
    // Warm-up: every lazily sized buffer reaches its size.
    let (te, x0) = states[0];
    let shifted = Start::Shifted {
        plan: &plan,
        elapsed: te,
    };
    assert_eq!(
        rp.replan(&Request::new(x0, shifted), &mut out).status,
        ReplanStatus::Solved
    );
    let mut solved = 0;
    let before = qube_testkit::thread_allocations();
    for &(te, x0) in &states[1..] {
        let start = Start::Shifted {
            plan: &plan,
            elapsed: te,
        };
        let o = rp.replan(&Request::new(x0, start), &mut out);
        solved += usize::from(o.status == ReplanStatus::Solved);
    }
    let after = qube_testkit::thread_allocations();
    assert_eq!(after - before, 0, "allocations in Replanner::replan");
    assert_eq!(solved, states.len() - 1);
}
