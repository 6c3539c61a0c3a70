//! The report's FHOCP (section 12) solved to KKT tolerance from each cold start (alpha ramp
//! and zero, single start, default settings), and the constraints checked on the 2 ms
//! re-simulation. The reference interior-point solver's local optima are 2753.55 (ramp
//! guess) and 2754.77 (zero guess); both starts must match or beat 2753.55.

use qube_ocp::fhocp::{
    multistart_guess, solve_with, Init, NativeWithFallback, Problem, Trajectory,
};
use qube_ocp::nlp::{SqpSettings, SqpStatus};
use qube_plant::Params;

/// The problem `p` from `init` with the default params, settings and QP backend.
fn solve(p: &Problem, init: &Init) -> Trajectory {
    crate::common::solve_nominal(p, init, SqpSettings::default())
}

fn check_solution(tr: &Trajectory) {
    assert_eq!(tr.status, SqpStatus::Solved, "{:?}", tr.kkt);
    assert!(tr.kkt.max() <= 1e-6, "{:?}", tr.kkt);
    assert!(tr.cost <= 2753.55, "cost {}", tr.cost);
    // Bounds on the 2 ms re-simulation of every interval.
    assert!((tr.resim.dt - 2e-3).abs() < 1e-15);
    assert_eq!(tr.resim.x.len(), 2501);
    assert!(
        tr.resim.max_abs_voltage <= 10.0 + 1e-9,
        "{}",
        tr.resim.max_abs_voltage
    );
    assert!(
        tr.resim.max_abs_theta <= 120f64.to_radians() + 1e-6,
        "max theta {} deg",
        tr.resim.max_abs_theta.to_degrees()
    );
    // The re-simulation reproduces the shooting nodes (zero defects) and ends upright.
    for (k, xk) in tr.x.iter().enumerate() {
        let r = tr.resim.x[10 * k];
        for i in 0..4 {
            assert!(
                (r[i] - xk[i]).abs() < 1e-6,
                "node {k} comp {i}: {} vs {}",
                r[i],
                xk[i]
            );
        }
    }
    let end = tr.resim.x.last().unwrap();
    assert!(
        (end[1] - std::f64::consts::PI).abs() < 0.05,
        "alpha(T) = {}",
        end[1]
    );
}

#[test]
fn report_problem_from_ramp_solves_to_kkt_tolerance_and_beats_the_reference() {
    let p = Problem::default();
    let init = Init::Ramp;
    let tr = solve(&p, &init);
    check_solution(&tr);
}

#[test]
fn report_problem_from_zero_solves_to_kkt_tolerance_and_beats_the_reference() {
    let p = Problem::default();
    let tr = solve(&p, &Init::Zero);
    check_solution(&tr);
}

/// Without the horizon continuation the same SQP from the ramp lands in the reference's
/// many-swing local optimum (2754.77): the continuation is what finds the better one.
#[test]
fn without_continuation_the_ramp_lands_in_the_many_swing_optimum() {
    let p = Problem::default();
    let tr = solve_with(
        &p,
        &Params::default(),
        &Init::Ramp,
        SqpSettings::default(),
        false,
        NativeWithFallback::new(p.intervals),
        |_| {},
    )
    .unwrap();
    assert_eq!(tr.status, SqpStatus::Solved, "{:?}", tr.kkt);
    assert!(tr.cost > 2753.55, "cost {}", tr.cost);
}

#[test]
fn early_arrival_ramp_guess_beats_the_reference_optimum() {
    let p = Problem::default();
    let init = multistart_guess(&p, &Params::default(), 2).unwrap();
    let tr = solve(&p, &init);
    check_solution(&tr);
}

/// The terminal-equality variant (`x_N = [0, pi, 0, 0]`): the continuation's short problem
/// drops the equality and its solution, followed by the target held, meets it, so both cold
/// starts reach the unconstrained optimum's swing-up (2680.109) with the equality holding.
#[test]
fn terminal_equality_variant_from_both_cold_starts() {
    let p = Problem {
        terminal_constraint: true,
        ..Problem::default()
    };
    for init in [Init::Ramp, Init::Zero] {
        let tr = solve(&p, &init);
        assert_eq!(tr.status, SqpStatus::Solved, "{:?}", tr.kkt);
        assert!(tr.kkt.max() <= 1e-6, "{:?}", tr.kkt);
        assert!(tr.cost <= 2680.2, "{}: cost {}", init.label(), tr.cost);
        let xn = tr.x.last().unwrap();
        for (v, t) in xn.iter().zip(p.target) {
            assert!((v - t).abs() <= 1e-6, "x_N {xn:?}");
        }
    }
}

/// Tighter arm bounds than the report's, from the ramp: the continuation's short problem
/// keeps 120 deg and the full problem meets the tight bound from an existing swing-up (with
/// the bound in the short problem, 50 deg ended in `LineSearchFailed` and 30 deg in a
/// 3677.19 local optimum).
#[test]
fn tight_arm_bounds_from_the_ramp() {
    for (th, best) in [(50.0, 2680.106421), (30.0, 2682.390250)] {
        let p = Problem {
            theta_max_deg: th,
            ..Problem::default()
        };
        let tr = solve(&p, &Init::Ramp);
        assert_eq!(tr.status, SqpStatus::Solved, "{th} deg: {:?}", tr.kkt);
        assert!(tr.kkt.max() <= 1e-6, "{:?}", tr.kkt);
        assert!((tr.cost - best).abs() < 1e-4, "{th} deg: cost {}", tr.cost);
        let max = tr.resim.max_abs_theta.to_degrees();
        assert!(max <= th + 1e-6, "{th} deg: resim max |theta| {max}");
    }
}
