//! The default MPC solver chain starts with the warm-started Riccati active set. Along
//! closed-loop swing-ups (mismatched plant) its QP solutions must be the QP's optimum: every
//! tick's QP is re-solved by Clarabel at a tight tolerance and the primal solutions must agree
//! to 1e-6 relative. Cases: the default swing-up (inputs reach the 10 V bound only at
//! times) and a tight |V| <= 5 V with a narrow theta bound, where the inputs saturate in long
//! arcs and the soft theta bound binds (working-set changes, kinks), so that the test covers
//! more than the one-iteration warm case.

use crate::common::*;
use qube_mpc::ltv::{LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference, TickOutcome};
use qube_ocp::qp::{ClarabelSettings, ClarabelSolver, OcpSolution, QpSolver, QpStatus};
use qube_plant::{Model, Params};

struct Stats {
    ticks: usize,
    saturated_ticks: usize,
    theta_bound_ticks: usize,
    multi_iteration_ticks: usize,
    ipm_took_over: usize,
    /// Largest `f_chain - f_clarabel` seen.
    worse_than_clarabel: f64,
}

fn report(label: &str, st: &Stats) {
    eprintln!(
        "{label}: {} ticks, {} with a saturated input, {} with theta at its bound, {} with \
         more than one iteration, {} handed to the IPM/Clarabel",
        st.ticks,
        st.saturated_ticks,
        st.theta_bound_ticks,
        st.multi_iteration_ticks,
        st.ipm_took_over
    );
}

fn closed_loop(settings: LtvSettings, vmax_ref: f64) -> Stats {
    let r = swing_up_reference_with(3.0, vmax_ref, 60.0, 80.0);
    let m = Model::new(&Params::default());
    let tr = RefTrajectory::new(&m, &r.t, &r.x, &r.u).unwrap();
    let n = settings.horizon;
    let mut mpc = LtvMpc::new(
        m,
        settings,
        Reference::Trajectory(tr),
        NativeWithRescue::new(n),
    )
    .unwrap();
    let mut clarabel = ClarabelSolver::new(ClarabelSettings {
        tol: 1e-11,
        ..Default::default()
    })
    .unwrap();
    let mut plant = Plant::new(&mismatched([0.1, 0.1, 0.1, 0.1]), r.x[0]);
    let mut est = Estimator::new();
    let (th, al) = plant.encoders();
    mpc.reset(0.0, &est.update(th, al)).unwrap();
    let mut reference = OcpSolution::new(n);
    let mut st = Stats {
        ticks: 0,
        saturated_ticks: 0,
        theta_bound_ticks: 0,
        multi_iteration_ticks: 0,
        ipm_took_over: 0,
        worse_than_clarabel: f64::NEG_INFINITY,
    };
    let mut handed = 0;
    for i in 0..1500 {
        let (th, al) = plant.encoders();
        let xh = est.update(th, al);
        let o = mpc.feedback(&xh);
        let u = match o {
            TickOutcome::Solved { u, iterations, .. } => {
                st.ticks += 1;
                st.multi_iteration_ticks += usize::from(iterations > 1);
                // the chain's answer against Clarabel on the same QP
                let qp = mpc.qp();
                let info = clarabel.solve(qp, None, &mut reference);
                assert_eq!(info.status, QpStatus::Solved, "tick {i}: clarabel {info:?}");
                u
            }
            TickOutcome::Fallback { reason } => panic!("tick {i}: fallback {reason:?}"),
        };
        let sol = mpc.last_solution();
        let qp = mpc.qp();
        let d = sol.primal_rel_diff(&reference);
        let (fa, fc) = (qp.objective(sol), qp.objective(&reference));
        let pr = qp.primal_residual(sol);
        assert!(pr < 1e-9, "tick {i}: primal residual {pr:e}");
        // Agreement, or (on the flat QPs whose objective is ~1e-3, where Clarabel's absolute
        // gap tolerance moves its inputs by ~1e-5) a feasible point at least as good as
        // Clarabel's: the QP is strictly convex, so a lower objective is the closer point.
        // A tick the active set handed to the IPM is held to the IPM's tolerance (objective
        // within 1e-7 relative, as in `ocp/tests/qp/differential.rs`).
        let now = mpc.solver().ipm_rescues() + mpc.solver().rescues();
        let ipm_tick = now > handed;
        handed = now;
        let slack = if ipm_tick { 1e-7 } else { 1e-12 };
        assert!(
            d < 1e-6 || fa <= fc + slack * (1.0 + fc.abs()),
            "tick {i}: primal differs from Clarabel by {d:e}, objective {fa} vs {fc} (IPM tick: {ipm_tick})"
        );
        st.worse_than_clarabel = st.worse_than_clarabel.max(fa - fc);
        if qp
            .stages
            .iter()
            .zip(&sol.u)
            .any(|(s, u)| (u[0] - s.u_hi[0]).abs() < 1e-9 || (u[0] - s.u_lo[0]).abs() < 1e-9)
        {
            st.saturated_ticks += 1;
        }
        if qp
            .stages
            .iter()
            .zip(&sol.x)
            .skip(1)
            .any(|(s, x)| x[0] >= s.soft.hi[0] - 1e-9 || x[0] <= s.soft.lo[0] + 1e-9)
        {
            st.theta_bound_ticks += 1;
        }
        plant.step(u);
        mpc.prepare();
    }
    st.ipm_took_over = mpc.solver().ipm_rescues() + mpc.solver().rescues();
    st
}

