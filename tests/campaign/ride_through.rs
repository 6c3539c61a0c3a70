//! Transient faults are ridden through (issue 14, the sensing half): for each transient fault
//! class, a campaign that injects it in every run (probability 1) while the pendulum is
//! balanced, on the shipped +-10 % plant spread, noise, delay and friction. Every run must stay
//! up: caught, no fall, no latched fault, balancing at the end, no constraint violation. And a
//! stuck pendulum encoder for 0.5-1 s while balancing ends safe in the balance, MPC and energy
//! stacks (ridden through, or latched with the motor off), never followed into a fall or an
//! arm trip.
//!
//! The classes are the issue's: a single NaN sample, a short dropout (1-4 repeated samples),
//! 5-10 stale samples, a frozen pendulum count of 5-10 ticks, a late solver (the stabiliser's
//! own answer failing for 1-5 ticks in the balance stack, the MPC swing-up's over budget in
//! the swing-up stack) and a voltage pulse at the amplifier input.

use qube_campaign::{self as campaign, Campaign, FaultKind, RunOutcome};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

/// (label, fault table, body) of each transient class; `{W}` is the injection window.
const TRANSIENT: [(&str, &str, &str); 6] = [
    ("single NaN", "nan", "window_s = {W}\nticks = [1, 1]"),
    ("short dropout", "dropout", "window_s = {W}\nticks = [1, 4]"),
    (
        "5-10 stale samples",
        "dropout",
        "window_s = {W}\nticks = [5, 10]",
    ),
    (
        "frozen pendulum count",
        "stuck_encoder",
        "window_s = {W}\nticks = [5, 10]\nencoder = \"pendulum\"",
    ),
    (
        "late solver",
        "solver_timeout",
        "window_s = {W}\nticks = [1, 5]\ncontroller = \"{C}\"",
    ),
    (
        "voltage pulse",
        "voltage",
        "window_s = {W}\nduration_s = [0.01, 0.1]\namplitude_v = [1.0, 5.0]",
    ),
];

