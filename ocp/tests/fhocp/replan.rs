//! Warm re-plans of the FHOCP from arbitrary states (`qube_ocp::fhocp::replan`): from states
//! near the current plan (shifted), from a seeded sample of arbitrary states (the library),
//! the typed statuses (arm bound, deadline, bad request), a shortened horizon, new plant
//! parameters, the target's upright branch and the plan library's file and growth. Every
//! solved plan is checked on its 2 ms re-simulation. The 1000-state sweeps that give the
//! figures in `docs/benchmarks.md` are `cargo run --release -p qube-ocp --example
//! replan_sweep`.

use nalgebra::Vector4;
use qube_ocp::fhocp::library::{nearest_upright, PlanLibrary};
use qube_ocp::fhocp::{
    Problem, ReplanSettings, ReplanStatus, Replanner, Request, Start, StartUsed, Trajectory,
};
use qube_ocp::nlp::SqpStatus;
use qube_plant::{Model, Params, State};
use qube_testkit::replan_states;
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;
use std::time::{Duration, Instant};

fn replanner() -> Replanner {
    Replanner::new(
        &Problem::replanning(),
        &Params::default(),
        ReplanSettings::default(),
    )
    .unwrap()
}

/// A solved plan from `x0`: KKT tolerance, starting at `x0`, bounds on the 2 ms
/// re-simulation (each interval from its node), which meets the next node, ending near its
/// upright.
fn check_plan(tr: &Trajectory, x0: &State, what: &str) {
    assert_eq!(tr.status, SqpStatus::Solved, "{what}: {:?}", tr.kkt);
    assert!(tr.kkt.max() <= 1e-6, "{what}: {:?}", tr.kkt);
    assert!((tr.resim.dt - 2e-3).abs() < 1e-15, "{what}");
    assert_eq!(tr.resim.x.len(), 10 * tr.u.len() + 1, "{what}");
    for i in 0..4 {
        assert_eq!(tr.x[0][i], x0[i], "{what}: x_0");
        assert_eq!(tr.resim.x[0][i], x0[i], "{what}: resim x_0");
    }
    let th = tr.problem.theta_max_deg.to_radians();
    let max_th = tr.resim.x.iter().map(|x| x[0].abs()).fold(0.0, f64::max);
    assert!(
        max_th <= th + 1e-9,
        "{what}: max |theta| {}",
        max_th.to_degrees()
    );
    let max_v = tr.u.iter().map(|v| v.abs()).fold(0.0, f64::max);
    assert!(
        max_v <= tr.problem.voltage_max + 1e-9,
        "{what}: max |V| {max_v}"
    );
    let target = tr.problem.target;
    assert!(
        (target[1] - nearest_upright(target[1])).abs() < 1e-9,
        "{what}: target {target:?}"
    );
    for k in 0..tr.u.len() {
        let (r, x) = (tr.resim.x[10 * (k + 1)], tr.x[k + 1]);
        for i in 0..4 {
            assert!(
                (r[i] - x[i]).abs() < 1e-5,
                "{what}: node {k}: {r:?} vs {x:?}"
            );
        }
    }
    let end = tr.x.last().unwrap();
    assert!(
        (end[1] - target[1]).abs() < 0.1,
        "{what}: alpha(T) {} vs {}",
        end[1],
        target[1]
    );
}

/// The arbitrary states: |theta| <= 90 deg, any alpha, |rates| <= 10 rad/s.
fn arbitrary_states(n: usize, seed: u64) -> Vec<State> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| State::from(replan_states::arbitrary_state(&mut rng)))
        .collect()
}

#[test]
fn warm_replans_from_states_near_the_shifted_plan() {
    let mut rp = replanner();
    let mut plan = rp.new_plan();
    let rest = Vector4::zeros();
    let o = rp.replan(&Request::new(rest, Start::Library), &mut plan);
    assert_eq!(o.status, ReplanStatus::Solved);
    check_plan(&plan, &rest, "from rest");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut out = rp.new_plan();
    for i in 0..12 {
        let te = (rng.random_range(0.0..1.8f64) / 0.02).round() * 0.02;
        let d = Vector4::from(replan_states::perturbation(&mut rng));
        let x0 = Vector4::from(plan.state_at(te)) + d;
        let start = Start::Shifted {
            plan: &plan,
            elapsed: te,
        };
        let o = rp.replan(&Request::new(x0, start), &mut out);
        let what = format!("state {i} at {te} s");
        assert_eq!(o.status, ReplanStatus::Solved, "{what}: {o:?}");
        check_plan(&out, &x0, &what);
        assert_eq!(out.problem.target, plan.problem.target, "{what}");
        assert!(o.iterations <= 80, "{what}: {o:?}");
    }
}

