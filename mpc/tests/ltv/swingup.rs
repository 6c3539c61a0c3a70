//! The proof: with the true plant's mp, Jp, Br, Ks off by +-10 % from the design model
//! (plus the report's static friction and 2048-count encoders, velocities from a filtered
//! derivative), the open-loop replay of the swing-up sequence (with LQR on catch, as the
//! report does) fails to catch, while the LTV-MPC tracking the same sequence catches and
//! balances, with |V| <= 10 V and |theta| <= 120 deg throughout.
//!
//! The reference is the fixture's FHOCP-like swing-up on the design model (see `tests/common`:
//! the FHOCP code had not landed when this was written).

use crate::common::*;
use nalgebra::Vector4;
use qube_mpc::ltv::{
    JacobianRefresh, LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference,
};
use qube_plant::integrate::{steps, steps_sens};
use qube_plant::{Model, Params};

fn check(settings: LtvSettings, mismatch: [f64; 4]) {
    let r = swing_up_reference(4.0);
    assert!(r.t_catch < 1.5, "the reference itself must swing up");
    let m = Model::new(&Params::default());
    let p = mismatched(mismatch);

    let mut plant = Plant::new(&p, Vector4::zeros());
    let replay = run_replay(&r, &mut plant, 5.0, 1.0);
    assert!(
        replay.tail_alpha_err > 30f64.to_radians(),
        "{mismatch:?}: open-loop replay should fail here, ends {} deg from upright",
        replay.tail_alpha_err.to_degrees()
    );

    let tr = RefTrajectory::new(&m, &r.t, &r.x, &r.u).unwrap();
    let mut mpc = LtvMpc::new(
        m,
        settings,
        Reference::Trajectory(tr),
        NativeWithRescue::new(settings.horizon),
    )
    .unwrap();
    let mut plant = Plant::new(&p, Vector4::zeros());
    let st = run_mpc(&mut mpc, &mut plant, 5.0, 1.0, |_, _| {});
    assert!(
        st.tail_alpha_err < 5f64.to_radians(),
        "{mismatch:?}: MPC ends {} deg from upright",
        st.tail_alpha_err.to_degrees()
    );
    assert!(st.final_x[3].abs() < 0.5, "still moving: {:?}", st.final_x);
    assert!(st.max_v <= 10.0 + 1e-12, "|V| = {}", st.max_v);
    assert!(
        st.max_theta <= 120f64.to_radians(),
        "|theta| = {} deg",
        st.max_theta.to_degrees()
    );
    assert_eq!(st.fallbacks, 0, "{mismatch:?}: {:?}", st.first_fallback);
}

#[test]
fn mpc_catches_where_open_loop_replay_fails_2ms_grid() {
    let s = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    check(s, [0.1, 0.1, 0.1, 0.1]);
    check(s, [0.1, -0.1, 0.1, -0.1]);
}

/// The exact every-tick linearisation (the plain real-time iteration) catches too.
#[test]
fn mpc_with_every_tick_jacobians_catches() {
    let s = LtvSettings {
        realtime: false,
        jacobian_refresh: JacobianRefresh::EveryTick,
        ..Default::default()
    };
    check(s, [0.1, 0.1, 0.1, 0.1]);
}

/// The default shifted Jacobian refresh along the swing-up on a mismatched plant (encoder
/// quantisation, filtered-derivative velocities), checked against the exact linearisation at
/// every tick and stage: every defect is the exact RK4 forward step and the fresh stages carry
/// the exact sensitivities (both to rounding); a kept stage's `A_k`, `B_k` differ from the
/// exact ones at its nominal point by at most `3 tol` (the tolerance bounds the change of
/// `ts df/dx` at the stage's start, to which `A_k - I` is equal to first order in ts; the RK4
/// stage points move the Jacobian further: seen up to 2.1 tol); some stages are kept.
#[test]
fn shifted_jacobians_stay_close_to_the_exact_sensitivities() {
    check_shifted(LtvSettings {
        realtime: false,
        ..Default::default()
    });
}

/// The same on the swing-up campaign's grid (stages of 4 ms, one RK4 step each): the grid
/// stays put between its points (the first stage is one tick at every other tick), so a
/// stage's kept sensitivities stay at its time, and the defects are the exact forward steps
/// over each stage's own length. The per-tick tolerance allows a larger error on a 4 ms
/// step (bound below: about 1 % of `A_k - I`).
#[test]
fn shifted_jacobians_on_a_fixed_4ms_stage_grid() {
    check_shifted(LtvSettings {
        realtime: false,
        stage_ticks: 2,
        stage_steps: Some(1),
        horizon: 25,
        ..Default::default()
    });
}

