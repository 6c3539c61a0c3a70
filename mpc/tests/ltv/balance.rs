//! LTV-MPC set-point balance on the mismatched "true" plant: theta_ref steps of pi/6, and the
//! report's robustness test of 9.5 (a 1 Hz, 0.3 rad sine disturbance entering while the arm
//! tracks theta_ref = pi/6; here added to the theta measurement).

use crate::common::*;
use nalgebra::Vector4;
use qube_mpc::ltv::{LtvMpc, LtvSettings, NativeWithRescue, Reference};
use qube_plant::{Model, Params};
use std::f64::consts::PI;

fn balance_mpc(settings: LtvSettings) -> LtvMpc<NativeWithRescue> {
    let m = Model::new(&Params::default());
    let r = Reference::set_point(&m, 0.0).unwrap();
    LtvMpc::new(m, settings, r, NativeWithRescue::new(settings.horizon)).unwrap()
}

/// Run with a theta_ref schedule; returns (stats, theta trace).
fn run_steps(
    settings: LtvSettings,
    mismatch: [f64; 4],
    schedule: &[(f64, f64)],
    duration: f64,
    dist: Option<(f64, f64, f64)>,
) -> (RunStats, Vec<(f64, f64, f64)>) {
    let mut mpc = balance_mpc(settings);
    let m = *mpc.model();
    let mut plant = Plant::new(
        &mismatched(mismatch),
        Vector4::new(0.0, PI - 0.05, 0.0, 0.0),
    );
    let mut est = Estimator::new();
    let n = (duration / TS).round() as usize;
    let mut st = RunStats::default();
    let mut trace = Vec::new();
    let (th, al) = plant.encoders();
    mpc.reset(0.0, &est.update(th, al)).unwrap();
    let mut current = f64::NAN;
    for i in 0..n {
        let t = i as f64 * TS;
        let th_ref = schedule
            .iter()
            .rev()
            .find(|(ts, _)| t >= *ts)
            .map_or(0.0, |s| s.1);
        if th_ref != current {
            mpc.set_reference(Reference::set_point(&m, th_ref).unwrap())
                .unwrap();
            current = th_ref;
        }
        let (mut th, al) = plant.encoders();
        if let Some((t0, amp, f)) = dist {
            if t >= t0 {
                th += amp * (2.0 * PI * f * (t - t0)).sin();
            }
        }
        let xh = est.update(th, al);
        let o = mpc.feedback(&xh);
        let u = st.tally(i, o, &mpc).unwrap_or(0.0);
        st.max_v = st.max_v.max(u.abs());
        plant.step(u);
        st.max_theta = st.max_theta.max(plant.x[0].abs());
        st.tail_alpha_err = st.tail_alpha_err.max(upright_err(plant.x[1]).abs());
        trace.push((t, plant.x[0], th_ref));
        mpc.prepare();
    }
    st.final_x = plant.x;
    (st, trace)
}

/// Largest |theta - theta_ref| over `[t0, t1)`.
fn tracking_err(trace: &[(f64, f64, f64)], t0: f64, t1: f64) -> f64 {
    trace
        .iter()
        .filter(|p| p.0 >= t0 && p.0 < t1)
        .map(|p| (p.1 - p.2).abs())
        .fold(0.0, f64::max)
}

fn check_steps(settings: LtvSettings, mismatch: [f64; 4]) {
    let sched = [(0.0, 0.0), (0.5, PI / 6.0), (2.5, -PI / 6.0), (4.5, 0.0)];
    let (st, trace) = run_steps(settings, mismatch, &sched, 6.5, None);
    assert_eq!(st.fallbacks, 0, "{:?}", st.first_fallback);
    assert!(st.max_v <= 10.0 + 1e-9);
    assert!(
        st.tail_alpha_err < 15f64.to_radians(),
        "pendulum left upright: {} deg",
        st.tail_alpha_err.to_degrees()
    );
    // settled on each step within 1.5 s (the arm has a cable spring and friction: 2 deg)
    for (t0, t1) in [(2.0, 2.5), (4.0, 4.5), (6.0, 6.5)] {
        let e = tracking_err(&trace, t0, t1);
        assert!(
            e < 3f64.to_radians(),
            "theta error {} deg on [{t0}, {t1})",
            e.to_degrees()
        );
    }
}

#[test]
fn set_point_steps_of_pi_over_6_on_the_2ms_grid() {
    let s = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    check_steps(s, [0.1, -0.1, 0.1, -0.1]);
    check_steps(s, [-0.1, 0.1, -0.1, 0.1]);
}

#[test]
fn set_point_steps_on_a_coarse_long_horizon() {
    let s = LtvSettings {
        realtime: false,
        stage_ticks: 5,
        horizon: 40,
        ..Default::default()
    };
    check_steps(s, [0.1, 0.1, 0.1, 0.1]);
}

#[test]
fn robustness_disturbance_of_9_5() {
    let s = LtvSettings {
        realtime: false,
        ..Default::default()
    };
    let (st, _) = run_steps(
        s,
        [0.1, 0.1, -0.1, -0.1],
        &[(0.0, 0.0), (0.5, PI / 6.0)],
        5.0,
        Some((2.0, 0.3, 1.0)),
    );
    assert_eq!(st.fallbacks, 0, "{:?}", st.first_fallback);
    assert!(st.max_v <= 10.0 + 1e-9);
    assert!(
        st.tail_alpha_err < 20f64.to_radians(),
        "pendulum fell: {} deg",
        st.tail_alpha_err.to_degrees()
    );
    assert!(st.max_theta < 120f64.to_radians());
}
