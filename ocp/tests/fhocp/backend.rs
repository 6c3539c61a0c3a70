//! The FHOCP's default QP backend (native Riccati IPM, Clarabel fallback) against Clarabel
//! alone on a QP of the report's problem: the linearisation at the hanging equilibrium with
//! the swing-up cost gradient, voltage bounds and soft theta bounds.

use nalgebra::{Matrix4, Vector1, Vector4};
use qube_ocp::fhocp::{NativeWithFallback, Problem};
use qube_ocp::nlp::shooting::{eval_interval, IntervalWorkspace};
use qube_ocp::qp::{
    ClarabelSettings, ClarabelSolver, OcpQp, OcpSolution, QpSolver, QpStatus, SoftBounds,
};
use qube_plant::Params;

#[test]
fn fallback_backend_agrees_with_clarabel_on_the_linearised_swing_up_qp() {
    let p = Problem::default();
    let ocp = p.ocp(&Params::default());
    let n = 60;
    let mut ws = IntervalWorkspace::new(ocp.spec.substeps);
    let e = eval_interval(
        &ocp.model,
        &ocp.spec,
        &ocp.stage_cost,
        &Vector4::zeros(),
        0.0,
        None,
        &mut ws,
    );
    let mut qp = OcpQp::<4, 1>::new(n);
    for st in qp.stages.iter_mut() {
        st.a = e.a;
        st.b = e.b;
        st.q = Matrix4::from_diagonal(&Vector4::new(2.0, 2.0, 1e-2, 1e-2));
        st.r = Vector1::new(20.0);
        st.qv = Vector4::new(0.0, -2.0 * std::f64::consts::PI, 0.0, 0.0);
        st.u_lo = Vector1::new(-2.0);
        st.u_hi = Vector1::new(2.0);
        let mut soft = SoftBounds::none();
        soft.lo[0] = -0.2;
        soft.hi[0] = 0.2;
        soft.l1[0] = 1e3;
        st.soft = soft;
    }
    qp.terminal.q = Matrix4::from_diagonal(&Vector4::new(20.0, 2e4, 0.0, 0.0));
    qp.terminal.qv = Vector4::new(0.0, -2e4 * std::f64::consts::PI, 0.0, 0.0);
    let mut a = NativeWithFallback::new(n);
    // The reference at a tight tolerance (its default 1e-8 leaves ~3e-5 on an active bound).
    let mut b = ClarabelSolver::new(ClarabelSettings {
        tol: 1e-11,
        ..ClarabelSettings::default()
    })
    .unwrap();
    let (mut sa, mut sb) = (OcpSolution::new(n), OcpSolution::new(n));
    let ia = a.solve(&qp, None, &mut sa);
    let ib = b.solve(&qp, None, &mut sb);
    assert_eq!(ia.status, QpStatus::Solved, "{ia:?}");
    assert_eq!(ib.status, QpStatus::Solved, "{ib:?}");
    // The voltage bound is active somewhere (the problem is not the unconstrained LQ one).
    assert!(sb.u.iter().any(|u| u[0].abs() > 2.0 - 1e-6));
    let scale = sb.u.iter().map(|u| u[0].abs()).fold(1.0, f64::max);
    for k in 0..n {
        assert!(
            (sa.u[k][0] - sb.u[k][0]).abs() <= 1e-5 * scale,
            "u[{k}]: {} vs {}",
            sa.u[k][0],
            sb.u[k][0]
        );
    }
    let (oa, ob) = (qp.objective(&sa), qp.objective(&sb));
    assert!((oa - ob).abs() <= 1e-6 * ob.abs().max(1.0), "{oa} vs {ob}");
}

/// The SQP's fast path (the inertia-corrected Riccati step with the bounds dropped) is the
/// exact QP solution when it keeps the bounds: compared with Clarabel at a tight tolerance on
/// the same subproblem (in the Riccati-rewritten convex form the backends get), near the
/// report's optimum where the reduced Hessian is positive definite (delta = 0).
#[test]
fn fast_path_step_equals_the_qp_solution_of_the_subproblem() {
    use qube_ocp::fhocp::{solve_default, Init};
    use qube_ocp::nlp::{Sqp, SqpSettings};
    let p = Problem::default();
    let params = Params::default();
    let tr = solve_default(&p, &params, &Init::Zero, SqpSettings::default(), |_| {}).unwrap();
    let ocp = p.ocp(&params);
    // A perturbed iterate near the optimum (nodes and inputs perturbed independently: small
    // defects; a rollout of perturbed inputs would fall off the unstable upright).
    let u: Vec<f64> =
        tr.u.iter()
            .enumerate()
            .map(|(k, u)| u + 0.02 * (0.1 * k as f64).sin())
            .collect();
    let x: Vec<_> =
        tr.x.iter()
            .enumerate()
            .map(|(k, v)| {
                let mut xk = nalgebra::Vector4::from(*v);
                if k > 0 {
                    xk[1] += 1e-3 * (0.07 * k as f64).cos();
                    xk[3] += 1e-2 * (0.05 * k as f64).sin();
                }
                xk
            })
            .collect();
    // The optimum's multipliers: re-converge from the solution (a few iterations).
    let mut sqp = Sqp::new(
        ocp.clone(),
        SqpSettings::default(),
        NativeWithFallback::new(p.intervals),
    )
    .unwrap();
    let xs: Vec<_> = tr.x.iter().map(|v| nalgebra::Vector4::from(*v)).collect();
    sqp.set_guess(&xs, &tr.u, None).unwrap();
    sqp.solve(|_| {});
    let lam = sqp.lam().to_vec();
    sqp.set_guess(&x, &u, Some(&lam)).unwrap();
    sqp.linearize();
    let (delta, within) = sqp.equality_step().unwrap();
    assert_eq!(
        delta, 0.0,
        "reduced Hessian not positive definite near the optimum"
    );
    assert!(within, "the step leaves a bound");
    let step = sqp.step().clone();
    let qp = sqp.subproblem(delta).clone();
    let mut cl = ClarabelSolver::new(ClarabelSettings {
        tol: 1e-11,
        ..ClarabelSettings::default()
    })
    .unwrap();
    let mut sol = OcpSolution::new(p.intervals);
    let info = cl.solve(&qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved, "{info:?}");
    let scale = sol.u.iter().map(|u| u[0].abs()).fold(1e-3, f64::max);
    assert!(scale > 1e-3, "trivial step");
    for k in 0..p.intervals {
        assert!(
            (step.u[k][0] - sol.u[k][0]).abs() <= 1e-5 * scale,
            "du[{k}]: {} vs {}",
            step.u[k][0],
            sol.u[k][0]
        );
    }
}
