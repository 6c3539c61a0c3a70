//! Open-loop frequency validation (report section 4): sine responses of the simulated plant
//! (encoder quantisation, measurement noise, small amplitude) against the linear model's Bode
//! values, within 0.5 dB and 3 deg wherever the response is above the quantisation floor.

use qube_ident::freqval::{closed_loop_point, simulated_open_loop, SweepSettings};
use qube_ident::synth::{SynthSettings, ENCODER_RES};
use qube_plant::freqest::{FreqEstSettings, FreqMethod};
use qube_plant::Params;

fn sweep() -> SweepSettings {
    SweepSettings {
        ws: vec![1.0, 2.0, 2.8, 4.0, 7.0, 10.0, 14.0, 15.6, 17.0, 25.0, 40.0],
        amplitude: 0.3,
        max_alpha: 0.03,
        settle: 12.0,
        measure: 8.0,
        synth: SynthSettings {
            noise_std: 0.3 * ENCODER_RES,
            seed: 11,
            ..Default::default()
        },
    }
}

#[test]
fn open_loop_matches_linear_model_above_quantisation_floor() {
    let p = Params::default();
    for method in [FreqMethod::LeastSquares, FreqMethod::FftPeak] {
        let est = FreqEstSettings {
            method,
            ..Default::default()
        };
        let pts = simulated_open_loop(&p, &p, &sweep(), &est, 4.0).unwrap();
        let mut checked = 0;
        for q in &pts {
            eprintln!("{method:?} {q}");
            // Small enough to be linear: the pendulum stays within ~2 deg.
            assert!(q.alpha.out_amplitude < 0.035);
            if q.theta_valid {
                assert!(
                    q.theta_err_db.abs() < 0.5 && q.theta_err_deg.abs() < 3.0,
                    "theta at {}",
                    q.w
                );
                checked += 1;
            }
            if q.alpha_valid {
                assert!(
                    q.alpha_err_db.abs() < 0.5 && q.alpha_err_deg.abs() < 3.0,
                    "alpha at {}",
                    q.w
                );
                checked += 1;
            }
        }
        // Most points are above the floor (alpha at low and theta at high frequency are not).
        assert!(checked >= 16, "{checked}");
    }
}

#[test]
fn open_loop_detects_a_wrong_model() {
    // A model with 10 % too much pendulum inertia misses the resonance by far more than the
    // tolerance: the validation must say so.
    let truth = Params::default();
    let mut wrong = truth;
    wrong.Jp *= 1.1;
    let s = SweepSettings {
        ws: vec![15.0, 15.6],
        ..sweep()
    };
    let pts = simulated_open_loop(&truth, &wrong, &s, &FreqEstSettings::default(), 4.0).unwrap();
    assert!(pts
        .iter()
        .any(|q| q.alpha_err_db.abs() > 1.0 || q.alpha_err_deg.abs() > 10.0));
}

#[test]
fn closed_loop_point_against_a_known_transfer_function() {
    // theta follows theta_ref through a first-order lag 1/(1 + s/5): at 5 rad/s -3 dB, -45 deg.
    let ts = 2e-3;
    let w = 5.0;
    let n = 10_000;
    let t: Vec<f64> = (0..n).map(|k| k as f64 * ts).collect();
    let r: Vec<f64> = t.iter().map(|&t| 0.3 * (w * t).sin()).collect();
    let mut y = vec![0.0; n];
    // Exact discretisation of the lag for a piecewise-linear input is overkill: integrate
    // finely with RK4 on the analytic input.
    let mut x: f64 = 0.0;
    for k in 0..n {
        y[k] = (x / ENCODER_RES).round() * ENCODER_RES;
        let h = ts / 20.0;
        for j in 0..20 {
            let tt = t[k] + j as f64 * h;
            let f = |tt: f64, x: f64| 5.0 * (0.3 * (w * tt).sin() - x);
            let k1 = f(tt, x);
            let k2 = f(tt + h / 2.0, x + h / 2.0 * k1);
            let k3 = f(tt + h / 2.0, x + h / 2.0 * k2);
            let k4 = f(tt + h, x + h * k3);
            x += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        }
    }
    let est = FreqEstSettings {
        t_settle: 4.0,
        w: Some(w),
        ..Default::default()
    };
    let model = |w: f64| nalgebra::Complex::new(1.0, 0.0) / nalgebra::Complex::new(1.0, w / 5.0);
    let q = closed_loop_point(&t, &r, &y, &est, Some(&model), 4.0).unwrap();
    assert!(q.valid);
    // 0.3 rad is ~98 counts: under a floor of 200 counts the point is flagged.
    assert!(
        !closed_loop_point(&t, &r, &y, &est, None, 200.0)
            .unwrap()
            .valid
    );
    assert!(
        q.err_db.unwrap().abs() < 0.05 && q.err_deg.unwrap().abs() < 0.5,
        "{q:?}"
    );
    assert!((q.model_db.unwrap() + 3.0103).abs() < 1e-3);
}