#[test]
fn cold_replans_from_a_seeded_sample_of_arbitrary_states() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    for (i, x0) in arbitrary_states(20, 17).iter().enumerate() {
        let o = rp.replan(&Request::new(*x0, Start::Library), &mut out);
        let what = format!("state {i} {x0:?}");
        assert_eq!(o.status, ReplanStatus::Solved, "{what}: {o:?}");
        assert!(matches!(o.start, StartUsed::Library { .. }), "{what}");
        check_plan(&out, x0, &what);
        // The upright is one of the three around alpha0.
        let u0 = nearest_upright(x0[1]);
        let t = out.problem.target[1];
        assert!((t - u0).abs() < 2.0 * PI + 1e-9, "{what}: target {t}");
    }
}

#[test]
fn arm_bound_statuses_and_bad_requests_plan_nothing() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    let beyond = Vector4::new(125f64.to_radians(), 0.0, 0.0, 0.0);
    let o = rp.replan(&Request::new(beyond, Start::Library), &mut out);
    assert_eq!(o.status, ReplanStatus::OutsideArmBound);
    assert_eq!(o.iterations, 0);
    // 115 deg moving out at 10 rad/s: even full braking passes 120 deg.
    let out_fast = Vector4::new(115f64.to_radians(), 0.3, 10.0, 0.0);
    let o = rp.replan(&Request::new(out_fast, Start::Library), &mut out);
    assert_eq!(o.status, ReplanStatus::ArmBoundUnavoidable);
    // The same speed towards the centre is plannable.
    let in_fast = Vector4::new(115f64.to_radians(), 0.3, -10.0, 0.0);
    let o = rp.replan(&Request::new(in_fast, Start::Library), &mut out);
    assert_eq!(o.status, ReplanStatus::Solved, "{o:?}");
    check_plan(&out, &in_fast, "towards the centre");
    let nan = Vector4::new(f64::NAN, 0.0, 0.0, 0.0);
    let req = Request::new(nan, Start::Library);
    assert_eq!(
        rp.replan(&req, &mut out).status,
        ReplanStatus::InvalidRequest
    );
    assert!(rp.check_request(&req).unwrap().to_string().contains("x0"));
    let too_long = Request {
        intervals: Some(101),
        ..Request::new(Vector4::zeros(), Start::Library)
    };
    assert_eq!(
        rp.replan(&too_long, &mut out).status,
        ReplanStatus::InvalidRequest
    );
    assert!(rp
        .check_request(&too_long)
        .unwrap()
        .to_string()
        .contains("101"));
}

#[test]
fn the_full_braking_check_matches_the_solver_near_the_arm_bound() {
    // Either side of the braking limit at 10 rad/s: the largest start angle from which full
    // braking keeps 120 deg, found by bisection, is plannable just inside and refused just
    // outside.
    let rp = replanner();
    let model = Model::new(&Params::default());
    let th = 120f64.to_radians();
    let p = rp.problem();
    let ok = |a: f64| {
        let x = Vector4::new(a, 0.0, 10.0, 0.0);
        qube_ocp::fhocp::replan::arm_bound_reachable(&model, &x, th, p.voltage_max, p.dt(), 10)
    };
    let (mut lo, mut hi) = (90f64.to_radians(), th);
    assert!(ok(lo) && !ok(hi));
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let mut rp = replanner();
    let mut out = rp.new_plan();
    let inside = Vector4::new(lo - 2f64.to_radians(), 0.0, 10.0, 0.0);
    let o = rp.replan(&Request::new(inside, Start::Library), &mut out);
    assert_eq!(
        o.status,
        ReplanStatus::Solved,
        "{:.2} deg: {o:?}",
        lo.to_degrees()
    );
    check_plan(&out, &inside, "inside the braking limit");
    let outside = Vector4::new(hi + 0.5f64.to_radians(), 0.0, 10.0, 0.0);
    let o = rp.replan(&Request::new(outside, Start::Library), &mut out);
    assert_eq!(o.status, ReplanStatus::ArmBoundUnavoidable);
}

