//! Crossing +-pi: alpha is unwrapped inside, but neither an estimator that wraps alpha into
//! (-pi, pi] (so the upright estimate jumps between +pi and -pi every few ticks) nor an upright
//! reached on another 2 pi branch may produce a jump, a NaN or a QP failure.

use crate::common::*;
use nalgebra::Vector4;
use qube_mpc::ltv::{LtvMpc, LtvSettings, NativeWithRescue, Reference, TickOutcome};
use qube_plant::{Model, Params, State};
use std::f64::consts::{PI, TAU};

fn mpc() -> LtvMpc<NativeWithRescue> {
    let m = Model::new(&Params::default());
    let s = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    LtvMpc::new(
        m,
        s,
        Reference::set_point(&m, 0.0).unwrap(),
        NativeWithRescue::new(s.horizon),
    )
    .unwrap()
}

/// Balance from `x0` for `n` ticks on the mismatched plant, with its exact state (no encoder
/// quantisation: a count boundary met one tick earlier on another branch, by rounding, would
/// make the runs differ for a reason that has nothing to do with the branch) passed through
/// `map` as the estimate; returns inputs and the plant's alpha.
fn run(x0: State, n: usize, map: impl Fn(State) -> State) -> (Vec<f64>, Vec<f64>) {
    let mut c = mpc();
    let mut plant = Plant::new(&mismatched([0.1, -0.1, 0.1, -0.1]), x0);
    c.reset(0.0, &map(plant.x)).unwrap();
    let (mut us, mut al_tr) = (Vec::new(), Vec::new());
    for i in 0..n {
        let xh = map(plant.x);
        match c.feedback(&xh) {
            TickOutcome::Solved { u, .. } => {
                assert!(u.is_finite() && u.abs() <= 10.0 + 1e-12);
                us.push(u);
                plant.step(u);
            }
            o => panic!("tick {i}: {o:?} at estimate {xh:?}"),
        }
        al_tr.push(plant.x[1]);
        c.prepare();
    }
    (us, al_tr)
}

fn wrapped(x: State) -> State {
    Vector4::new(x[0], wrap(x[1]), x[2], x[3])
}

#[test]
fn a_wrapping_estimate_across_pi_gives_the_same_inputs_as_an_unwrapped_one() {
    // start just left of upright and swing through it: alpha crosses pi
    let x0 = Vector4::new(0.0, PI - 0.08, 0.0, 1.0);
    let (u_unwrapped, al) = run(x0, 1500, |x| x);
    let crossings = al
        .windows(2)
        .filter(|w| (w[0] - PI).signum() != (w[1] - PI).signum())
        .count();
    assert!(crossings >= 1, "the test must cross pi");
    let (u_wrapped, _) = run(x0, 1500, wrapped);
    let jumps = u_wrapped
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    for (i, (a, b)) in u_unwrapped.iter().zip(&u_wrapped).enumerate() {
        assert!((a - b).abs() < 1e-6, "tick {i}: {a} vs {b}");
    }
    assert!(jumps < 1.0, "input jumps by {jumps} V between ticks");
    assert!(upright_err(*al.last().unwrap()).abs() < 5f64.to_radians());
}

#[test]
fn an_upright_on_another_branch_is_balanced_where_it_is() {
    // upright reached clockwise (alpha = -pi) and after two full turns (alpha = 5 pi)
    for branch in [-PI, 5.0 * PI] {
        let x0 = Vector4::new(0.1, branch + 0.05, 0.0, -0.5);
        let (us, al) = run(x0, 1000, |x| x);
        let drift = al.iter().map(|a| (a - branch).abs()).fold(0.0, f64::max);
        assert!(
            drift < 15f64.to_radians(),
            "branch {branch}: drifted {drift} rad (unwinding?)"
        );
        // same physical state, same inputs, whichever branch
        let (us0, _) = run(Vector4::new(0.1, PI + 0.05, 0.0, -0.5), 1000, |x| x);
        let d = us
            .iter()
            .zip(&us0)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-6, "branch {branch}: inputs differ by {d}");
    }
}

#[test]
fn a_trajectory_reference_is_tracked_on_the_estimates_branch() {
    // the swing-up reference ends at +pi; the same start shifted by a full turn tracks the
    // reference shifted by 2 pi and gives the same inputs
    let r = swing_up_reference(2.0);
    let m = Model::new(&Params::default());
    let tr = qube_mpc::ltv::RefTrajectory::new(&m, &r.t, &r.x, &r.u).unwrap();
    let s = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    let mut a = LtvMpc::new(
        m,
        s,
        Reference::Trajectory(tr.clone()),
        NativeWithRescue::new(50),
    )
    .unwrap();
    let mut b = LtvMpc::new(m, s, Reference::Trajectory(tr), NativeWithRescue::new(50)).unwrap();
    let x0 = Vector4::new(0.0, 0.01, 0.0, 0.0);
    let x1 = Vector4::new(0.0, 0.01 + TAU, 0.0, 0.0);
    a.reset(0.0, &x0).unwrap();
    b.reset(0.0, &x1).unwrap();
    assert_eq!(b.alpha_offset(), TAU);
    let mut xa = x0;
    for i in 0..300 {
        let ua = a.tick(&xa).input().unwrap_or_else(|| panic!("tick {i} a"));
        let xb = Vector4::new(xa[0], xa[1] + TAU, xa[2], xa[3]);
        let ub = b.tick(&xb).input().unwrap_or_else(|| panic!("tick {i} b"));
        assert!((ua - ub).abs() < 1e-6, "tick {i}: {ua} vs {ub}");
        xa = qube_plant::integrate::step(&m, qube_plant::Method::Rk4, &xa, ua, TS);
    }
}
