//! Identification on plants the project has never seen (issue 19): units drawn 5-25 % away
//! from the report in every identified parameter (`Jp`, `Jtot`, `Br`, `Bp`, `Ks`, `tau_s`;
//! seeded, never the report's), each simulated through the shipped `ident_*` scenarios with
//! `[plant.true]` set to the unit (`ScenarioFile::with_true_params`, what `qube run --params`
//! does), encoder quantisation and 1.5 mrad of Gaussian noise on both angles, then identified
//! with the default settings starting from the report's values.
//!
//! The default run checks three units; `cargo test --release --test scenario --
//! --ignored --nocapture unseen_plants::` runs twelve units with two noise seeds each and prints the table
//! quoted in `docs/identification.md`.

use qube_ident::byhand::{self, RES};
use qube_ident::freqval::{open_loop_point, split_segments};
use qube_ident::log::read_experiment;
use qube_ident::sem::{sem, SemSettings};
use qube_ident::Record;
use qube_plant::freqest::FreqEstSettings;
use qube_plant::{IdParam, Params};
use qube_runtime::runner::{run_scenario, RunOptions};
use qube_runtime::scenario::{DeviceSpec, ScenarioFile};
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

const NOISE: f64 = 1.5e-3;

/// Unit `i`: every identified parameter `1 +- U(0.05, 0.25)` times the report's.
fn unit(i: u64) -> Params {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x1d_2026 + i);
    let mut f = || {
        let m: f64 = rng.random_range(0.05..0.25);
        if rng.random_bool(0.5) {
            1.0 + m
        } else {
            1.0 - m
        }
    };
    let d = Params::default();
    Params {
        Jp: d.Jp * f(),
        Jtot: Some(d.jtot() * f()),
        Br: d.Br * f(),
        Bp: d.Bp * f(),
        Ks: d.Ks * f(),
        tau_s: d.tau_s * f(),
        ..d
    }
}

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"))
}

