//! The Clarabel backend against the dense KKT reference and on the pendulum QP.

use crate::common::*;
use qube_ocp::qp::{dense, examples, ClarabelSolver, OcpSolution, QpSolver, QpStatus};

#[test]
fn unconstrained_lq_matches_dense_kkt() {
    let mut g = rng(1);
    for _ in 0..5 {
        let qp = random_qp::<4, 1>(&mut g, 30, false);
        let reference = dense::solve_equality_only(&qp).expect("regular KKT");
        let mut sol = OcpSolution::new(30);
        let info = ClarabelSolver::default().solve(&qp, None, &mut sol);
        assert_eq!(info.status, QpStatus::Solved);
        assert!(
            primal_rel_diff(&sol, &reference) < 1e-6,
            "{}",
            primal_rel_diff(&sol, &reference)
        );
        assert!(
            dual_rel_diff(&sol, &reference) < 1e-6,
            "{}",
            dual_rel_diff(&sol, &reference)
        );
        assert!(
            (info.objective - qp.objective(&reference)).abs() < 1e-6 * (1.0 + info.objective.abs())
        );
    }
}

#[test]
fn pendulum_qp_solves_with_active_bounds() {
    let qp = examples::pendulum_qp(50, 20);
    let mut sol = OcpSolution::new(50);
    let info = ClarabelSolver::default().solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved);
    assert!(info.primal_residual < 1e-6, "{info:?}");
    assert!(info.dual_residual < 1e-5, "{info:?}");
    let active = qp
        .stages
        .iter()
        .zip(&sol.u)
        .filter(|(st, u)| (u[0] - st.u_hi[0]).abs() < 1e-6 || (u[0] - st.u_lo[0]).abs() < 1e-6)
        .count();
    assert!(
        active > 0,
        "no active input bound: the test would not exercise them"
    );
}

#[test]
fn infeasible_is_reported() {
    let mut g = rng(2);
    let qp = infeasible_qp::<4, 1>(&mut g, 10);
    let mut sol = OcpSolution::new(10);
    let info = ClarabelSolver::default().solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Infeasible);
}