#[test]
fn a_passed_deadline_is_a_typed_status() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    let x0 = Vector4::new(0.3, 1.0, 4.0, -6.0);
    let req = Request {
        deadline: Some(Instant::now()),
        ..Request::new(x0, Start::Library)
    };
    let o = rp.replan(&req, &mut out);
    assert_eq!(o.status, ReplanStatus::DeadlineExceeded);
    // A generous deadline is met, and the same solver keeps working after a missed one.
    let req = Request {
        deadline: Some(Instant::now() + Duration::from_secs(10)),
        ..Request::new(x0, Start::Library)
    };
    let o = rp.replan(&req, &mut out);
    assert_eq!(o.status, ReplanStatus::Solved, "{o:?}");
    check_plan(&out, &x0, "after a missed deadline");
}

#[test]
fn shortened_horizon_and_new_parameters() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    let x0 = Vector4::new(-0.4, 2.5, 1.0, 3.0);
    let req = Request {
        intervals: Some(75),
        ..Request::new(x0, Start::Library)
    };
    let o = rp.replan(&req, &mut out);
    assert_eq!(o.status, ReplanStatus::Solved, "{o:?}");
    assert_eq!((out.u.len(), out.x.len()), (75, 76));
    assert!((out.horizon() - 1.5).abs() < 1e-12);
    check_plan(&out, &x0, "1.5 s horizon");
    let mut heavy = Params::default();
    heavy.mp *= 1.1;
    heavy.Km *= 0.9;
    let req = Request {
        params: Some(&heavy),
        ..Request::new(x0, Start::Library)
    };
    let o = rp.replan(&req, &mut out);
    assert_eq!(o.status, ReplanStatus::Solved, "{o:?}");
    assert_eq!(out.params, heavy);
    check_plan(&out, &x0, "mp x 1.1, Km x 0.9");
    // The plan is the heavier plant's: it re-simulates defect-free with those parameters.
    let ocp = out.problem.ocp(&heavy);
    let x = ocp.rollout(&out.u);
    let d = x
        .iter()
        .zip(&out.x)
        .map(|(a, b)| (a - Vector4::from(*b)).amax())
        .fold(0.0, f64::max);
    assert!(d < 1e-6, "defect {d}");
}

#[test]
fn unwrapped_alpha_plans_to_an_upright_of_its_own_branch() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    // Two revolutions on: the same state up to 4 pi.
    for x0 in [
        Vector4::new(0.2, 4.0 * PI + 0.3, 0.0, 2.0),
        Vector4::new(0.2, 0.3, 0.0, 2.0),
    ] {
        let o = rp.replan(&Request::new(x0, Start::Library), &mut out);
        assert_eq!(o.status, ReplanStatus::Solved, "{o:?}");
        check_plan(&out, &x0, "unwrapped alpha");
        let k = ((out.problem.target[1] - PI) / (2.0 * PI)).round();
        let k0 = ((x0[1] - PI) / (2.0 * PI)).round();
        assert!((k - k0).abs() <= 1.0, "target {:?}", out.problem.target);
    }
}

#[test]
fn the_pendulum_model_is_odd_under_the_mirror_the_library_uses() {
    let m = Model::new(&Params::default());
    for (x, u) in [
        (Vector4::new(0.3, 2.2, -1.5, 6.0), 4.0),
        (Vector4::new(-1.1, -0.4, 3.0, -9.0), -7.5),
    ] {
        let (f, fm) = (m.f(&x, u), m.f(&-x, -u));
        assert!((f + fm).amax() < 1e-12 * f.amax());
        let shifted = Vector4::new(x[0], x[1] + 2.0 * PI, x[2], x[3]);
        assert!((m.f(&shifted, u) - f).amax() < 1e-9 * f.amax());
    }
}

