//! The primal active-set solver `RiccatiActiveSet` against Clarabel (tight tolerance, the
//! reference) and the native IPM on the shared QP families: random QPs with input boxes and
//! soft bounds (the MPC's structure; NX = 4, 5; NU = 1 and NU = 2 for the general masked input
//! elimination), the linearised pendulum QPs along a swing, unconstrained LQs against the dense
//! KKT solve. Hard state boxes (the elastic mode) are not always solved within the iteration
//! cap: on that family the test demands "Solved and agreeing, or a typed non-Solved status",
//! never a wrong `Solved`, and infeasible QPs never `Solved`. Plus the warm start (the
//! solution's working set solves in one iteration) and the real-time split (`prepare` then
//! `solve` equals `solve`).

use crate::common::*;
use qube_ocp::qp::{
    dense, examples, ActiveSetSettings, OcpQp, OcpSolution, QpSolver, QpStatus, RiccatiActiveSet,
    RiccatiIpm,
};

/// The random family without its hard state boxes (soft bounds and input boxes stay).
fn soft_only<const NX: usize, const NU: usize>(mut qp: OcpQp<NX, NU>) -> OcpQp<NX, NU> {
    for st in qp.stages.iter_mut() {
        st.x_lo = nalgebra::SVector::repeat(f64::NEG_INFINITY);
        st.x_hi = nalgebra::SVector::repeat(f64::INFINITY);
    }
    qp.terminal.x_lo = nalgebra::SVector::repeat(f64::NEG_INFINITY);
    qp.terminal.x_hi = nalgebra::SVector::repeat(f64::INFINITY);
    qp
}

/// Hard state boxes: Solved (then agreeing with Clarabel) or a typed non-Solved status.
fn check_or_typed<const NX: usize, const NU: usize>(qp: &OcpQp<NX, NU>, what: &str) -> bool {
    let r = reference(qp);
    let mut sol = OcpSolution::new(qp.horizon());
    let info = RiccatiActiveSet::<NX, NU>::new(qp.horizon()).solve(qp, None, &mut sol);
    if info.status != QpStatus::Solved {
        assert!(
            matches!(
                info.status,
                QpStatus::MaxIterations | QpStatus::NumericalError
            ),
            "{what}: {info:?}"
        );
        return false;
    }
    let d = primal_rel_diff(&sol, &r);
    assert!(d < AGREE, "{what}: Solved but primal differs by {d:e}");
    true
}

fn check<const NX: usize, const NU: usize>(qp: &OcpQp<NX, NU>, what: &str) -> usize {
    let r = reference(qp);
    let mut s = RiccatiActiveSet::<NX, NU>::new(qp.horizon());
    let mut sol = OcpSolution::new(qp.horizon());
    let info = s.solve(qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved, "{what}: {info:?}");
    let d = primal_rel_diff(&sol, &r);
    assert!(d < AGREE, "{what}: primal differs by {d:e} (relative)");
    let fo = qp.objective(&r);
    assert!(
        (info.objective - fo).abs() <= 1e-7 * (1.0 + fo.abs()),
        "{what}: objective {} vs {fo}",
        info.objective
    );
    assert!(info.primal_residual < 1e-8, "{what}: {info:?}");
    info.iterations
}

#[test]
fn random_qps_agree_nx4() {
    let mut g = rng(100);
    for i in 0..12 {
        let n = 10 + 5 * (i % 5);
        let qp = soft_only(random_qp::<4, 1>(&mut g, n, true));
        check(&qp, &format!("random nx=4 #{i}"));
    }
}

#[test]
fn random_qps_agree_nx5() {
    let mut g = rng(200);
    for i in 0..8 {
        let qp = soft_only(random_qp::<5, 1>(&mut g, 30, true));
        check(&qp, &format!("random nx=5 #{i}"));
    }
}

#[test]
fn random_qps_agree_two_inputs() {
    let mut g = rng(250);
    for i in 0..8 {
        let qp = soft_only(random_qp::<4, 2>(&mut g, 25, true));
        check(&qp, &format!("random nx=4 nu=2 #{i}"));
    }
}

#[test]
fn hard_state_bounds_solved_or_typed() {
    let mut g = rng(100);
    let mut solved = 0;
    for i in 0..12 {
        let n = 10 + 5 * (i % 5);
        let qp = random_qp::<4, 1>(&mut g, n, true);
        solved += usize::from(check_or_typed(&qp, &format!("hard nx=4 #{i}")));
    }
    let mut g = rng(200);
    for i in 0..8 {
        let qp = random_qp::<5, 1>(&mut g, 30, true);
        solved += usize::from(check_or_typed(&qp, &format!("hard nx=5 #{i}")));
    }
    eprintln!("hard state boxes: {solved} of 20 solved by the active set");
    assert!(solved >= 18, "the elastic mode solved only {solved} of 20");
}

#[test]
fn pendulum_qps_along_a_swing_agree() {
    for (qp, what) in pendulum_swing_qps() {
        check(&qp, &what);
    }
}

