//! The loop's tick with the LTV-MPC allocates nothing: `Engine::tick` (estimate, supervisor,
//! MPC feedback, safety), `Engine::after_write` (the MPC's preparation) and
//! `Engine::finish_tick`, counted by a global allocator over the whole `swingup_mpc.toml` run
//! (swing-up tracked by the MPC, the catch, the LQR balance) and over the balance MPC of
//! `mpc_steps.toml` (theta_ref steps), on solved ticks. (Failed MPC ticks allocate their QP
//! artefact after the write, by design; none occur in these runs, which the test checks.)
//!
//! No exception: the ticks on which a set-point MPC's theta_ref changes call
//! `LtvMpc::set_reference`, which keeps the terminal cost when the new end point linearises to
//! the same pair (a theta step of an upright set-point does) and otherwise solves the DARE on
//! fixed-size matrices, so those ticks allocate nothing either (they used to allocate ~376
//! times through the dynamic-size `riccati::dare`).

use qube_plant::device::QubeIo;
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::Telemetry;
use std::path::Path;

mod common;

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

/// Run `name` tick by tick; returns the ticks that allocated inside the engine's tick phases
/// (tick, count), the ticks on which theta_ref changed, and the number of ticks.
fn count(name: &str) -> (Vec<(u64, usize)>, Vec<u64>, u64) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("scenarios/{name}.toml"));
    let sf = ScenarioFile::load(&p).unwrap();
    let mut dev = sf.build_sim().unwrap();
    let mut eng = sf.build_engine(Telemetry::disabled(), false).unwrap();
    dev.set_enable(true).unwrap();
    let n = sf.n_ticks();
    let mut inside = Vec::new();
    for k in 0..n {
        let d = common::counted_tick(&mut dev, &mut eng, k);
        if d > 0 {
            inside.push((k, d));
        }
    }
    let failed = eng
        .supervisor
        .transitions()
        .iter()
        .filter(|t| t.reason.to_string().contains("mpc:"))
        .count();
    assert_eq!(
        failed,
        0,
        "{name}: MPC fallbacks {:?}",
        eng.supervisor.transitions()
    );
    let stats = eng.supervisor.controller_stats();
    let solved: u64 = stats
        .iter()
        .filter_map(|s| s.outcomes)
        .map(|o| o.solved)
        .sum();
    assert!(solved > 500, "{name}: only {solved} MPC ticks");
    let tr = eng.trace();
    let steps = (1..tr.len())
        .filter(|&i| tr[i].theta_ref != tr[i - 1].theta_ref)
        .map(|i| i as u64)
        .collect();
    (inside, steps, n)
}

#[test]
fn mpc_loop_ticks_do_not_allocate() {
    let (allocs, steps, ticks) = count("swingup_mpc");
    assert!(steps.is_empty());
    assert!(
        allocs.is_empty(),
        "swingup_mpc: allocating ticks {allocs:?} of {ticks}"
    );
    let (allocs, steps, ticks) = count("mpc_steps");
    // the theta_ref steps happen (so set_reference is exercised), and no tick allocates
    assert_eq!(steps.len(), 4, "{steps:?}");
    assert!(
        allocs.is_empty(),
        "mpc_steps: allocating ticks {allocs:?} of {ticks} (theta_ref steps at {steps:?})"
    );
}
