//! Differential tests: every backend solves the same OCP-QPs and they must agree.
//!
//! - random feasible QPs (seeded ChaCha8; stable-ish `A`, PSD costs with singular `Q`, input and
//!   state boxes and soft bounds, some active), at `NX = 4` and `NX = 5`;
//! - the linearised pendulum QPs (report FHOCP weights, `|V| <= 10`, soft `|theta| <= 2.09`)
//!   at several points along a swing, N = 50 and 250;
//! - the unconstrained LQ against the dense KKT solve;
//! - infeasible QPs, reported `Infeasible` by each backend.
//!
//! "Agree" means primal (x, u) within 1e-6 relative (`max |a - b| / max(1, max |b|)`) with every
//! backend at tight tolerances; Clarabel is the reference.

use crate::common::*;
use qube_ocp::qp::{
    dense, examples, ClarabelSolver, OcpQp, OcpSolution, QpSolver, QpStatus, RiccatiIpm,
    RiccatiSettings,
};

/// Every backend except the reference, at tight tolerances.
fn backends<const NX: usize>(n: usize) -> Vec<Box<dyn QpSolver<NX, 1>>> {
    #[allow(unused_mut)] // pushed to under the `osqp` feature
    let mut v: Vec<Box<dyn QpSolver<NX, 1>>> = vec![Box::new(
        RiccatiIpm::<NX, 1>::with_settings(
            n,
            RiccatiSettings::builder().tol(1e-10).build().unwrap(),
        )
        .unwrap(),
    )];
    #[cfg(feature = "osqp")]
    v.push(Box::new(
        qube_ocp::qp::OsqpSolver::new(qube_ocp::qp::OsqpSettings {
            eps: 1e-9,
            max_iter: 200_000,
            polish: true,
            time_limit: None,
        })
        .unwrap(),
    ));
    v
}

fn check_agree<const NX: usize>(qp: &OcpQp<NX, 1>, what: &str) {
    let r = reference(qp);
    for mut s in backends::<NX>(qp.horizon()) {
        let mut sol = OcpSolution::new(qp.horizon());
        let info = s.solve(qp, None, &mut sol);
        assert_eq!(
            info.status,
            QpStatus::Solved,
            "{what} {}: {info:?}",
            s.name()
        );
        let d = primal_rel_diff(&sol, &r);
        assert!(
            d < AGREE,
            "{what} {}: primal differs by {d:e} (relative)",
            s.name()
        );
        let fo = qp.objective(&r);
        assert!(
            (info.objective - fo).abs() <= 1e-7 * (1.0 + fo.abs()),
            "{what} {}: objective {} vs {fo}",
            s.name(),
            info.objective
        );
    }
}

#[test]
fn random_qps_agree_nx4() {
    let mut g = rng(100);
    for i in 0..12 {
        let n = 10 + 5 * (i % 5);
        let qp = random_qp::<4, 1>(&mut g, n, true);
        check_agree(&qp, &format!("random nx=4 #{i}"));
    }
}

#[test]
fn random_qps_agree_nx5() {
    let mut g = rng(200);
    for i in 0..8 {
        let qp = random_qp::<5, 1>(&mut g, 30, true);
        check_agree(&qp, &format!("random nx=5 #{i}"));
    }
}

#[test]
fn random_qps_have_active_bounds() {
    // Guard against a generator whose bounds never bind (the tests above would then only
    // compare unconstrained LQs).
    let mut g = rng(100);
    let mut active = 0;
    for i in 0..12 {
        let n = 10 + 5 * (i % 5);
        let qp = random_qp::<4, 1>(&mut g, n, true);
        let r = reference(&qp);
        for (k, st) in qp.stages.iter().enumerate() {
            let u = r.u[k][0];
            if (u - st.u_hi[0]).abs() < 1e-6 || (u - st.u_lo[0]).abs() < 1e-6 {
                active += 1;
            }
            let x = r.x[k][0];
            if k > 0 && ((x - st.x_hi[0]).abs() < 1e-6 || (x - st.x_lo[0]).abs() < 1e-6) {
                active += 1;
            }
        }
    }
    assert!(active >= 12, "only {active} active bounds");
}

#[test]
fn pendulum_qps_along_a_swing_agree() {
    for (qp, what) in pendulum_swing_qps() {
        check_agree(&qp, &what);
    }
}

#[test]
fn unconstrained_lq_agrees_with_dense_kkt() {
    let mut g = rng(300);
    for _ in 0..3 {
        let qp = random_qp::<4, 1>(&mut g, 25, false);
        let d = dense::solve_equality_only(&qp).unwrap();
        assert!(primal_rel_diff(&reference(&qp), &d) < AGREE);
        for mut s in backends::<4>(25) {
            let mut sol = OcpSolution::new(25);
            let info = s.solve(&qp, None, &mut sol);
            assert_eq!(info.status, QpStatus::Solved, "{}", s.name());
            assert!(primal_rel_diff(&sol, &d) < AGREE, "{}", s.name());
        }
    }
}

#[test]
fn infeasible_qps_are_reported_by_each() {
    let mut g = rng(400);
    for i in 0..4 {
        let qp = infeasible_qp::<4, 1>(&mut g, 8 + 4 * i);
        let mut sol = OcpSolution::new(qp.horizon());
        let info = ClarabelSolver::default().solve(&qp, None, &mut sol);
        assert_eq!(info.status, QpStatus::Infeasible, "clarabel #{i}");
        for mut s in backends::<4>(qp.horizon()) {
            let info = s.solve(&qp, None, &mut sol);
            assert_eq!(
                info.status,
                QpStatus::Infeasible,
                "{} #{i}: {info:?}",
                s.name()
            );
        }
    }
    // A terminal box that the dynamics cannot reach, with interior intermediate states.
    let mut qp = examples::pendulum_qp(50, 0);
    qp.terminal.x_lo[1] = 50.0;
    let mut sol = OcpSolution::new(50);
    let info = ClarabelSolver::default().solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Infeasible, "clarabel pendulum");
    for mut s in backends::<4>(50) {
        let info = s.solve(&qp, None, &mut sol);
        assert_eq!(
            info.status,
            QpStatus::Infeasible,
            "{} pendulum: {info:?}",
            s.name()
        );
    }
}
