//! By-hand identification (report 2.3.1-2.3.5) on synthetic experiments from a "true" plant
//! whose parameters differ from the defaults; each method must land within the accuracy its
//! assumptions allow (documented on each function in `qube_ident::byhand`).

use qube_ident::byhand::*;
use qube_ident::excite::Excitation;
use qube_ident::synth::{synthesize, Rig, Synth, SynthSettings, ENCODER_RES};
use qube_plant::{Model, Params};

fn truth() -> Params {
    let mut p = Params::default();
    p.Jp *= 1.1;
    p.Jtot = Some(p.jtot() * 0.9);
    p.Br *= 1.15;
    p.Bp *= 0.85;
    p.Ks *= 1.1;
    p.tau_s *= 1.2;
    p
}

/// The synthetic experiment on `p` with `s`: a voltage step of `amplitude` at `t0`.
fn step_experiment(p: &Params, amplitude: f64, t0: f64, s: &SynthSettings) -> Synth {
    synthesize(p, |t| Excitation::Step { amplitude, t0 }.value(t), s)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b) / b
}

#[test]
fn static_friction_from_slow_ramp() {
    let p = truth();
    let s = SynthSettings {
        n: 27_000,
        static_friction: true,
        noise_std: 0.0,
        ..Default::default()
    };
    let out = synthesize(
        &p,
        |t| {
            Excitation::Ramp {
                slope: 5e-3,
                t0: 1.0,
            }
            .value(t)
        },
        &s,
    );
    let th = 2.0 * ENCODER_RES;
    let e = static_friction(&out.record, &Params::default(), th, 30.0 * ENCODER_RES).unwrap();
    eprintln!("{e:?} true {}", p.tau_s);
    // First motion is late by at most (threshold + 1 count) Ks / (Km/Rm) volts.
    let kv = p.Km / p.Rm;
    let m = Model::new(&p);
    let bound = kv * ((th + ENCODER_RES) * p.Ks / kv + m.b1 * 5e-3 / p.Ks);
    assert!(
        e.tau_s >= p.tau_s && e.tau_s - p.tau_s <= bound,
        "{} vs {} (+{bound})",
        e.tau_s,
        p.tau_s
    );
    let ex = e.tau_s_extrapolated.unwrap();
    assert!(rel(ex, p.tau_s).abs() < 0.015, "{ex} vs {}", p.tau_s);
}

#[test]
fn cable_stiffness_from_step_equilibrium() {
    let p = truth();
    // Without friction: exact up to quantisation.
    let s = SynthSettings {
        n: 15_000,
        ..Default::default()
    };
    let out = step_experiment(&p, 1.0, 0.5, &s);
    let e = cable_stiffness(&out.record, &Params::default(), 0.0, 2.0).unwrap();
    assert!(rel(e.ks, p.Ks).abs() < 0.005, "{e:?} vs {}", p.Ks);
    // With static friction: the truth lies in the band the formula allows.
    let s = SynthSettings {
        static_friction: true,
        ..s
    };
    let out = step_experiment(&p, 1.0, 0.5, &s);
    let e = cable_stiffness(&out.record, &Params::default(), p.tau_s, 2.0).unwrap();
    eprintln!("{e:?} true {}", p.Ks);
    let (lo, hi) = e.ks_band;
    assert!(
        lo * 0.995 <= p.Ks && p.Ks <= hi * 1.005,
        "{e:?} vs {}",
        p.Ks
    );
}

