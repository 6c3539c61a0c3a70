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
use qube_mpc::ltv::{LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference};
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