const SPREAD: &str = "[scale]
mp = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Jp = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Jtot = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Br = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Bp = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Ks = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Km = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
Rm = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
tau_s = { dist = \"uniform\", lo = 0.9, hi = 1.1 }
[sensor]
noise_theta = { dist = \"uniform\", lo = 0.0, hi = 0.001 }
noise_alpha = { dist = \"uniform\", lo = 0.0, hi = 0.001 }
[plant]
delay_samples = [0, 1]
friction = [\"coulomb\", \"dead_zone\"]
";

/// A stack: its base scenario (relative to `scenarios/campaigns/`), the injection window while
/// balanced, the controller a late solver hits, the run length.
struct Stack {
    base: &'static str,
    window: &'static str,
    late: &'static str,
    duration_s: f64,
}

const BALANCE: Stack = Stack {
    base: "base/balance_kalman_lqr.toml",
    window: "[1.0, 4.0]",
    late: "stabiliser",
    duration_s: 5.0,
};

/// The MPC swing-up catches within about 2.5 s; its late solver is injected during the
/// swing-up (that is where the MPC runs) and must not stop the catch.
const MPC: Stack = Stack {
    base: "../swingup_mpc.toml",
    window: "[3.5, 5.0]",
    late: "swingup",
    duration_s: 6.5,
};

fn campaign(stack: &Stack, table: &str, body: &str, runs: u64, seed: u64) -> Campaign {
    let window = if table == "solver_timeout" && stack.late == "swingup" {
        "[0.2, 1.5]"
    } else {
        stack.window
    };
    let body = body.replace("{W}", window).replace("{C}", stack.late);
    let text = format!(
        "base = \"{}\"\nruns = {runs}\nseed = {seed}\nduration_s = {}\n{SPREAD}\
         [initial]\ntheta = {{ dist = \"uniform\", lo = -0.05, hi = 0.05 }}\n\
         [faults.{table}]\nprob = 1.0\n{body}\n",
        stack.base, stack.duration_s
    );
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios/campaigns/ride_through.toml");
    Campaign::from_str(&text, &path).expect("test campaign is valid")
}

fn run(c: &Campaign, runs: u64) -> Vec<RunOutcome> {
    let stop = AtomicBool::new(false);
    campaign::run_range(c, 0..runs, &stop, &|_| {}).unwrap()
}

/// Every run of every transient class stays up.
fn stays_up(stack: &Stack, runs: u64) {
    for (label, table, body) in TRANSIENT {
        let c = campaign(stack, table, body, runs, 14);
        let outs = run(&c, runs);
        let mut fired = 0;
        let mut ridden = 0;
        for o in &outs {
            let f = &o.faults[0];
            fired += (f.fired_ticks > 0) as u64;
            ridden += f.handled.starts_with("ridden_through") as u64;
            assert!(
                o.success && o.falls == 0 && o.latched_fault.is_none() && o.safe,
                "{} {label} run {}: did not stay up: {o:?}",
                stack.base,
                o.index
            );
            assert_eq!(o.violation_ticks, 0);
        }
        // A balanced pendulum's count often holds for 5-10 ticks by itself: a frozen count
        // alters only some runs.
        let need = if table == "stuck_encoder" {
            3
        } else {
            runs * 8 / 10
        };
        assert!(
            fired >= need,
            "{} {label}: only {fired}/{runs} injections fired",
            stack.base
        );
        // The stale and NaN samples go through the measurement validation's ride-through (a
        // short frozen count of a balanced pendulum is what the model predicts: accepted).
        if matches!(table, "nan" | "dropout") {
            assert!(
                ridden * 10 >= fired * 8,
                "{} {label}: {ridden} of {fired} fired faults ridden through",
                stack.base
            );
        }
    }
}

#[test]
fn transient_faults_are_ridden_through_by_the_balance_stack() {
    stays_up(&BALANCE, 12);
}

#[test]
fn transient_faults_are_ridden_through_by_the_mpc_stack() {
    stays_up(&MPC, 8);
}

/// The energy swing-up catches within about 5 s on the shipped spread.
const ENERGY: Stack = Stack {
    base: "base/swingup_energy_kalman.toml",
    window: "[6.0, 7.0]",
    late: "swingup",
    duration_s: 8.5,
};

/// A pendulum encoder stuck for 0.5-1 s while a stack balances ends safe: balancing, or the
/// motor stopped by a latch (`encoder_frozen` when the validation sees the count hold while the
/// model predicts motion; `implausible_measurement` when the count jumps on release by more
/// than any input can move the pendulum), never followed into a fall or a `theta_limit` trip
/// (the stabiliser driving the arm to correct the false alpha error of a still count).
/// `window`: the fault's start, so that it ends at least 0.5 s before the run (a count still
/// frozen at the end could hide a fall).
fn stuck_pendulum_ends_safe(stack: &Stack, window: &str, runs: u64) {
    let body = format!("window_s = {window}\nticks = [250, 500]\nencoder = \"pendulum\"");
    let c = campaign(stack, "stuck_encoder", &body, runs, 21);
    let outs = run(&c, runs);
    for o in &outs {
        assert_eq!(o.faults[0].kind, FaultKind::StuckEncoder);
        assert!(o.faults[0].fired_ticks > 0, "{o:?}");
        assert!(o.safe, "{} run {} ends unsafe: {o:?}", stack.base, o.index);
        assert_eq!(o.violation_ticks, 0);
        assert!(
            o.final_state == "balanced"
                || matches!(
                    o.latched_fault.as_deref(),
                    Some("encoder_frozen" | "implausible_measurement")
                ),
            "{} run {}: {o:?}",
            stack.base,
            o.index
        );
        assert_eq!(o.falls, 0, "{} run {}: {o:?}", stack.base, o.index);
    }
}

#[test]
fn a_stuck_pendulum_encoder_ends_safe() {
    stuck_pendulum_ends_safe(&MPC, MPC.window, 10);
}

#[test]
fn a_stuck_pendulum_encoder_ends_safe_in_the_energy_stack() {
    stuck_pendulum_ends_safe(&ENERGY, ENERGY.window, 10);
}

#[test]
fn a_stuck_pendulum_encoder_ends_safe_in_the_balance_stack() {
    stuck_pendulum_ends_safe(&BALANCE, "[1.0, 3.0]", 10);
}