#[test]
fn motor_first_order_step() {
    let p = truth();
    let jmh = p.Jm + p.Jh;
    let s = SynthSettings {
        rig: Rig::MotorOnly { jmh },
        n: 1500,
        ..Default::default()
    };
    let out = step_experiment(&p, 1.5, 0.2, &s);
    let e = motor_step(&out.record, &Params::default(), 0.0, 3).unwrap();
    let m = Model::new(&p);
    eprintln!(
        "{e:?} true K {} tau {} jmh {jmh} br {}",
        m.kv / m.b1,
        jmh / m.b1,
        p.Br
    );
    assert!(rel(e.k, m.kv / m.b1).abs() < 0.002);
    assert!(rel(e.tau, jmh / m.b1).abs() < 0.04, "tau {}", e.tau);
    assert!(
        rel(e.tau_lag, jmh / m.b1).abs() < 0.01,
        "tau_lag {}",
        e.tau_lag
    );
    assert!(rel(e.jmh, jmh).abs() < 0.04);
    // Br is a difference of near-equal numbers: a 0.2 % error in K is ~4 % in Br here.
    assert!(rel(e.br, p.Br).abs() < 0.1, "br {} vs {}", e.br, p.Br);
    // With Coulomb friction, passing tau_s removes its bias on K and Br.
    let s = SynthSettings {
        static_friction: true,
        ..s
    };
    let out = step_experiment(&p, 1.5, 0.2, &s);
    let e = motor_step(&out.record, &Params::default(), p.tau_s, 3).unwrap();
    assert!(
        rel(e.br, p.Br).abs() < 0.1 && rel(e.jmh, jmh).abs() < 0.04,
        "{e:?}"
    );
    let e0 = motor_step(&out.record, &Params::default(), 0.0, 3).unwrap();
    assert!(
        rel(e0.br, p.Br).abs() > 0.2,
        "ignoring friction must bias Br: {e0:?}"
    );
}

#[test]
fn pendulum_free_response_with_arm_held() {
    let p = truth();
    let s = SynthSettings {
        rig: Rig::ArmHeld,
        n: 15_000,
        x0: [0.0, 10f64.to_radians(), 0.0, 0.0],
        noise_std: 0.3 * ENCODER_RES,
        ..Default::default()
    };
    let out = synthesize(&p, |_| 0.0, &s);
    let e = pendulum_free_response(&out.record, &Params::default(), 8.0 * ENCODER_RES).unwrap();
    eprintln!("{e:?} true jpp {} jp {} bp {}", p.jp_pivot(), p.Jp, p.Bp);
    // Small-angle bias: +A^2/8 at most (0.4 % from 10 deg), quantisation on top.
    assert!(rel(e.jp_pivot, p.jp_pivot()) > -0.002 && rel(e.jp_pivot, p.jp_pivot()) < 0.006);
    assert!(rel(e.jp, p.Jp).abs() < 0.02, "jp {} vs {}", e.jp, p.Jp);
    assert!(rel(e.bp, p.Bp).abs() < 0.05, "bp {} vs {}", e.bp, p.Bp);
    assert!(e.crossings > 20);
}

#[test]
fn arm_second_order_step_with_pendulum_held() {
    let p = truth();
    let s = SynthSettings {
        rig: Rig::PendulumHeld,
        n: 8000,
        ..Default::default()
    };
    let out = step_experiment(&p, 0.5, 0.5, &s);
    let e = arm_step(&out.record, &Params::default(), None, 2.0).unwrap();
    let m = Model::new(&p);
    eprintln!("{e:?} true jtot {} br {} ks {}", m.jtot, p.Br, p.Ks);
    assert!(rel(e.ks, p.Ks).abs() < 0.005);
    assert!(rel(e.jtot, m.jtot).abs() < 0.01);
    assert!(rel(e.br, p.Br).abs() < 0.05);
    // With the pendulum free the coupling shifts the arm mode: still within a few percent
    // on Jtot for a small step.
    let s = SynthSettings {
        rig: Rig::Full,
        ..s
    };
    let out = step_experiment(&p, 0.5, 0.5, &s);
    let e = arm_step(&out.record, &Params::default(), None, 2.0).unwrap();
    eprintln!("free pendulum: {e:?}");
    assert!(rel(e.jtot, m.jtot).abs() < 0.05, "{}", e.jtot);
}

#[test]
fn methods_reject_wrong_experiments() {
    let p = Params::default();
    let s = SynthSettings {
        n: 500,
        ..Default::default()
    };
    let flat = synthesize(&p, |_| 0.0, &s).record;
    assert!(cable_stiffness(&flat, &p, 0.0, 0.2).is_err());
    assert!(motor_step(&flat, &p, 0.0, 3).is_err());
    assert!(arm_step(&flat, &p, None, 0.2).is_err());
    assert!(pendulum_free_response(&flat, &p, 0.01).is_err());
    assert!(static_friction(&flat, &p, 0.01, 0.1).is_err());
}
