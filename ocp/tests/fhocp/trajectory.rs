//! The trajectory file and its API on a short swing problem (fast), and the exact-Hessian
//! SQP against Gauss-Newton on it.

use crate::common::{check_at_target_within_bounds, check_reaches_target, solve_nominal};
use qube_ocp::fhocp::{Init, Problem, Trajectory};
use qube_ocp::nlp::{HessianKind, SqpSettings, SqpStatus};
use qube_plant::Params;

fn short() -> Problem {
    Problem {
        horizon: 1.0,
        intervals: 50,
        substeps: 4,
        ..Problem::default()
    }
}

#[test]
fn trajectory_round_trips_and_interpolates() {
    let p = short();
    let tr = solve_nominal(&p, &Init::Zero, SqpSettings::default());
    assert_eq!(tr.status, SqpStatus::Solved, "{:?}", tr.kkt);
    assert!(tr.kkt.max() <= 1e-6);
    let dir = std::env::temp_dir().join(format!("qube_fhocp_traj_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("t.json");
    tr.save(&path).unwrap();
    let back = Trajectory::load(&path).unwrap();
    assert_eq!(back, tr);
    // Voltage held per interval, zero outside the horizon.
    for k in 0..tr.u.len() {
        let t = tr.t[k] + 0.3 * tr.dt;
        assert_eq!(back.voltage_at(t), tr.u[k]);
        assert_eq!(back.voltage_at(tr.t[k] + 1e-9), tr.u[k]);
    }
    assert_eq!(back.voltage_at(-0.1), 0.0);
    assert_eq!(back.voltage_at(tr.horizon() + 0.1), 0.0);
    // State at the nodes = nodes (feasible solution), midpoints interpolate the resim.
    for (k, xk) in tr.x.iter().enumerate() {
        let s = back.state_at(tr.t[k]);
        for i in 0..4 {
            assert!((s[i] - xk[i]).abs() < 1e-6, "node {k}");
        }
    }
    let (a, b) = (tr.resim.x[7], tr.resim.x[8]);
    let s = back.state_at(7.5 * tr.resim.dt);
    for i in 0..4 {
        assert!((s[i] - 0.5 * (a[i] + b[i])).abs() < 1e-12);
    }
    // The summary drops the arrays but keeps the scalars.
    let sum = tr.summary();
    assert!(sum.get("u").is_none() && sum.get("x").is_none());
    assert_eq!(sum["status"], "Solved");
    assert_eq!(sum["intervals"], 50);
    // A corrupted file is an error naming it.
    std::fs::write(dir.join("bad.json"), "{\"status\": 3}").unwrap();
    let e = Trajectory::load(dir.join("bad.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.json"), "{e}");
    // Warm start from the saved file converges immediately.
    let warm = solve_nominal(
        &p,
        &Init::Trajectory(Box::new(back)),
        SqpSettings::default(),
    );
    assert_eq!(warm.status, SqpStatus::Solved);
    assert!(warm.iterations <= 2, "{} iterations", warm.iterations);
    assert!((warm.cost - tr.cost).abs() < 1e-6 * tr.cost);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn exact_hessian_needs_far_fewer_iterations_than_gauss_newton() {
    let p = short();
    let exact = solve_nominal(&p, &Init::Zero, SqpSettings::default());
    assert_eq!(exact.status, SqpStatus::Solved);
    let gn_settings = SqpSettings {
        hessian: HessianKind::GaussNewton,
        max_iter: 3 * exact.iterations.max(10),
        ..SqpSettings::default()
    };
    let gn = solve_nominal(&p, &Init::Zero, gn_settings);
    assert!(
        gn.status != SqpStatus::Solved || gn.iterations > exact.iterations,
        "GN {} its vs exact {}",
        gn.iterations,
        exact.iterations
    );
}

#[test]
fn terminal_equality_of_the_min_time_subproblem_is_met() {
    // One horizon of the minimum-time bisection: x_N = [0, pi, 0, 0] in 1 s.
    let p = Problem::default().min_time_problem(1.0);
    let settings = SqpSettings {
        stop_when_feasible: true,
        max_iter: 400,
        ..SqpSettings::default()
    };
    let tr = solve_nominal(&p, &Init::Ramp, settings);
    // At the target within the bounds on the re-simulation, whose end state agrees too
    // (defects ~ 0).
    check_reaches_target(&tr);
    let target = [0.0, std::f64::consts::PI, 0.0, 0.0];
    let end = tr.resim.x.last().unwrap();
    for i in 0..4 {
        assert!(
            (end[i] - target[i]).abs() <= 1e-5,
            "resim x_N[{i}] = {}",
            end[i]
        );
    }
}

/// Minimum time of the report's swing-up under |V| <= 10 V, |theta| <= 120 deg: an
/// independent solver reports T* ~ 0.403 s. The bisection (tolerance 2 ms) must come within
/// 10 ms of it with a verified trajectory (terminal state reached, bounds on the resim).
#[test]
fn minimum_time_is_close_to_the_independent_solver() {
    let p = Problem::default();
    let tr = qube_ocp::fhocp::min_time(&p, &Params::default(), SqpSettings::default(), |_, _| {})
        .unwrap();
    let t = tr.min_time_s.unwrap();
    assert!((0.395..=0.413).contains(&t), "T = {t}");
    check_at_target_within_bounds(&tr);
}