#[test]
fn agrees_with_the_ipm() {
    let mut g = rng(270);
    for i in 0..6 {
        let qp = soft_only(random_qp::<4, 1>(&mut g, 40, true));
        let n = qp.horizon();
        let (mut a, mut b) = (OcpSolution::new(n), OcpSolution::new(n));
        let ia = RiccatiActiveSet::<4, 1>::new(n).solve(&qp, None, &mut a);
        let ib = RiccatiIpm::<4, 1>::new(n).solve(&qp, None, &mut b);
        assert_eq!(ia.status, QpStatus::Solved, "#{i}: {ia:?}");
        assert_eq!(ib.status, QpStatus::Solved, "#{i}: {ib:?}");
        let d = primal_rel_diff(&a, &b);
        assert!(d < AGREE, "#{i}: {d:e}");
        // Costates: the IPM stops at tol 1e-8, so compare loosely.
        let dl = dual_rel_diff(&a, &b);
        assert!(dl < 1e-4, "#{i}: costates differ by {dl:e}");
    }
}

#[test]
fn unconstrained_lq_is_one_iteration_and_matches_dense_kkt() {
    let mut g = rng(300);
    for _ in 0..3 {
        let qp = random_qp::<4, 1>(&mut g, 25, false);
        let d = dense::solve_equality_only(&qp).unwrap();
        let mut sol = OcpSolution::new(25);
        let info = RiccatiActiveSet::<4, 1>::new(25).solve(&qp, None, &mut sol);
        assert_eq!(info.status, QpStatus::Solved);
        assert_eq!(info.iterations, 1);
        assert!(primal_rel_diff(&sol, &d) < AGREE);
        assert!(dual_rel_diff(&sol, &d) < AGREE);
    }
}

#[test]
fn warm_start_from_the_solution_takes_one_iteration() {
    for &start in &[0usize, 25, 60] {
        let qp = examples::pendulum_qp(50, start);
        let mut s = RiccatiActiveSet::<4, 1>::new(50);
        let mut sol = OcpSolution::new(50);
        let cold = s.solve(&qp, None, &mut sol);
        assert_eq!(cold.status, QpStatus::Solved);
        let warm = sol.clone();
        let mut sol2 = OcpSolution::new(50);
        let hot = s.solve(&qp, Some(&warm), &mut sol2);
        assert_eq!(hot.status, QpStatus::Solved);
        assert!(
            hot.iterations <= 1,
            "start {start}: {hot:?} (cold {cold:?})"
        );
        assert!(primal_rel_diff(&sol2, &sol) < 1e-9);
    }
}

#[test]
fn prepare_then_solve_equals_solve() {
    let mut g = rng(280);
    for i in 0..6 {
        let mut qp = soft_only(random_qp::<4, 1>(&mut g, 30, true));
        let n = qp.horizon();
        let mut s = RiccatiActiveSet::<4, 1>::new(n);
        let mut a = OcpSolution::new(n);
        s.prepare(&qp, None);
        // only x0 changes between prepare and solve
        qp.x0 *= 0.9;
        let ia = s.solve(&qp, None, &mut a);
        let mut b = OcpSolution::new(n);
        let ib = RiccatiActiveSet::<4, 1>::new(n).solve(&qp, None, &mut b);
        assert_eq!(ia.status, QpStatus::Solved, "#{i}");
        assert_eq!(ib.status, QpStatus::Solved, "#{i}");
        assert!(primal_rel_diff(&a, &b) < 1e-9, "#{i}");
        // A broken contract (the data changed after prepare) is caught by the verification.
        s.prepare(&qp, None);
        for st in qp.stages.iter_mut() {
            st.qv *= -1.0;
        }
        let ic = s.solve(&qp, None, &mut a);
        let r = reference(&qp);
        assert_eq!(ic.status, QpStatus::Solved, "#{i}");
        assert!(primal_rel_diff(&a, &r) < AGREE, "#{i}");
    }
}

#[test]
fn infeasible_qps_are_never_solved() {
    let mut g = rng(400);
    let mut sol = OcpSolution::new(8);
    for i in 0..4 {
        let qp = infeasible_qp::<4, 1>(&mut g, 8 + 4 * i);
        let info = RiccatiActiveSet::<4, 1>::new(qp.horizon()).solve(&qp, None, &mut sol);
        assert_ne!(info.status, QpStatus::Solved, "#{i}: {info:?}");
    }
    let mut qp = examples::pendulum_qp(50, 0);
    qp.terminal.x_lo[1] = 50.0;
    let info = RiccatiActiveSet::<4, 1>::new(50).solve(&qp, None, &mut sol);
    assert_ne!(info.status, QpStatus::Solved, "pendulum: {info:?}");
    // An empty input box.
    let mut qp = examples::pendulum_qp(20, 0);
    qp.stages[3].u_lo[0] = 1.0;
    qp.stages[3].u_hi[0] = -1.0;
    let info = RiccatiActiveSet::<4, 1>::new(20).solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Infeasible);
}

#[test]
fn iteration_cap_gives_a_typed_status() {
    let qp = examples::pendulum_qp(50, 25);
    let s = ActiveSetSettings {
        max_iter: 1,
        ..Default::default()
    };
    let mut solver = RiccatiActiveSet::<4, 1>::with_settings(50, s).unwrap();
    let mut sol = OcpSolution::new(50);
    let full = RiccatiActiveSet::<4, 1>::new(50).solve(&qp, None, &mut sol);
    assert!(full.iterations > 1, "{full:?}");
    let info = solver.solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::MaxIterations);
    assert!(ActiveSetSettings {
        tol: 0.0,
        ..Default::default()
    }
    .validate()
    .is_err());
}