#[test]
fn default_swing_up_solutions_are_optimal() {
    let s = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    let st = closed_loop(s, 8.0);
    report("default", &st);
    assert_eq!(st.ticks, 1500);
}

#[test]
fn saturating_swing_up_solutions_are_optimal() {
    // |V| <= 5 V against a reference pumping at up to 8 V, theta bound 50 deg; no catch-set
    // check (the loop falls behind the reference and keeps solving QPs far from it).
    let s = LtvSettings {
        realtime: false,
        vsat: 5.0,
        theta_max: 50f64.to_radians(),
        max_alpha_error: None,
        ..Default::default()
    };
    let st = closed_loop(s, 8.0);
    report("saturating", &st);
    assert_eq!(st.ticks, 1500);
    assert!(
        st.saturated_ticks > 100,
        "{} saturated ticks",
        st.saturated_ticks
    );
    assert!(st.multi_iteration_ticks > 0);
    assert!(st.theta_bound_ticks > 0, "theta never at its bound");
}

#[test]
fn chain_hands_over_to_the_ipm_when_the_active_set_stops() {
    use qube_mpc::ltv::BudgetedSolver;
    use qube_ocp::qp::{examples, ActiveSetSettings};
    // An FHOCP-type QP far from the zero start: the active set needs many working-set changes.
    let qp = examples::pendulum_qp(50, 25);
    let mut chain = NativeWithRescue::with_active_set(
        50,
        ActiveSetSettings {
            max_iter: 1,
            ..Default::default()
        },
    )
    .unwrap();
    chain.set_time_limit(None);
    let mut sol = OcpSolution::new(50);
    let info = chain.solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved, "{info:?}");
    assert_eq!(chain.ipm_rescues(), 1);
    assert_eq!(chain.rescues(), 0);
    let mut r = OcpSolution::new(50);
    ClarabelSolver::new(ClarabelSettings {
        tol: 1e-11,
        ..Default::default()
    })
    .unwrap()
    .solve(&qp, None, &mut r);
    assert!(sol.primal_rel_diff(&r) < 1e-6);
    // With a budget, the active set gets its share of it.
    chain.set_time_limit(Some(std::time::Duration::from_micros(1000)));
    assert_eq!(
        chain.active_set().unwrap().settings().time_limit,
        Some(std::time::Duration::from_micros(300))
    );
    assert_eq!(
        chain.ipm().settings().time_limit,
        Some(std::time::Duration::from_micros(1000))
    );
}
