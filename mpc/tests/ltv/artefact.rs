//! Field failures as regression tests: QPs captured from failed ticks (as JSON artefacts) must
//! be solved by the MPC's default configuration, and every backend must agree on them.

use qube_mpc::ltv::{LtvSettings, NativeWithRescue, QpArtefact};
use qube_ocp::qp::{ClarabelSolver, QpStatus, RiccatiIpm};

/// Captured during a swing-up catch (mismatch +10 % on mp, Jp, Br, Ks): with the previous
/// solution as warm start the native IPM hit its iteration limit (the tick fell back with
/// `Timeout`). The MPC now solves cold by default; this QP must solve cold and match Clarabel.
#[test]
fn riccati_warm_stall_solves_cold_and_matches_clarabel() {
    let a = QpArtefact::from_json(include_str!("../ltv_data/riccati_warm_stall.json")).unwrap();
    assert!(a.warm.is_some());
    assert!(
        !LtvSettings::default().warm_start,
        "the default must not warm-start the solver"
    );
    let mut cold = a.clone();
    cold.warm = None;
    let n = a.qp.stages.len();
    let (i1, s1) = cold.replay(&mut RiccatiIpm::<4, 1>::new(n)).unwrap();
    let (i2, s2) = cold.replay(&mut ClarabelSolver::default()).unwrap();
    assert_eq!(i1.status, QpStatus::Solved, "{i1:?}");
    assert_eq!(i2.status, QpStatus::Solved, "{i2:?}");
    let d = (QpArtefact::first_deviation(&s1) - QpArtefact::first_deviation(&s2)).abs();
    assert!(d < 1e-5, "du_0 differs by {d}");
    assert!((i1.objective - i2.objective).abs() < 1e-6 * i2.objective.abs().max(1.0));
    // the whole trajectory agrees, not just the first input
    let dx =
        s1.x.iter()
            .zip(&s2.x)
            .map(|(a, b)| (a - b).amax())
            .fold(0.0, f64::max);
    assert!(dx < 1e-4, "state deviations differ by {dx}");
}

/// Solve `a` cold with the MPC's default solver pair and with Clarabel; they must agree.
fn check_default_solver_agrees_with_clarabel(a: &QpArtefact) {
    let n = a.qp.stages.len();
    let (i1, s1) = a.replay(&mut NativeWithRescue::new(n)).unwrap();
    let (i2, s2) = a.replay(&mut ClarabelSolver::default()).unwrap();
    assert_eq!(i1.status, QpStatus::Solved, "{i1:?}");
    assert_eq!(i2.status, QpStatus::Solved, "{i2:?}");
    let d = (QpArtefact::first_deviation(&s1) - QpArtefact::first_deviation(&s2)).abs();
    assert!(d < 1e-5, "du_0 differs by {d}");
    assert!((i1.objective - i2.objective).abs() < 1e-6 * i2.objective.abs().max(1.0));
}

/// Two balance ticks (theta_ref steps, mismatched plant) where the native IPM stopped at its
/// iteration limit away from the optimum, cold-started: one with the slack weights l1 = 100,
/// l2 = 1 (the old default), one with l1 = 100, l2 = 0.
#[test]
fn riccati_soft_bound_stalls_are_rescued() {
    for text in [
        include_str!("../ltv_data/riccati_soft_l1_l2_stall.json"),
        include_str!("../ltv_data/riccati_soft_l1_stall.json"),
    ] {
        let a = QpArtefact::from_json(text).unwrap();
        assert!(a.warm.is_none());
        check_default_solver_agrees_with_clarabel(&a);
    }
}

/// The plain Riccati IPM on the captured QPs, which once stalled at MaxIterations with the
/// objective 10 % above Clarabel's (a corrector limit cycle, fixed in `qube-ocp`): a regression test.
#[test]
fn riccati_alone_solves_the_captured_stalls() {
    for text in [
        include_str!("../ltv_data/riccati_soft_l1_l2_stall.json"),
        include_str!("../ltv_data/riccati_soft_l1_stall.json"),
    ] {
        let a = QpArtefact::from_json(text).unwrap();
        let (i, _) = a
            .replay(&mut RiccatiIpm::<4, 1>::new(a.qp.stages.len()))
            .unwrap();
        assert_eq!(i.status, QpStatus::Solved, "{i:?}");
    }
}
