//! Repeated solves of the benchmark QPs with one reused workspace: every solve gives the same
//! answer as the first and agrees with Clarabel. `#[ignore]`d because its purpose is also to be
//! the fixed workload for instruction counting (the solve count is fixed, unlike criterion's):
//! ```text
//! cargo test -p qube-ocp --test qp --no-run   # names the binary, target/debug/deps/qp-HASH
//! valgrind --tool=callgrind target/debug/deps/qp-HASH --ignored --test-threads=1 profile::
//! callgrind_annotate --inclusive=yes callgrind.out.* | grep profile_
//! ```
//! `profile_warm_50` / `profile_cold_50` then hold the instructions of `REPS` solves.

use qube_ocp::qp::{examples, ClarabelSolver, OcpQp, OcpSolution, QpSolver, QpStatus, RiccatiIpm};
use std::hint::black_box;

const REPS: usize = 20;
/// Both solvers at their default tolerances (as in the benchmark): inputs agree to this [V].
const INPUT_AGREE: f64 = 1e-4;

/// The benchmark's warm start: the solution of the QP with every input shifted by 0.05 V.
fn perturbed(reference: &OcpSolution<4, 1>) -> OcpSolution<4, 1> {
    let mut ws = reference.clone();
    for u in ws.u.iter_mut() {
        u[0] += 0.05;
    }
    ws
}

#[inline(never)]
fn profile_warm_50(
    s: &mut RiccatiIpm<4, 1>,
    qp: &OcpQp<4, 1>,
    ws: &OcpSolution<4, 1>,
    sol: &mut OcpSolution<4, 1>,
) -> usize {
    let mut it = 0;
    for _ in 0..REPS {
        let info = s.solve(black_box(qp), Some(ws), sol);
        assert_eq!(info.status, QpStatus::Solved);
        it += info.iterations;
    }
    it
}

#[inline(never)]
fn profile_cold_50(
    s: &mut RiccatiIpm<4, 1>,
    qp: &OcpQp<4, 1>,
    sol: &mut OcpSolution<4, 1>,
) -> usize {
    let mut it = 0;
    for _ in 0..REPS {
        let info = s.solve(black_box(qp), None, sol);
        assert_eq!(info.status, QpStatus::Solved);
        it += info.iterations;
    }
    it
}

fn max_input_diff(a: &OcpSolution<4, 1>, b: &OcpSolution<4, 1>) -> f64 {
    a.u.iter()
        .zip(&b.u)
        .map(|(x, y)| (x - y).amax())
        .fold(0.0, f64::max)
}

#[test]
#[ignore = "fixed workload for callgrind; run with --ignored"]
fn repeated_solves_are_reproducible_and_match_clarabel() {
    let n = 50;
    let qp = examples::pendulum_qp(n, 10);
    let mut reference = OcpSolution::new(n);
    let info = ClarabelSolver::default().solve(&qp, None, &mut reference);
    assert_eq!(info.status, QpStatus::Solved);
    let ws = perturbed(&reference);
    let mut s = RiccatiIpm::<4, 1>::new(n);
    let mut first = OcpSolution::new(n);
    s.solve(&qp, Some(&ws), &mut first);
    let mut sol = OcpSolution::new(n);
    let warm_it = profile_warm_50(&mut s, &qp, &ws, &mut sol);
    assert_eq!(max_input_diff(&sol, &first), 0.0);
    let d_warm = max_input_diff(&sol, &reference);
    assert!(d_warm < INPUT_AGREE, "{d_warm}");
    let cold_it = profile_cold_50(&mut s, &qp, &mut sol);
    let d_cold = max_input_diff(&sol, &reference);
    assert!(d_cold < INPUT_AGREE, "{d_cold}");
    eprintln!(
        "warm: {} iterations/solve, |du| {d_warm:.1e}; cold: {} iterations/solve, |du| {d_cold:.1e}",
        warm_it / REPS,
        cold_it / REPS
    );
}
