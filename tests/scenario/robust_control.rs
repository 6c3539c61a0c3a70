//! Issue 14's controller half, closed loop on the simulator: the offset-free Kalman filter
//! balances with Coulomb friction (the report's filter walks the arm to the trip), the adaptive
//! energy swing-up catches a heavy pendulum on a weak motor (the fixed law stalls below the
//! top), and a replay stack knocked off balance swings up again with the energy law.

use crate::common::{assert_swung_up_again, knock_over_at};
use qube_plant::sim::FrictionModel;
use qube_runtime::runner::{run_scenario, RunOptions, RunResult};
use qube_runtime::scenario::{DeviceSpec, EstimatorSpec, KalmanVariant, ScenarioFile, SwingUpSpec};
use qube_runtime::types::alpha_up;
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn load(name: &str) -> ScenarioFile {
    ScenarioFile::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("scenarios")
            .join(name),
    )
    .unwrap()
}

fn run(sf: &ScenarioFile) -> RunResult {
    run_scenario(sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap()
}

fn sim(sf: &mut ScenarioFile) -> &mut qube_plant::sim::SimConfig {
    let DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
    cfg
}

/// Balancing from 6 deg off upright with Coulomb friction on the arm, on the nominal plant
/// and on a heavy arm with a weak motor: no fault, upright throughout, the arm hunts about the
/// centre. With the report's plain filter the same runs end in the theta trip.
#[test]
fn offset_free_kalman_balances_with_coulomb_friction() {
    for (jtot, km) in [(1.0, 1.0), (1.1, 0.9)] {
        let mut sf = load("balance_kalman_lqr.toml");
        let cfg = sim(&mut sf);
        cfg.friction = FrictionModel::Coulomb;
        cfg.mismatch.Jtot = jtot;
        cfg.mismatch.Km = km;
        let r = run(&sf);
        let s = &r.summary;
        let label = format!("Jtot x{jtot} Km x{km}");
        assert!(s.faults.is_empty(), "{label}: faults {:?}", s.faults);
        let tr = r.engine.trace();
        assert!(tr.iter().skip(10).all(|x| x.mode.is_upright()), "{label}");
        let worst_alpha = tr
            .iter()
            .skip(1000)
            .map(|x| alpha_up(x.x[1]).abs().to_degrees())
            .fold(0.0, f64::max);
        assert!(worst_alpha < 3.0, "{label}: pendulum {worst_alpha:.2} deg");
        assert!(
            s.max_abs_theta_deg < 45.0,
            "{label}: arm {:.1} deg",
            s.max_abs_theta_deg
        );
        // Offset-free: the friction makes the arm stick and slip around the centre (a limit
        // cycle of about +-15 deg, 2.5 s), but it hunts about zero instead of walking away.
        let tail: Vec<f64> = tr
            .iter()
            .filter(|x| x.t > 2.0)
            .map(|x| x.x[0].to_degrees())
            .collect();
        let worst = tail.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        assert!(
            worst < 25.0 && mean.abs() < 8.0,
            "{label}: arm up to {worst:.1} deg, mean {mean:.2} deg after 2 s"
        );

        sf.scenario.controller.estimator = EstimatorSpec::Kalman {
            variant: KalmanVariant::Report,
            q_disturbance: None,
        };
        let s = run(&sf).summary;
        assert!(
            s.faults.iter().any(|f| f.fault == "theta_limit"),
            "{label}: the report's filter was expected to walk to the trip: {:?}",
            s.faults
        );
    }
}

/// The plant of run 92 of `swingup_energy.toml` (mp +9 %, Km -6 %, Rm +8 %, Jtot +9 %, one
/// sample of delay, Coulomb friction): the fixed energy target stalls 24 deg short of the top
/// for 10 s; the adaptive one is caught within 4 s and balances.
#[test]
fn adaptive_energy_target_catches_a_heavy_pendulum_on_a_weak_motor() {
    let mut sf = load("swingup.toml");
    sf.scenario.duration_s = 10.0;
    let cfg = sim(&mut sf);
    cfg.mismatch.mp = 1.094;
    cfg.mismatch.Jp = 0.978;
    cfg.mismatch.Jtot = 1.090;
    cfg.mismatch.Km = 0.938;
    cfg.mismatch.Rm = 1.078;
    cfg.mismatch.Bp = 1.058;
    cfg.delay_samples = 1;
    let s = run(&sf).summary;
    assert!(s.faults.is_empty(), "faults {:?}", s.faults);
    let t = s.t_catch_s.expect("never caught");
    assert!(t < 4.0, "caught at {t}");
    assert!(s.final_alpha_err_deg.is_some_and(|e| e < 5.0));
    assert!(s.max_abs_theta_deg < 120.0 && s.max_abs_v <= 10.0);

    let Some(SwingUpSpec::Energy { law, .. }) = &mut sf.scenario.controller.swingup else {
        panic!("swingup.toml has the energy swing-up")
    };
    *law = Some(qube_runtime::control::energy::EnergyLaw::Fixed);
    let s = run(&sf).summary;
    assert!(
        s.t_catch_s.is_none(),
        "the fixed law caught at {:?}",
        s.t_catch_s
    );
}

/// The open-loop replay stack, knocked off balance by an 8 V, 0.15 s pulse at 5 s: it falls,
/// swings up again with the energy law (a replay cannot start from a swinging pendulum), is
/// caught and balances at the end; no fault, |V| <= 10 V, |theta| <= 120 deg.
#[test]
fn replay_stack_swings_up_again_after_a_fall() {
    let mut sf = load("swingup_fhocp.toml");
    knock_over_at(&mut sf, 5.0);
    let r = run(&sf);
    assert_swung_up_again(&r.summary);
}
