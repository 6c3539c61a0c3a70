//! The LTV-MPC on a reference of one's own: balance upright while the arm follows a slow
//! sine, theta_ref(t) = 0.4 sin(2 pi 0.2 t) rad for 8 s, given to the MPC as a sampled
//! trajectory (`RefTrajectory`: states and holding inputs on the 2 ms grid), closed around
//! the nominal model integrated by RK4 (exact state feedback, no estimator: the MPC alone).
//!
//! `cargo run --release -p qube-mpc --example ltv_custom_reference` prints the tracking
//! error, the largest pendulum excursion and voltage, QP iterations and fallbacks.

use nalgebra::Vector4;
use qube_mpc::ltv::{
    hold_input, LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference, TickOutcome,
};
use qube_plant::integrate::{step, Method};
use qube_plant::{Model, Params, State};
use std::f64::consts::{PI, TAU};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let m = Model::new(&Params::default());
    // Simulated time: no wall-clock QP budget (a loaded machine would trip it).
    let s = LtvSettings {
        realtime: false,
        ..LtvSettings::default()
    };
    let (amp, f, dur) = (0.4, 0.2, 8.0);
    let n = (dur / s.ts).round() as usize;
    let t: Vec<f64> = (0..=n).map(|i| i as f64 * s.ts).collect();
    let x: Vec<State> = t
        .iter()
        .map(|&t| {
            Vector4::new(
                amp * (TAU * f * t).sin(),
                PI,
                amp * TAU * f * (TAU * f * t).cos(),
                0.0,
            )
        })
        .collect();
    let u: Vec<f64> = x.iter().take(n).map(|x| hold_input(&m, x[0])).collect();
    let reference = Reference::Trajectory(RefTrajectory::new(&m, &t, &x, &u)?);
    let mut mpc = LtvMpc::new(m, s, reference, NativeWithRescue::new(s.horizon))?;

    let mut state: State = Vector4::new(0.0, PI - 0.02, 0.0, 0.0);
    mpc.reset(0.0, &state)?;
    let (mut sq_err, mut max_alpha, mut max_v, mut iters, mut fallbacks) =
        (0.0, 0.0f64, 0.0f64, 0usize, 0usize);
    for (i, xr) in x.iter().take(n).enumerate() {
        let v = match mpc.feedback(&state) {
            TickOutcome::Solved { u, iterations, .. } => {
                iters = iters.max(iterations);
                u
            }
            TickOutcome::Fallback { reason } => {
                if fallbacks == 0 {
                    println!("first fallback at t = {:.3} s: {reason:?}", i as f64 * s.ts);
                }
                fallbacks += 1;
                0.0
            }
        };
        state = step(&m, Method::Rk4, &state, v, s.ts);
        mpc.prepare();
        if i as f64 * s.ts >= 1.0 {
            sq_err += (state[0] - xr[0]).powi(2);
        }
        max_alpha = max_alpha.max((state[1] - PI).abs());
        max_v = max_v.max(v.abs());
    }
    let rms = (sq_err / (n as f64 - 1.0 / s.ts)).sqrt();
    println!(
        "tracking   rms theta error {:.2} deg after the first second (amplitude {:.1} deg)",
        rms.to_degrees(),
        amp.to_degrees()
    );
    println!(
        "pendulum   max |alpha - pi| {:.2} deg   max |V| {:.3} V   max QP iterations {iters}   fallbacks {fallbacks}",
        max_alpha.to_degrees(),
        max_v
    );
    assert_eq!(fallbacks, 0);
    assert!(max_alpha.to_degrees() < 10.0 && max_v <= s.vsat);
    assert!(rms < 0.25 * amp, "tracks the sine");
    Ok(())
}