fn check_shifted(s: LtvSettings) {
    let r = swing_up_reference(4.0);
    let m = Model::new(&Params::default());
    let JacobianRefresh::Shifted { tol, fresh_stages } = s.jacobian_refresh else {
        panic!("the default is the shifted refresh");
    };
    let tr = RefTrajectory::new(&m, &r.t, &r.x, &r.u).unwrap();
    let mut mpc = LtvMpc::new(
        m,
        s,
        Reference::Trajectory(tr),
        NativeWithRescue::new(s.horizon),
    )
    .unwrap();
    let mut plant = Plant::new(&mismatched([0.1, -0.1, 0.1, -0.1]), Vector4::zeros());
    let mut est = Estimator::new();
    let (th, al) = plant.encoders();
    mpc.reset(0.0, &est.update(th, al)).unwrap();
    let (mut worst_a, mut worst_b) = (0.0f64, 0.0f64);
    let ticks_run = (2.0 / TS) as usize;
    let mut short_first = 0;
    for _ in 0..ticks_run {
        let (th, al) = plant.encoders();
        let u = mpc.feedback(&est.update(th, al)).input().expect("solved");
        plant.step(u);
        mpc.prepare();
        let (xs, us) = (mpc.nominal_states(), mpc.nominal_inputs());
        for (k, st) in mpc.qp().stages.iter().enumerate() {
            let ticks = ((mpc.stage_time(k + 1) - mpc.stage_time(k)) / TS).round() as usize;
            assert!(
                ticks == s.stage_ticks || (k == 0 && ticks >= 1),
                "stage {k}: {ticks}"
            );
            short_first += usize::from(ticks < s.stage_ticks);
            let (h, n) = s.stage_integration(ticks);
            let exact = steps_sens(&m, s.integrator, &xs[k], us[k], h, n);
            let fwd = steps(&m, s.integrator, &xs[k], us[k], h, n);
            let ec = (st.c - (fwd - xs[k + 1])).amax();
            assert!(ec <= 1e-12, "stage {k}: defect off by {ec:e}");
            let (ea, eb) = ((st.a - exact.a).amax(), (st.b - exact.b).amax());
            if k < fresh_stages {
                assert!(ea <= 1e-12 && eb <= 1e-12, "fresh stage {k}: {ea:e} {eb:e}");
            }
            worst_a = worst_a.max(ea);
            worst_b = worst_b.max(eb);
        }
    }
    // one tick in `stage_ticks` is at a grid point
    let at_points = ticks_run - short_first;
    assert!(
        at_points.abs_diff(ticks_run / s.stage_ticks) <= 1,
        "{short_first}"
    );
    let c = mpc.jacobian_counts();
    // The tolerance is per tick (`ts df/dx`); a stage's step of `r` ticks scales the kept
    // error of `A_k - I` by `r` to first order and moves the RK4 points `r` times as far:
    // seen 2.1 tol with 2 ms steps, 11 tol with 4 ms steps.
    let (h, _) = s.stage_integration(s.stage_ticks);
    let r = h / TS;
    let bound = if r > 1.0 {
        4.0 * r * r * tol
    } else {
        3.0 * tol
    };
    assert!(
        worst_a <= bound && worst_b <= bound,
        "{worst_a:e} {worst_b:e}"
    );
    assert!(
        c.refreshed * 10 < c.stages * 9,
        "{} of {} stages recomputed",
        c.refreshed,
        c.stages
    );
    assert!(
        upright_err(plant.x[1]).abs() < 10f64.to_radians(),
        "not caught: {:?}",
        plant.x
    );
}

/// The swing-up campaign's controller: 25 stages of 4 ms, one RK4 step a stage.
#[test]
fn mpc_catches_where_open_loop_replay_fails_4ms_stages_one_step() {
    let s = LtvSettings {
        realtime: false,
        stage_ticks: 2,
        stage_steps: Some(1),
        horizon: 25,
        ..Default::default()
    };
    check(s, [0.1, 0.1, 0.1, 0.1]);
    check(s, [0.1, -0.1, 0.1, -0.1]);
}

#[test]
fn mpc_catches_where_open_loop_replay_fails_coarse_grid() {
    // N = 40 stages of 10 ms: a 0.4 s horizon
    let s = LtvSettings {
        realtime: false,
        stage_ticks: 5,
        horizon: 40,
        ..Default::default()
    };
    check(s, [0.1, 0.1, 0.1, 0.1]);
}
