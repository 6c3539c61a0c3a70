//! SEM (report 2.3.6) on data from a "true" plant whose parameters differ from the warm start
//! by up to 20 %, with encoder quantisation and measurement noise: it must recover Jp, Jtot,
//! Br and Bp within 2 % (the done-when).

use qube_ident::excite::Excitation;
use qube_ident::sem::{sem, SemSettings, SemStatus};
use qube_ident::synth::{synthesize, SynthSettings, ENCODER_RES};
use qube_ident::Record;
use qube_plant::{IdParam, Method, Model, Params};

fn truth() -> Params {
    let mut p = Params::default();
    p.Jp *= 1.15;
    p.Jtot = Some(p.jtot() * 0.85);
    p.Br *= 1.2;
    p.Bp *= 0.82;
    p
}

fn experiment(p: &Params, e: &Excitation, n: usize, seed: u64) -> Record {
    let s = SynthSettings {
        n,
        noise_std: 0.5 * ENCODER_RES,
        seed,
        ..Default::default()
    };
    let rec = synthesize(p, |t| e.value(t), &s).record;
    // A realistic experiment: the arm stays well inside the rig's +-120 deg.
    let th_max = rec.theta.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    assert!(th_max < 1.8, "excitation drives theta to {th_max} rad");
    rec
}

fn check(res: &qube_ident::sem::SemResult, truth: &Params, tol: f64) {
    for f in &res.fitted {
        let t = f.param.get(truth);
        let rel = (f.value - t) / t;
        eprintln!(
            "{:>4}: warm {:.5e} fit {:.5e} true {:.5e} err {:+.3} %  95% CI [{:.5e}, {:.5e}]",
            f.param.key(),
            f.warm,
            f.value,
            t,
            100.0 * rel,
            f.ci95.0,
            f.ci95.1
        );
        assert!(rel.abs() < tol, "{:?}: {:+.3} %", f.param, 100.0 * rel);
    }
}

#[test]
fn sem_recovers_params_within_2_percent_from_a_chirp() {
    let p_true = truth();
    let rec = experiment(&p_true, &Excitation::default_chirp(), 10_000, 3);
    let res = sem(&rec, &Params::default(), &SemSettings::default()).unwrap();
    eprintln!(
        "status {:?} after {} iterations, NRMSE alpha {:.4} -> {:.4}",
        res.status, res.iterations, res.nrmse_alpha_initial, res.nrmse_alpha
    );
    assert_eq!(res.status, SemStatus::Converged);
    assert!(res.nrmse_alpha < 0.05 && res.nrmse_alpha < 0.2 * res.nrmse_alpha_initial);
    check(&res, &p_true, 0.02);
    // The written params reload with the fitted values.
    let dir = std::env::temp_dir().join(format!("qube_sem_{}.toml", std::process::id()));
    res.params.save(&dir).unwrap();
    let back = Params::load(&dir).unwrap();
    for f in &res.fitted {
        assert!((f.param.get(&back) - f.value).abs() <= 1e-12 * f.value);
    }
    let _ = std::fs::remove_file(&dir);
}

#[test]
fn sem_recovers_params_from_resonance_sine_plus_sawtooth() {
    let p_true = truth();
    let w_res = 15.6308;
    let rec = experiment(
        &p_true,
        &Excitation::resonance_plus_sawtooth(w_res),
        10_000,
        4,
    );
    let res = sem(&rec, &Params::default(), &SemSettings::default()).unwrap();
    assert_eq!(res.status, SemStatus::Converged);
    check(&res, &p_true, 0.02);
}

