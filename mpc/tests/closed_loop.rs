//! Closed-loop simulation of the report's section 8 schemes and the EKF of section 11 on the
//! "true" plant: `qube_plant::sim::Simulator` (nonlinear model, RK4 at 0.5 ms substeps,
//! encoder quantisation to 2048 counts/rev, input saturation at 10 V).
//!
//! Every gain and estimator comes from `Designs::compute(&Params::default(), ..)`, i.e. the
//! same path the CLI and the runtime use.

use nalgebra::{Vector2, Vector4};
use qube_mpc::design::Designs;
use qube_mpc::estimators::{Estimator, FilteredDerivative, LinearObserver};
use qube_mpc::spec::DesignSpec;
use qube_plant::sim::{SimConfig, Simulator};
use qube_plant::{Params, State};
use std::f64::consts::PI;

const COUNT: f64 = 2.0 * PI / 2048.0;

struct Outcome {
    max_abs_u: f64,
    final_alpha_err: f64,
    final_theta: f64,
}

/// Balance from `alpha = pi - 5 deg` for 10 s with `u = -K (xhat - x_ref)`; the raw
/// (unclamped) command is recorded so the test can check it never asked for more than 10 V.
fn balance(est: &mut dyn Estimator, k: &nalgebra::RowVector4<f64>, x_reset: &State) -> Outcome {
    let p = Params::default();
    let mut sim = Simulator::new(&p, &SimConfig::default()).unwrap();
    let x0 = State::new(0.0, PI - 5f64.to_radians(), 0.0, 0.0);
    sim.reset(&x0);
    est.reset(x_reset);
    let x_ref = Vector4::new(0.0, PI, 0.0, 0.0);
    let mut meas = sim.measurement();
    let (mut u_prev, mut max_abs_u) = (0.0, 0.0_f64);
    let mut final_alpha_err = 0.0_f64;
    let n = 5000;
    for i in 0..n {
        let xh = *est.update(&Vector2::new(meas.theta, meas.alpha), u_prev);
        let u = -(k * (xh - x_ref))[0];
        assert!(u.is_finite());
        max_abs_u = max_abs_u.max(u.abs());
        let u_applied = u.clamp(-p.Vsat, p.Vsat);
        meas = sim.step(u_applied);
        u_prev = u_applied;
        if i >= n - 500 {
            final_alpha_err = final_alpha_err.max((sim.state()[1] - PI).abs());
        }
    }
    Outcome {
        max_abs_u,
        final_alpha_err,
        final_theta: sim.state()[0],
    }
}

fn six_pairs(report_init: bool) {
    let d = Designs::compute(&Params::default(), &DesignSpec::default()).unwrap();
    // Hand-over: every estimator starts from the measured angles with zero velocities. With
    // `report_init` the observers start as in 8.2.4 instead, at the upright position with zero
    // velocities: the first innovation (5 deg) through the fast Luenberger gain then asks for
    // more than 10 V for a few samples and the saturation of the simulator clips it.
    let start = State::new(0.0, PI - 5f64.to_radians(), 0.0, 0.0);
    let obs_start = if report_init { d.x_up() } else { start };
    let regulators = [("PP", d.place.k), ("LQR", d.lqr.k)];
    for (rname, k) in regulators {
        let mut fd: FilteredDerivative = d.filtered_derivative();
        let mut lu: LinearObserver = d.luenberger_observer();
        let mut kf: LinearObserver = d.kalman_observer();
        // The EKF (section 11) is not one of the six pairs, but it must balance too.
        let mut ekf = d.ekf().unwrap();
        let ests: [(&str, &mut dyn Estimator, State); 4] = [
            ("FD", &mut fd, start),
            ("Luenberger", &mut lu, obs_start),
            ("KF", &mut kf, obs_start),
            ("EKF", &mut ekf, obs_start),
        ];
        for (ename, est, reset) in ests {
            let o = balance(est, &k, &reset);
            eprintln!(
                "{ename:>10} + {rname:<3} (report init {report_init}): max |u| {:.3} V, last-second max |alpha - pi| {:.4} deg, final theta {:.2} deg",
                o.max_abs_u,
                o.final_alpha_err.to_degrees(),
                o.final_theta.to_degrees()
            );
            if !report_init {
                assert!(
                    o.max_abs_u <= 10.0,
                    "{ename}+{rname}: asked for {} V",
                    o.max_abs_u
                );
            }
            assert!(
                o.final_alpha_err < 1f64.to_radians(),
                "{ename}+{rname}: {} deg",
                o.final_alpha_err.to_degrees()
            );
            assert!(
                o.final_theta.abs() < 20f64.to_radians(),
                "{ename}+{rname}: theta {}",
                o.final_theta
            );
        }
    }
}

#[test]
fn six_regulator_observer_pairs_balance_from_5_deg() {
    six_pairs(false);
}

#[test]
fn six_pairs_also_balance_with_the_reports_observer_initialisation() {
    six_pairs(true);
}

#[test]
fn ekf_tracks_a_full_swing_within_one_encoder_count() {
    let p = Params::default();
    let d = Designs::compute(&p, &DesignSpec::default()).unwrap();
    let mut ekf = d.ekf().unwrap();
    let mut sim = Simulator::new(&p, &SimConfig::default()).unwrap();
    // Released just off upright: the pendulum falls through the bottom and swings back up,
    // with an arm excitation on top. The EKF starts with the wrong velocities.
    let x0 = State::new(0.0, PI - 0.05, 0.0, 0.0);
    sim.reset(&x0);
    ekf.reset(&State::new(0.0, PI - 0.05, 1.0, -2.0));
    let mut meas = sim.measurement();
    let mut u_prev = 0.0;
    let (mut max_angle_err, mut max_vel_err) = (0.0_f64, 0.0_f64);
    let (mut cos_min, mut cos_max) = (f64::INFINITY, f64::NEG_INFINITY);
    let n = 3000; // 6 s
    for i in 0..n {
        let xh = *ekf.update(&Vector2::new(meas.theta, meas.alpha), u_prev);
        let x = sim.state();
        let t = i as f64 * p.Ts;
        if t > 0.5 {
            max_angle_err = max_angle_err
                .max((xh[0] - x[0]).abs())
                .max((xh[1] - x[1]).abs());
            max_vel_err = max_vel_err
                .max((xh[2] - x[2]).abs())
                .max((xh[3] - x[3]).abs());
        }
        cos_min = cos_min.min(x[1].cos());
        cos_max = cos_max.max(x[1].cos());
        let u = 2.0 * (2.0 * PI * 0.7 * t).sin();
        meas = sim.step(u);
        u_prev = u;
    }
    eprintln!(
        "EKF: cos(alpha) range [{cos_min:.4}, {cos_max:.4}], max angle error {:.3} counts, max velocity error {:.4} rad/s",
        max_angle_err / COUNT,
        max_vel_err
    );
    // A full swing: from near upright (cos = -1) through hanging down (cos = 1).
    assert!(
        cos_min < -0.99 && cos_max > 0.99,
        "cos(alpha) range [{cos_min}, {cos_max}]"
    );
    assert!(
        max_angle_err < COUNT,
        "angle error {} counts",
        max_angle_err / COUNT
    );
    assert!(max_vel_err < 0.5, "velocity error {max_vel_err}");
    // The exposed linearisation is the one of the last prediction step.
    let (a, b) = ekf.linearisation();
    assert!(a.iter().all(|v| v.is_finite()) && b.iter().all(|v| v.is_finite()));
}
