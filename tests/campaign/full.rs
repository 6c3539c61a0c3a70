//! The done-when campaign: `swingup_energy.toml` with 10 000 runs (about 30 s on 2 idle cores
//! in a release build; `cargo test --release --test campaign -- --ignored full::`).

use qube_campaign::{self as campaign, Campaign};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[test]
#[ignore = "10 000 closed-loop runs; run explicitly"]
fn swingup_energy_10000_runs_keep_the_constraints() {
    let p =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios/campaigns/swingup_energy.toml");
    let c = Campaign::load(&p).unwrap();
    let stop = AtomicBool::new(false);
    let outs = campaign::run_range(&c, 0..10_000, &stop, &|_| {}).unwrap();
    let a = campaign::aggregate(&c.name(), c.fingerprint, &outs, 0.0);
    println!("{}", a.table());
    assert_eq!(a.runs, 10_000);
    assert_eq!(a.constraint_violations, 0);
    assert!(a.worst_abs_v <= 10.0 + 1e-9);
    assert!(a.worst_abs_theta_deg_before_trip <= 120.0 + 0.36);
    // Every run with an injected fault ends safe or is still in the swing-up retry loop
    // within the limits.
    for o in outs.iter().filter(|o| !o.faults.is_empty() && !o.safe) {
        assert!(
            o.final_state == "swing_up" || o.final_state == "fall",
            "{o:?}"
        );
    }
    assert!(a.success_rate > 0.8, "success rate {}", a.success_rate);
}