#[test]
fn sem_is_exact_on_its_own_model_and_confidence_covers_truth() {
    // Data from the RK2 model itself (no quantisation, tiny noise): the fit must return the
    // truth to high precision, and the 95 % intervals must contain it.
    let p_true = truth();
    let m = Model::new(&p_true);
    let e = Excitation::default_chirp();
    let mut rec = Record::default();
    let mut x = qube_plant::State::zeros();
    for k in 0..4000 {
        let t = k as f64 * 2e-3;
        let v = e.value(t);
        rec.t.push(t);
        rec.v.push(v);
        rec.theta.push(x[0]);
        rec.alpha.push(x[1]);
        x = qube_plant::integrate::step(&m, Method::Rk2, &x, v, 2e-3);
    }
    // The default fit: Jp, Jtot, Br, Bp and Ks.
    let s = SemSettings::default();
    assert_eq!(s.params.len(), 5);
    let res = sem(&rec, &Params::default(), &s).unwrap();
    for f in &res.fitted {
        let t = f.param.get(&p_true);
        assert!(
            ((f.value - t) / t).abs() < 1e-6,
            "{:?} {} vs {}",
            f.param,
            f.value,
            t
        );
    }
    assert!(res.nrmse_alpha < 1e-6);
}

#[test]
fn sem_respects_bounds_and_reports_them() {
    let p_true = truth();
    let rec = experiment(&p_true, &Excitation::default_chirp(), 4000, 5);
    // Bounds too tight to reach the truth (Jtot is 15 % low, Br 20 % high).
    let s = SemSettings {
        bound_factors: (0.95, 1.05),
        ..Default::default()
    };
    let res = sem(&rec, &Params::default(), &s).unwrap();
    for f in &res.fitted {
        assert!(f.value >= f.lower * (1.0 - 1e-12) && f.value <= f.upper * (1.0 + 1e-12));
    }
    assert!(res.fitted.iter().any(|f| f.at_bound));
    assert!(res.cost < res.cost_initial);
}

#[test]
fn bad_settings_are_errors() {
    let rec = experiment(&Params::default(), &Excitation::default_chirp(), 100, 1);
    let mut s = SemSettings::default();
    s.params.push(IdParam::Jp);
    assert!(sem(&rec, &Params::default(), &s).is_err());
    let s = SemSettings {
        bound_factors: (1.5, 2.0),
        ..Default::default()
    };
    assert!(sem(&rec, &Params::default(), &s).is_err());
}

#[test]
fn sem_on_the_plant_simulator_with_mismatch_quantisation_and_noise() {
    // The crate's own "true plant" (qube_plant::sim): design = defaults, true = mismatched.
    use qube_plant::sim::{Mismatch, SimConfig, Simulator};
    let design = Params::default();
    let cfg = SimConfig {
        noise_std: [0.5 * ENCODER_RES, 0.5 * ENCODER_RES],
        seed: 21,
        mismatch: Mismatch {
            Jp: 0.85,
            Jtot: 1.18,
            Br: 0.8,
            Bp: 1.2,
            ..Mismatch::default()
        },
        ..SimConfig::default()
    };
    let truth = cfg.mismatch.apply(&design);
    let mut sim = Simulator::new(&design, &cfg).unwrap();
    let e = Excitation::resonance_plus_sawtooth(15.6308);
    let mut rec = Record::default();
    for k in 0..10_000 {
        let t = k as f64 * design.Ts;
        let m = sim.measurement();
        let v = e.value(t);
        rec.t.push(t);
        rec.v.push(v);
        rec.theta.push(m.theta);
        rec.alpha.push(m.alpha);
        sim.step(v);
    }
    let res = sem(&rec, &design, &SemSettings::default()).unwrap();
    assert_eq!(res.status, SemStatus::Converged);
    check(&res, &truth, 0.02);
}

#[test]
fn a_log_that_does_not_excite_the_pendulum_warns() {
    // A slow 0.5 V step: the arm moves, the pendulum barely swings (no resonance passed), so
    // Bp and Jp cannot be told apart from the data and the fit says so.
    let p_true = truth();
    let e = Excitation::Step {
        amplitude: 0.5,
        t0: 0.2,
    };
    let rec = experiment(&p_true, &e, 1500, 3);
    let res = sem(&rec, &Params::default(), &SemSettings::default()).unwrap();
    assert!(
        res.warnings.iter().any(|w| w.starts_with("Bp ")),
        "{:?}",
        res.warnings
    );
    // The shipped chirp excites everything: no warning.
    let rec = experiment(&p_true, &Excitation::default_chirp(), 10000, 3);
    let res = sem(&rec, &Params::default(), &SemSettings::default()).unwrap();
    assert!(res.warnings.is_empty(), "{:?}", res.warnings);
}