#[test]
fn the_library_round_trips_and_grows() {
    let mut rp = replanner();
    assert_eq!(rp.library().plans.len(), 1);
    let grown = rp.extend_library(&[Vector4::new(0.5, 0.0, 0.0, 0.0)]);
    assert_eq!(grown, 1);
    assert_eq!(rp.library().plans.len(), 2);
    let dir = std::env::temp_dir().join(format!("qube_replan_lib_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("lib.json");
    rp.library().save(&path).unwrap();
    let back = PlanLibrary::load(&path).unwrap();
    assert_eq!(&back, rp.library());
    // A replanner from the loaded library, without the seed solve.
    let mut again = Replanner::with_library(
        &Problem::replanning(),
        &Params::default(),
        ReplanSettings::default(),
        back,
    )
    .unwrap();
    let mut out = again.new_plan();
    let x0 = Vector4::new(0.45, 0.1, 0.0, 0.0);
    let o = again.replan(&Request::new(x0, Start::Library), &mut out);
    assert_eq!(o.status, ReplanStatus::Solved, "{o:?}");
    // A library on another grid is refused; a broken file names itself.
    let mut other = rp.library().clone();
    other.dt = 0.01;
    assert!(again.set_library(other).is_err());
    std::fs::write(dir.join("bad.json"), "{\"dt\": 1}").unwrap();
    let e = PlanLibrary::load(dir.join("bad.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.json"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// States of the 1000-state cold sweep (`examples/replan_sweep.rs`, seed 1) that once failed:
/// arms moving fast, towards the bound or through the centre, the pendulum near hanging.
/// They take the longer direct solve, braking or a longer polish.
#[test]
fn hard_states_of_the_cold_sweep_solve() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    for x0 in [
        [
            1.4962133746508521,
            0.5586292806708362,
            8.912554050361674,
            -4.403016422712662,
        ],
        [
            0.9546949495429009,
            0.5111098125703211,
            7.992153093235,
            -2.4138537208781097,
        ],
        [
            -1.3487047815783748,
            -0.8656067699613521,
            -9.622853847755302,
            3.867239809030192,
        ],
        [
            -0.09101185926492304,
            0.319333197015538,
            7.203719792896134,
            -0.9566252621639926,
        ],
        [
            0.9785233452108217,
            0.5099866038072398,
            7.349650902700766,
            -7.960373278364514,
        ],
    ] {
        let x0 = Vector4::from(x0);
        let o = rp.replan(&Request::new(x0, Start::Library), &mut out);
        let what = format!("{x0:?}");
        assert_eq!(o.status, ReplanStatus::Solved, "{what}: {o:?}");
        check_plan(&out, &x0, &what);
    }
}

#[test]
fn full_braking_stops_the_arm_inside_the_bound() {
    let model = Model::new(&Params::default());
    let x0 = Vector4::new(1.0, 0.4, 8.0, -2.0);
    let (mut x, mut u) = (vec![State::zeros(); 101], vec![0.0; 100]);
    let k = qube_ocp::fhocp::replan::brake(&model, &x0, 10.0, 0.02, 4, &mut x, &mut u);
    assert!((1..20).contains(&k), "{k} intervals");
    assert_eq!(x[0], x0);
    assert!(u[..k].iter().all(|&v| v == -10.0));
    // Still moving outwards until the last interval, stopped (rate reversed) after it.
    assert!(x[..k].iter().all(|s| s[2] > 0.0));
    assert!(x[k][2] <= 0.0);
    assert!(x[k][0] > x0[0] && x[k][0] < 120f64.to_radians());
    // It agrees with the feasibility check that uses the same braking.
    let p = Problem::replanning();
    assert!(qube_ocp::fhocp::replan::arm_bound_reachable(
        &model,
        &x0,
        120f64.to_radians(),
        p.voltage_max,
        p.dt(),
        4
    ));
}

/// The cold figure: 1000 arbitrary states of the distribution (seed 1),
/// every re-plan Solved within the bounds on the 2 ms re-simulation. Slow (a minute in
/// release): `cargo test --release -p qube-ocp --test fhocp -- --ignored replan::`.
#[test]
#[ignore]
fn every_one_of_1000_arbitrary_states_replans() {
    let mut rp = replanner();
    let mut out = rp.new_plan();
    let mut failed = Vec::new();
    for x0 in arbitrary_states(1000, 1) {
        let o = rp.replan(&Request::new(x0, Start::Library), &mut out);
        let th = out.problem.theta_max_deg.to_radians();
        let within = out.resim.max_abs_theta <= th + 1e-9
            && out.resim.max_abs_voltage <= out.problem.voltage_max + 1e-9;
        if o.status != ReplanStatus::Solved || !within {
            failed.push(format!("{x0:?}: {o:?}"));
        }
    }
    assert!(
        failed.is_empty(),
        "{} failed:\n{}",
        failed.len(),
        failed.join("\n")
    );
}
