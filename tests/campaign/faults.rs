//! Fault injection ends in a safe state: for each fault kind, a campaign that injects it in
//! every run (probability 1) on top of the +-10 % plant spread. Every run must keep
//! |V| <= 10 V and |theta| <= 120 deg until the trip, the fault must really have altered the
//! run, and the run must end balancing, idle, or with the motor stopped by a latched fault.
//!
//! A NaN sample or a dropout of up to 10 ticks is ridden through (`handled` starts with
//! `ridden_through`, nothing latches); a longer dropout latches `stale_measurement`.
//!
//! The balance stack is held to that strictly. The swing-up stack also has runs that end
//! still swinging up after the fault (the supervisor's retry loop, within the limits, e.g. a
//! pendulum that fell when its encoder stuck): those are allowed only if the run has no
//! violation, and are counted.

use qube_campaign::{self as campaign, Campaign, FaultKind};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

const FAULTS: [(&str, &str, FaultKind); 5] = [
    (
        "dropout",
        "window_s = [1.0, 4.0]\nticks = [1, 12]",
        FaultKind::Dropout,
    ),
    (
        "stuck_encoder",
        "window_s = [1.0, 4.0]\nticks = [5, 400]\nencoder = \"pendulum\"",
        FaultKind::StuckEncoder,
    ),
    (
        "nan",
        "window_s = [1.0, 4.0]\nticks = [1, 3]",
        FaultKind::Nan,
    ),
    (
        "solver_timeout",
        "window_s = [1.0, 4.0]\nticks = [1, 5]\ncontroller = \"stabiliser\"",
        FaultKind::SolverTimeout,
    ),
    (
        "voltage",
        "window_s = [1.0, 4.0]\nduration_s = [0.01, 0.1]\namplitude_v = [1.0, 8.0]",
        FaultKind::Voltage,
    ),
];

fn campaign(base: &str, fault: &str, body: &str, runs: u64, swingup_timeout: bool) -> Campaign {
    let body = if swingup_timeout {
        body.replace("controller = \"stabiliser\"", "controller = \"swingup\"")
            .replace(
                "window_s = [1.0, 4.0]\nticks = [1, 5]",
                "window_s = [0.2, 1.2]\nticks = [1, 5]",
            )
    } else {
        body.to_string()
    };
    let text = format!(
        "base = \"{base}\"\nruns = {runs}\nseed = 99\nduration_s = 12.0\n\
         [scale]\nmp = {{ dist = \"uniform\", lo = 0.9, hi = 1.1 }}\n\
         Jp = {{ dist = \"uniform\", lo = 0.9, hi = 1.1 }}\nKm = {{ dist = \"uniform\", lo = 0.9, hi = 1.1 }}\n\
         Rm = {{ dist = \"uniform\", lo = 0.9, hi = 1.1 }}\nBp = {{ dist = \"uniform\", lo = 0.9, hi = 1.1 }}\n\
         [sensor]\nnoise_alpha = {{ dist = \"uniform\", lo = 0.0, hi = 0.001 }}\n\
         [faults.{fault}]\nprob = 1.0\n{body}\n"
    );
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios/campaigns/fault_test.toml");
    Campaign::from_str(&text, &path).expect("test campaign is valid")
}

fn check(base: &str, runs: u64, strict: bool) {
    let stop = AtomicBool::new(false);
    let mut recovering = 0;
    for (name, body, kind) in FAULTS {
        let c = campaign(base, name, body, runs, !strict);
        let outs = campaign::run_range(&c, 0..runs, &stop, &|_| {}).unwrap();
        let mut fired = 0;
        for o in &outs {
            assert_eq!(
                o.faults.len(),
                1,
                "{name} run {}: one fault per run",
                o.index
            );
            assert_eq!(o.faults[0].kind, kind);
            assert_eq!(
                o.violation_ticks, 0,
                "{base} {name} run {}: constraint violated: {o:?}",
                o.index
            );
            assert!(o.max_abs_v <= 10.0 + 1e-9);
            assert!(o.max_abs_theta_deg_before_trip <= 120.0 + 0.36, "{o:?}");
            if o.faults[0].fired_ticks > 0 {
                fired += 1;
            }
            if !o.safe {
                assert!(
                    !strict && (o.final_state == "swing_up" || o.final_state == "fall"),
                    "{base} {name} run {} ends unsafe: {o:?}",
                    o.index
                );
                recovering += 1;
            }
        }
        // Nearly every injection alters its run (a dropout of a still sample, or a timeout
        // while the controller is not active, may not).
        assert!(
            fired * 10 >= runs * 8,
            "{base} {name}: only {fired}/{runs} injections fired"
        );
        if kind == FaultKind::Nan || (kind == FaultKind::Dropout && strict) {
            // The measurement validation rides through up to `ride_through_ticks` (10) bad
            // samples on the model; a longer dropout latches `stale_measurement`.
            for o in &outs {
                let f = &o.faults[0];
                if f.fired_ticks == 0 {
                    continue;
                }
                if f.ticks <= 10 {
                    // Not latched by the fault itself (a later trip of the catching LQR
                    // on a +-10 % plant is the controller's).
                    assert!(
                        !matches!(
                            o.latched_fault.as_deref(),
                            Some(
                                "stale_measurement"
                                    | "non_finite_measurement"
                                    | "implausible_measurement"
                                    | "encoder_frozen"
                            )
                        ),
                        "{base} {name}: {o:?}"
                    );
                    assert!(f.handled.starts_with("ridden_through"), "{o:?}");
                } else if kind == FaultKind::Dropout {
                    assert_eq!(
                        o.latched_fault.as_deref(),
                        Some("stale_measurement"),
                        "{o:?}"
                    );
                }
            }
        }
    }
    assert!(
        recovering * 10 <= runs as usize * FAULTS.len(),
        "{base}: {recovering} runs still recovering at the end"
    );
}

#[test]
fn faults_end_safe_balance_stack() {
    check("base/balance_kalman_lqr.toml", 40, true);
}

#[test]
fn faults_end_safe_swingup_stack() {
    check("base/swingup_energy_kalman.toml", 30, false);
}
