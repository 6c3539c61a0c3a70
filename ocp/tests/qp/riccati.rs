//! The native Riccati IPM against the dense KKT reference and Clarabel.

use crate::common::*;
use qube_ocp::qp::{
    dense, examples, ClarabelSettings, ClarabelSolver, OcpSolution, QpSolver, QpStatus, RiccatiIpm,
    RiccatiSettings,
};

#[test]
fn unconstrained_lq_matches_dense_kkt() {
    let mut g = rng(11);
    for _ in 0..5 {
        let qp = random_qp::<4, 1>(&mut g, 30, false);
        let reference = dense::solve_equality_only(&qp).expect("regular KKT");
        let mut sol = OcpSolution::new(30);
        let info = RiccatiIpm::<4, 1>::new(30).solve(&qp, None, &mut sol);
        assert_eq!(info.status, QpStatus::Solved);
        assert!(info.iterations <= 2, "{info:?}");
        assert!(
            primal_rel_diff(&sol, &reference) < 1e-9,
            "{}",
            primal_rel_diff(&sol, &reference)
        );
        assert!(
            dual_rel_diff(&sol, &reference) < 1e-9,
            "{}",
            dual_rel_diff(&sol, &reference)
        );
    }
}

fn tight_clarabel() -> ClarabelSolver {
    ClarabelSolver::new(ClarabelSettings {
        tol: 1e-11,
        ..Default::default()
    })
    .unwrap()
}

fn tight_ipm<const NX: usize>(n: usize) -> RiccatiIpm<NX, 1> {
    RiccatiIpm::with_settings(n, RiccatiSettings::builder().tol(1e-10).build().unwrap()).unwrap()
}

#[test]
fn pendulum_qp_matches_clarabel_cold_and_warm() {
    for &(n, start) in &[(50usize, 0usize), (50, 20), (250, 0)] {
        let qp = examples::pendulum_qp(n, start);
        let mut reference = OcpSolution::new(n);
        let ci = tight_clarabel().solve(&qp, None, &mut reference);
        assert_eq!(ci.status, QpStatus::Solved);
        let mut ipm = tight_ipm::<4>(n);
        let mut sol = OcpSolution::new(n);
        let info = ipm.solve(&qp, None, &mut sol);
        eprintln!(
            "N={n} start={start} cold {info:?} clarabel iters {}",
            ci.iterations
        );
        assert_eq!(info.status, QpStatus::Solved, "{info:?}");
        assert!(
            primal_rel_diff(&sol, &reference) < 1e-6,
            "{}",
            primal_rel_diff(&sol, &reference)
        );
        assert!(
            dual_rel_diff(&sol, &reference) < 1e-5,
            "{}",
            dual_rel_diff(&sol, &reference)
        );
        let warm = sol.clone();
        let info_w = ipm.solve(&qp, Some(&warm), &mut sol);
        eprintln!("N={n} start={start} warm {info_w:?}");
        assert_eq!(info_w.status, QpStatus::Solved, "{info_w:?}");
        assert!(
            info_w.iterations < info.iterations,
            "{info_w:?} vs {info:?}"
        );
        assert!(primal_rel_diff(&sol, &reference) < 1e-6);
    }
}

#[test]
fn random_bounded_qps_match_clarabel() {
    let mut g = rng(12);
    for _ in 0..10 {
        let qp = random_qp::<5, 1>(&mut g, 20, true);
        let mut reference = OcpSolution::new(20);
        let ci = tight_clarabel().solve(&qp, None, &mut reference);
        assert_eq!(ci.status, QpStatus::Solved);
        let mut sol = OcpSolution::new(20);
        let info = tight_ipm::<5>(20).solve(&qp, None, &mut sol);
        eprintln!("{info:?}");
        assert_eq!(info.status, QpStatus::Solved, "{info:?}");
        assert!(
            primal_rel_diff(&sol, &reference) < 1e-6,
            "{}",
            primal_rel_diff(&sol, &reference)
        );
    }
}

#[test]
fn infeasible_is_reported() {
    let mut g = rng(13);
    let qp = infeasible_qp::<4, 1>(&mut g, 10);
    let mut sol = OcpSolution::new(10);
    let info = RiccatiIpm::<4, 1>::new(10).solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Infeasible, "{info:?}");
}

#[test]
fn settings_are_validated() {
    assert!(RiccatiSettings::builder().tol(0.0).build().is_err());
    assert!(RiccatiSettings::builder().max_iter(0).build().is_err());
    assert!(RiccatiSettings::builder()
        .step_fraction(1.0)
        .build()
        .is_err());
    assert!(RiccatiSettings::builder()
        .tol(1e-10)
        .max_iter(80)
        .build()
        .is_ok());
}

#[test]
fn time_limit_is_reported() {
    let qp = examples::pendulum_qp(250, 0);
    let settings = RiccatiSettings::builder()
        .time_limit(Some(std::time::Duration::from_nanos(1)))
        .build()
        .unwrap();
    let mut sol = OcpSolution::new(250);
    let info = RiccatiIpm::<4, 1>::with_settings(250, settings)
        .unwrap()
        .solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::TimeLimit, "{info:?}");
}

#[test]
fn singular_input_weight_is_regularised() {
    // R = 0 and S = 0: the input enters the cost only linearly and through the dynamics, so
    // R + B'PB can be singular at the last stage; the Newton-matrix regularisation copes.
    let mut g = rng(14);
    let mut qp = random_qp::<4, 1>(&mut g, 15, true);
    for st in qp.stages.iter_mut() {
        st.r[(0, 0)] = 0.0;
        st.s = nalgebra::SMatrix::zeros();
    }
    qp.terminal.q = nalgebra::SMatrix::zeros();
    let mut reference = OcpSolution::new(15);
    assert_eq!(
        tight_clarabel().solve(&qp, None, &mut reference).status,
        QpStatus::Solved
    );
    let mut sol = OcpSolution::new(15);
    let info = tight_ipm::<4>(15).solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved, "{info:?}");
    let fr = qp.objective(&reference);
    assert!(
        (info.objective - fr).abs() <= 1e-7 * (1.0 + fr.abs()),
        "{} vs {fr}",
        info.objective
    );
}

#[test]
fn resized_horizon_still_solves() {
    let mut ipm = RiccatiIpm::<4, 1>::new(20);
    let qp = examples::pendulum_qp(50, 0);
    let mut sol = OcpSolution::new(50);
    assert_eq!(ipm.solve(&qp, None, &mut sol).status, QpStatus::Solved);
    assert_eq!(ipm.horizon(), 50);
}