/// Run a shipped scenario on `truth` with noise seed `seed`; returns the logged record and
/// the simulator's true parameters (the file's `mismatch` factors included).
fn experiment(name: &str, truth: &Params, seed: u64) -> (Record, Params) {
    let mut sf = ScenarioFile::load(&scenario(name))
        .unwrap()
        .with_true_params(truth)
        .unwrap();
    let DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
    cfg.noise_std = [NOISE, NOISE];
    cfg.seed = seed;
    assert!(cfg.quantize);
    let sim_truth = *sf.build_sim().unwrap().simulator().params();
    let dir = std::env::temp_dir().join(format!("qube_unseen_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join(format!("{name}_{seed}.mcap"));
    let opts = RunOptions {
        log: Some(log.clone()),
        realtime: false,
        ..RunOptions::default()
    };
    let r = run_scenario(&sf, &opts, &AtomicBool::new(false)).unwrap();
    assert!(
        r.summary.faults.is_empty(),
        "{name}: {:?}",
        r.summary.faults
    );
    let rec = read_experiment(&log).unwrap().record;
    std::fs::remove_file(&log).ok();
    (rec, sim_truth)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b) / b
}

/// One measured quantity: estimate, truth, allowed relative error, and (SEM) whether the 95 %
/// interval holds the truth.
struct Check {
    what: String,
    err: f64,
    bound: f64,
    covered: Option<bool>,
}

fn check(out: &mut Vec<Check>, what: &str, est: f64, truth: f64, bound: f64) {
    out.push(Check {
        what: what.into(),
        err: rel(est, truth),
        bound,
        covered: None,
    });
}

/// The SEM with the default settings from the report's values.
fn sem_checks(out: &mut Vec<Check>, name: &str, truth: &Params, seed: u64, s: &SemSettings) {
    let (rec, t) = experiment(name, truth, seed);
    let r = sem(&rec, &Params::default(), s).unwrap();
    for f in &r.fitted {
        let tv = match f.param {
            IdParam::Jtot => t.jtot(),
            q => q.get(&t),
        };
        out.push(Check {
            what: format!(
                "sem {name} {} (95 % +-{:.2} %)",
                f.param.key(),
                100.0 * 1.96 * f.std / f.value
            ),
            err: rel(f.value, tv),
            bound: 0.02,
            covered: Some(f.ci95.0 <= tv && tv <= f.ci95.1),
        });
    }
    for w in &r.warnings {
        eprintln!("  warning ({name}): {w}");
    }
}

/// The estimate, or a failed check naming the method (and the rest of the methods still run).
macro_rules! or_fail {
    ($out:expr, $what:expr, $r:expr) => {
        match $r {
            Ok(e) => e,
            Err(e) => {
                $out.push(Check {
                    what: format!("{}: {e}", $what),
                    err: f64::NAN,
                    bound: 0.0,
                    covered: None,
                });
                return Default::default();
            }
        }
    };
}

/// Every by-hand method on its scenario, against its documented bound.
fn byhand_checks(out: &mut Vec<Check>, truth: &Params, seed: u64) {
    let tau_s = friction(out, truth, seed);
    stiffness(out, truth, seed, tau_s);
    motor(out, truth, seed);
    pendulum(out, truth, seed);
    arm(out, truth, seed);
}

/// The static friction by hand; returns the extrapolated estimate for the stiffness (the
/// report's order: 2.3.1 before 2.3.2).
fn friction(out: &mut Vec<Check>, truth: &Params, seed: u64) -> Option<f64> {
    let known = Params::default();
    let (rec, t) = experiment("ident_friction", truth, seed);
    let e = or_fail!(
        out,
        "friction",
        byhand::static_friction(&rec, &known, 2.0 * RES, 30.0 * RES)
    );
    // First motion is late (positive error) by less than 6 %; the extrapolation within 1.5 %.
    let late = rel(e.tau_s, t.tau_s);
    out.push(Check {
        what: "friction tau_s late (0..6 %)".into(),
        err: late - 0.03,
        bound: 0.03,
        covered: None,
    });
    check(
        out,
        "friction tau_s extrapolated",
        e.tau_s_extrapolated.unwrap_or(f64::NAN),
        t.tau_s,
        0.015,
    );
    e.tau_s_extrapolated
}

fn stiffness(out: &mut Vec<Check>, truth: &Params, seed: u64, tau_s: Option<f64>) {
    let known = Params::default();
    let (rec, t) = experiment("ident_stiffness", truth, seed);
    let Some(tau_s) = tau_s else {
        return;
    };
    let e = or_fail!(
        out,
        "stiffness",
        byhand::cable_stiffness(&rec, &known, tau_s, 2.0)
    );
    let (lo, hi) = e.ks_band;
    out.push(Check {
        what: "stiffness band holds Ks".into(),
        err: if t.Ks >= lo && t.Ks <= hi { 0.0 } else { 1.0 },
        bound: 0.5,
        covered: None,
    });
    // One step only brackets Ks (the documented guarantee, checked above); its point
    // estimates are printed, not bounded: the free pendulum shakes the arm within the band.
    println!(
        "  stiffness step: Ks point {:+.2} %, settling side {:+.2} % (band +-{:.1} %)",
        100.0 * rel(e.ks, t.Ks),
        100.0 * rel(e.ks_settled_side, t.Ks),
        50.0 * (hi - lo) / t.Ks
    );
    let (rec, t) = experiment("ident_stiffness_both_sides", truth, seed);
    let e = or_fail!(
        out,
        "stiffness both sides",
        byhand::cable_stiffness_both_sides(&rec, &known, 3.0)
    );
    check(out, "stiffness both sides Ks", e.ks, t.Ks, 0.01);
    check(out, "stiffness both sides tau_s", e.tau_s, t.tau_s, 0.05);
}

fn motor(out: &mut Vec<Check>, truth: &Params, seed: u64) {
    let known = Params::default();
    let (rec, t) = experiment("ident_motor", truth, seed);
    let e = or_fail!(out, "motor", byhand::motor_step(&rec, &known, 0.0, 3));
    let b1 = t.Br + t.Km * t.Km / t.Rm;
    check(out, "motor K", e.k, t.Km / t.Rm / b1, 0.002);
    check(out, "motor tau (63.2 %)", e.tau, t.jtot() / b1, 0.04);
    check(out, "motor tau_lag", e.tau_lag, t.jtot() / b1, 0.02);
    check(out, "motor Jm + Jh", e.jmh, t.jtot(), 0.04);
    check(out, "motor Br", e.br, t.Br, 0.1);
}

fn pendulum(out: &mut Vec<Check>, truth: &Params, seed: u64) {
    let known = Params::default();
    let (rec, t) = experiment("ident_pendulum", truth, seed);
    let e = or_fail!(
        out,
        "pendulum",
        byhand::pendulum_free_response(&rec, &known, 8.0 * RES)
    );
    // mp lp^2 + Jp high by up to 0.6 % (amplitude), low by at most 0.2 %.
    out.push(Check {
        what: "pendulum mp lp^2 + Jp (-0.2..+0.6 %)".into(),
        err: rel(e.jp_pivot, t.jp_pivot()) - 0.002,
        bound: 0.004,
        covered: None,
    });
    check(out, "pendulum Jp", e.jp, t.Jp, 0.02);
    check(out, "pendulum Bp", e.bp, t.Bp, 0.05);
}

fn arm(out: &mut Vec<Check>, truth: &Params, seed: u64) {
    let known = Params::default();
    let (rec, t) = experiment("ident_arm", truth, seed);
    let e = or_fail!(out, "arm", byhand::arm_step(&rec, &known, None, 2.0));
    check(out, "arm Ks", e.ks, t.Ks, 0.005);
    check(out, "arm Jtot", e.jtot, t.jtot(), 0.01);
    check(out, "arm Br", e.br, t.Br, 0.05);
}

/// `freq_open.toml` against the unit's own linear model: within 1 dB / 5 deg above the
/// quantisation floor.
fn freq_checks(out: &mut Vec<Check>, truth: &Params, seed: u64) {
    let (rec, t) = experiment("freq_open", truth, seed);
    for part in split_segments(&rec, 20.0) {
        let s = FreqEstSettings {
            t_settle: part.t[0] + 10.0,
            ..FreqEstSettings::default()
        };
        let q = open_loop_point(&part, &t, &s, 4.0).unwrap();
        for (ch, valid, db, deg) in [
            ("theta", q.theta_valid, q.theta_err_db, q.theta_err_deg),
            ("alpha", q.alpha_valid, q.alpha_err_db, q.alpha_err_deg),
        ] {
            if valid {
                out.push(Check {
                    what: format!("freq {ch} {:.0} rad/s dB", q.w),
                    err: db,
                    bound: 1.0,
                    covered: None,
                });
                out.push(Check {
                    what: format!("freq {ch} {:.0} rad/s deg", q.w),
                    err: deg,
                    bound: 5.0,
                    covered: None,
                });
            }
        }
    }
}

fn report(units: &[u64], seeds: &[u64], sem_scenarios: &[&str], by_hand: bool, s: &SemSettings) {
    let mut failures = vec![];
    let (mut covered, mut intervals) = (0, 0);
    for &i in units {
        let truth = unit(i);
        for &seed in seeds {
            let mut out = vec![];
            for name in sem_scenarios {
                sem_checks(&mut out, name, &truth, seed, s);
            }
            if by_hand && seed == seeds[0] {
                byhand_checks(&mut out, &truth, seed);
                freq_checks(&mut out, &truth, seed);
            }
            for c in &out {
                let ok = c.err.abs() <= c.bound;
                println!(
                    "unit {i:2} seed {seed}: {:<40} {:+9.4} (bound {:.4}){}{}",
                    c.what,
                    c.err,
                    c.bound,
                    match c.covered {
                        Some(true) => " CI holds",
                        Some(false) => " CI MISSES",
                        None => "",
                    },
                    if ok { "" } else { "  FAIL" }
                );
                if !ok {
                    failures.push(format!("unit {i} seed {seed}: {} {:+.4}", c.what, c.err));
                }
                if let Some(h) = c.covered {
                    intervals += 1;
                    covered += usize::from(h);
                }
            }
        }
    }
    println!("95 % intervals holding the truth: {covered}/{intervals}");
    assert!(failures.is_empty(), "{failures:#?}");
    assert!(
        covered as f64 >= 0.9 * intervals as f64,
        "intervals hold the truth in {covered}/{intervals}"
    );
}

#[test]
fn three_unseen_units_are_identified_within_the_documented_bounds() {
    report(
        &[0, 1, 2],
        &[11],
        &["ident_sine_sawtooth"],
        true,
        &SemSettings::default(),
    );
}

#[test]
#[ignore = "12 units x 2 noise seeds, ~minutes: the figure in docs/identification.md"]
fn twelve_unseen_units_with_two_noise_seeds() {
    report(
        &(0..12).collect::<Vec<_>>(),
        &[11, 12],
        &["ident_sine_sawtooth", "ident_chirp"],
        true,
        &SemSettings::default(),
    );
}

/// The white-residual covariance (`hac_lag = 0`) on the same SEM runs: how often its 95 %
/// interval holds the truth (printed; the sandwich is the default because this is low).
#[test]
#[ignore = "the coverage of the white-residual interval, for docs/identification.md"]
fn white_residual_intervals_on_twelve_units() {
    let s = SemSettings {
        hac_lag: 0,
        ..SemSettings::default()
    };
    let mut out = vec![];
    for i in 0..12 {
        for seed in [11, 12] {
            for name in ["ident_sine_sawtooth", "ident_chirp"] {
                sem_checks(&mut out, name, &unit(i), seed, &s);
            }
        }
    }
    let held = out.iter().filter(|c| c.covered == Some(true)).count();
    println!(
        "white-residual 95 % intervals holding the truth: {held}/{}",
        out.len()
    );
}

/// `qube identify plan`'s logic end to end: a first (shipped chirp) log of an unseen unit
/// gives its resonance; the planned sine + sawtooth sits on it and identifies the unit.
#[test]
fn the_planned_experiment_sits_on_the_units_resonance() {
    use qube_ident::plan::{plan, resonances, scenario_toml, PlanKind, PlanLimits};
    let truth = unit(3);
    let (rec, _) = experiment("ident_chirp", &truth, 5);
    let first = sem(&rec, &Params::default(), &SemSettings::default()).unwrap();
    let pl = plan(&first.params, &PlanLimits::shipped()).unwrap();
    let w_true = resonances(&truth).unwrap().pendulum.omega_d;
    let w_report = resonances(&Params::default()).unwrap().pendulum.omega_d;
    let f_true = w_true / (2.0 * std::f64::consts::PI);
    println!(
        "unit 3: resonance {f_true:.4} Hz (report {:.4}), planned {:.4} Hz at {:.3} V",
        w_report / (2.0 * std::f64::consts::PI),
        pl.sine_hz,
        pl.sine_amplitude
    );
    assert!(rel(pl.sine_hz, f_true).abs() < 0.002, "{pl:?}");
    assert!(
        (w_true - w_report).abs() / w_report > 0.02,
        "unit 3 rings near the report"
    );
    assert!(pl.alpha_amplitude <= PlanLimits::shipped().alpha_max * 1.000_001);
    let dir = std::env::temp_dir().join(format!("qube_unseen_plan_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("planned.toml");
    std::fs::write(&file, scenario_toml(&pl, PlanKind::SineSawtooth, "a test")).unwrap();
    let mut sf = ScenarioFile::load(&file)
        .unwrap()
        .with_true_params(&truth)
        .unwrap();
    let DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
    cfg.noise_std = [NOISE, NOISE];
    cfg.seed = 6;
    let log = dir.join("planned.mcap");
    let opts = RunOptions {
        log: Some(log.clone()),
        realtime: false,
        ..RunOptions::default()
    };
    let r = run_scenario(&sf, &opts, &AtomicBool::new(false)).unwrap();
    assert!(r.summary.faults.is_empty());
    let rec = read_experiment(&log).unwrap().record;
    let fit = sem(&rec, &Params::default(), &SemSettings::default()).unwrap();
    for f in &fit.fitted {
        let tv = match f.param {
            IdParam::Jtot => truth.jtot(),
            q => q.get(&truth),
        };
        println!(
            "  planned sine: {} {:+.4} % (95 % +-{:.3} %)",
            f.param.key(),
            100.0 * rel(f.value, tv),
            100.0 * 1.96 * f.std / f.value
        );
        assert!(rel(f.value, tv).abs() < 0.02);
    }
    assert!(fit.warnings.is_empty(), "{:?}", fit.warnings);
    std::fs::remove_dir_all(&dir).ok();
}
