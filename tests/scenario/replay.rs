//! Open-loop replay (the FHOCP slot): the voltages an energy swing-up applied, saved as a
//! trajectory file (`t`, `u`, `x`) and replayed open loop on the same deterministic simulator,
//! reproduce the swing-up; the stabiliser catches it and the supervisor records why.

use qube_runtime::runner::{run_scenario, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use std::sync::atomic::AtomicBool;

const BASE: &str = r#"
duration_s = 6.0
[plant.device]
kind = "sim"
friction = "coulomb"
x0 = [0.0, 0.0092039, 0.0, 0.0]
[controller.estimator]
kind = "fd"
[controller.stabiliser]
kind = "lqr"
q = [2.0, 1.0, 0.2, 0.3]
[supervisor]
idle_s = 0.0
"#;

#[test]
fn replayed_swingup_is_caught() {
    let dir = std::env::temp_dir().join(format!("qube-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // 1. Closed-loop energy swing-up; keep the inputs up to the catch.
    let text = format!("{BASE}[controller.swingup]\nkind = \"energy\"\n");
    let sf = ScenarioFile::from_str(&text, &dir.join("energy.toml")).unwrap();
    let r = run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let t_catch = r.summary.t_catch_s.expect("closed loop catches");
    let tr = r.engine.trace();
    let rows: Vec<_> = tr.iter().filter(|x| x.t < t_catch - 1e-9).collect();
    let t: Vec<f64> = rows.iter().map(|x| x.t).collect();
    let u: Vec<f64> = rows.iter().map(|x| x.v_applied).collect();
    let x: Vec<[f64; 4]> = rows.iter().map(|x| x.x).collect();
    let json = serde_json::json!({"t": t, "u": u, "x": x});
    std::fs::write(dir.join("traj.json"), json.to_string()).unwrap();
    // 2. Replay it open loop.
    let text = format!("{BASE}[controller.swingup]\nkind = \"replay\"\nfile = \"traj.json\"\n");
    let sf = ScenarioFile::from_str(&text, &dir.join("replay.toml")).unwrap();
    let r2 = run_scenario(&sf, &RunOptions::default(), &AtomicBool::new(false)).unwrap();
    let s = &r2.summary;
    assert!(s.faults.is_empty(), "{:?}", s.faults);
    let t2 = s.t_catch_s.expect("replay is caught");
    assert!(
        (t2 - t_catch).abs() < 0.05,
        "replay caught at {t2}, closed loop at {t_catch}"
    );
    assert!(s.final_alpha_err_deg.unwrap() < 3.0);
    // The replayed voltages equal the recorded ones sample for sample until the hand-over.
    for (a, b) in tr
        .iter()
        .zip(r2.engine.trace())
        .take_while(|(a, _)| a.t < t_catch - 0.01)
    {
        assert!((a.v_applied - b.v_applied).abs() < 1e-12, "at {}", a.t);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
