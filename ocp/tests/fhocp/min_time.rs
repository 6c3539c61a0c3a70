//! Minimum time of the report's swing-up (`[min_time]`: 50 intervals of 4 RK4 substeps,
//! |V| <= 10 V, |theta| <= 120 deg, x_N = [0, pi, 0, 0]) by the two-phase search of
//! `qube_ocp::fhocp::min_time`, against the free-final-time optimum `T* = 0.40269 s` of the
//! same grid. `T*` is verified independently by the ignored test (a bisection to 1 us with
//! warm starts, `cargo test -p qube-ocp --release --test fhocp -- --ignored min_time::`), and
//! the envelope derivative the search rests on against finite differences of the optimum.

use crate::common::check_reaches_target;
use qube_ocp::fhocp::min_time::{horizon_slope, soft_problem, TERMINAL_WEIGHT};
use qube_ocp::fhocp::{initial_guess, min_time, min_time_bisection, Init, Problem};
use qube_ocp::nlp::{Sqp, SqpSettings, SqpStatus};
use qube_ocp::qp::RiccatiIpm;
use qube_plant::Params;

/// The grid's free-final-time optimum, from the ignored bisection below.
const T_STAR: f64 = 0.40269;

#[test]
fn minimum_time_is_within_0_1_percent_of_the_free_final_time_optimum() {
    let tr = min_time(
        &Problem::default(),
        &Params::default(),
        SqpSettings::default(),
        |_, _| {},
    )
    .unwrap();
    let t = tr.min_time_s.unwrap();
    // A verified trajectory of that length: an upper bound on T*, within 0.1 %.
    assert!((tr.horizon() - t).abs() < 1e-12);
    assert!(t >= T_STAR * (1.0 - 2e-5), "T = {t}");
    assert!(t <= T_STAR * (1.0 + 1e-3), "T = {t}");
    check_reaches_target(&tr);
}

#[test]
fn the_envelope_slope_matches_finite_differences_of_the_optimum() {
    // J(T) of the search's fixed-T problem at T = 0.45 s and T +- 0.1 ms.
    let p = Problem::default();
    let params = Params::default();
    let settings = SqpSettings {
        retry_infeasible_qp: true,
        ..SqpSettings::default()
    };
    let solve = |t: f64, guess: Option<(&[nalgebra::Vector4<f64>], &[f64])>| {
        let q = soft_problem(&p, t, TERMINAL_WEIGHT);
        let mut sqp = Sqp::new(q.ocp(&params), settings, RiccatiIpm::<4, 1>::new(50)).unwrap();
        let (x, u) = match guess {
            Some((x, u)) => (x.to_vec(), u.to_vec()),
            None => initial_guess(&q, &Init::Ramp).unwrap(),
        };
        sqp.set_guess(&x, &u, None).unwrap();
        let res = sqp.solve(|_| {});
        assert_eq!(res.status, SqpStatus::Solved, "T = {t}");
        (
            res.cost,
            horizon_slope(&sqp),
            sqp.x().to_vec(),
            sqp.u().to_vec(),
        )
    };
    let (_, slope, x, u) = solve(0.45, None);
    let h = 1e-4;
    let (jp, ..) = solve(0.45 + h, Some((&x, &u)));
    let (jm, ..) = solve(0.45 - h, Some((&x, &u)));
    let fd = (jp - jm) / (2.0 * h);
    assert!(slope < 0.0);
    assert!(
        (slope - fd).abs() <= 1e-3 * fd.abs(),
        "envelope {slope} vs fd {fd}"
    );
}

/// The independent reference: bisection on the terminal-constrained problem to 1 us, every
/// horizon warm-started from the last feasible one. Slow (each infeasible horizon runs the
/// SQP to its iteration limit).
#[test]
#[ignore]
fn fine_bisection_confirms_t_star_and_the_search() {
    let mut p = Problem::default();
    p.min_time.t_lo = 0.39;
    p.min_time.t_hi = 0.42;
    p.min_time.tol = 1e-6;
    let params = Params::default();
    let b = min_time_bisection(&p, &params, SqpSettings::default(), |_, _| {}).unwrap();
    let tb = b.min_time_s.unwrap();
    check_reaches_target(&b);
    assert!((tb - T_STAR).abs() <= 2e-6, "bisection T* = {tb}");
    let s = min_time(
        &Problem::default(),
        &params,
        SqpSettings::default(),
        |_, _| {},
    )
    .unwrap();
    let ts = s.min_time_s.unwrap();
    assert!(
        ts >= tb - 2e-6 && ts <= tb * (1.0 + 1e-3),
        "search {ts} vs bisection {tb}"
    );
}
