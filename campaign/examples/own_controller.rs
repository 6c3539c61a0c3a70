//! One's own controller in qube's loop: a balance law written here (an LQR with its own
//! weights, on the nearest upright branch of alpha, saturated at the safety layer's limit)
//! implements the runtime's `Controller` trait and takes the balance slot of a scenario's
//! stack, inside the scenario's estimator, supervisor (the scenario's LQR stays the
//! fallback) and safety layer; then the same controller runs a small campaign (randomised
//! parameters, noise and delay of `scenarios/campaigns/balance_fd_lqr.toml`).
//!
//! `cargo run --release -p qube-campaign --example own_controller [RUNS]` (run from the
//! repository root) prints the run's summary line and the campaign's success count.

use qube_campaign::{self as campaign, Campaign, HookError};
use qube_mpc::lqr::{lqr, DesignError};
use qube_plant::lti::{LinearPlant, NumericError};
use qube_plant::State;
use qube_runtime::control::{ControlInput, Controller, Outcome};
use qube_runtime::runner::{run_engine_on, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::supervisor::Controllers;
use qube_runtime::telemetry::Telemetry;
use std::f64::consts::{PI, TAU};
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// u = -K (x - [theta_ref, upright, 0, 0]), clamped to the safety layer's saturation.
struct MyBalance {
    k: [f64; 4],
}

/// Why the balance law cannot be designed for a plant.
#[derive(Debug, thiserror::Error)]
enum MyDesignError {
    /// The upright linearisation failed.
    #[error(transparent)]
    Linearise(#[from] NumericError),
    /// The Riccati equation has no stabilising solution.
    #[error(transparent)]
    Lqr(#[from] DesignError),
}

impl MyBalance {
    fn design(p: &qube_plant::Params) -> Result<Self, MyDesignError> {
        // More weight on the arm angle than the report's 8.1.2 weights, a dearer voltage.
        let plant = LinearPlant::upright(p)?;
        let g = lqr(&plant, &[8.0, 2.0, 0.5, 0.2], 2.0)?;
        Ok(MyBalance {
            k: [g.k[0], g.k[1], g.k[2], g.k[3]],
        })
    }
}

impl Controller for MyBalance {
    fn name(&self) -> &'static str {
        "my-balance"
    }
    fn engage(&mut self, _x: &State, _t: f64) {}
    fn update(&mut self, i: &ControlInput) -> Outcome {
        let up = PI + TAU * ((i.x[1] - PI) / TAU).round();
        let e = [i.x[0] - i.theta_ref, i.x[1] - up, i.x[2], i.x[3]];
        let u: f64 = -(0..4).map(|j| self.k[j] * e[j]).sum::<f64>();
        Outcome::Command(u.clamp(-i.vsat, i.vsat))
    }
}

fn put_mine(sf: &ScenarioFile, ctl: &mut Controllers) -> Result<(), HookError> {
    ctl.balance = Some(Box::new(MyBalance::design(&sf.design)?));
    Ok(())
}

fn main() -> Result<(), HookError> {
    let runs: u64 = std::env::args().nth(1).map_or(Ok(8), |s| s.parse())?;
    let stop = AtomicBool::new(false);

    // One scenario run: the scenario's stack with the balance slot taken by MyBalance.
    let sf = ScenarioFile::load(Path::new("scenarios/balance_fd_lqr.toml"))?;
    let (mut ctl, artefacts) = sf.build_controllers_for(false)?;
    put_mine(&sf, &mut ctl)?;
    let engine = sf.build_engine_from(ctl, Telemetry::disabled(), false)?;
    let mut dev = sf.build_sim()?;
    let r = run_engine_on(
        &sf,
        &mut dev,
        engine,
        artefacts,
        &RunOptions::default(),
        &stop,
    )?;
    let s = &r.summary;
    println!(
        "scenario   {}: {} ticks, final alpha error {:.3} deg, max |theta| {:.2} deg, max |V| {:.3} V, rms theta error {:.3} deg, faults {}",
        s.scenario,
        s.ticks,
        s.final_alpha_err_deg.unwrap_or(f64::NAN),
        s.max_abs_theta_deg,
        s.max_abs_v,
        s.rms_theta_err_deg,
        s.faults.len()
    );
    // The scenario's stabiliser catches; MyBalance balances once the catch has settled.
    let tr = r.engine.trace();
    let mine = tr
        .iter()
        .filter(|row| row.mode.as_str() == "balance")
        .count();
    println!("           MyBalance ran {mine} of {} ticks", tr.len());
    assert!(mine > tr.len() * 9 / 10 && s.faults.is_empty());
    assert!(s.final_alpha_err_deg.is_some_and(|e| e < 1.0));

    // A small campaign of the same controller (runs in parallel on the rayon pool).
    let mut c = Campaign::load(Path::new("scenarios/campaigns/balance_fd_lqr.toml"))?;
    c.spec.runs = runs;
    let outs = campaign::run_range_with(&c, 0..runs, &stop, &|_| {}, Some(&put_mine))?;
    let agg = campaign::aggregate(&c.name(), c.fingerprint, &outs, 0.0);
    println!(
        "campaign   {}: {}/{} successful, {} safe, constraint violations {}, worst |theta| {:.2} deg, worst |V| {:.3} V",
        agg.campaign, agg.successes, agg.runs, agg.safe_runs, agg.constraint_violations, agg.worst_abs_theta_deg, agg.worst_abs_v
    );
    assert_eq!(agg.runs, runs);
    assert_eq!(agg.constraint_violations, 0);
    Ok(())
}
