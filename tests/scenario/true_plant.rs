//! The simulated plant by absolute values: `[plant.true]` in a scenario and `qube run FILE
//! --params TRUE.toml`. The design set (and every controller designed from it) stays the
//! file's; the simulator runs the given unit, which an identification then recovers.

use assert_cmd::Command;
use qube_plant::Params;
use qube_runtime::scenario::ScenarioFile;
use serde_json::Value;
use std::path::{Path, PathBuf};

const OPENLOOP: &str = r#"
duration_s = 1.0
[supervisor]
start = "track"
idle_s = 0.0
[controller.estimator]
kind = "fd"
[[controller.openloop.input]]
kind = "step"
amplitude = 0.5
t0 = 0.1
"#;

fn load(text: &str) -> Result<ScenarioFile, String> {
    ScenarioFile::from_str(text, Path::new("t.toml")).map_err(|e| e.to_string())
}

#[test]
fn true_table_sets_the_simulated_plant_and_keeps_the_design() {
    let sf = load(&format!(
        "{OPENLOOP}\n[plant.true]\nJp = 2.0e-5\nBr = 2.5e-4\nJtot = 3.0e-4\n"
    ))
    .unwrap();
    let d = Params::default();
    assert_eq!(sf.design, d);
    let t = sf.sim_params();
    assert_eq!((t.Jp, t.Br, t.Jtot), (2.0e-5, 2.5e-4, Some(3.0e-4)));
    assert_eq!((t.Bp, t.Ks, t.mp), (d.Bp, d.Ks, d.mp));
    // The simulator runs it, with the mismatch factors on top.
    let dev = sf.build_sim().unwrap();
    assert_eq!(dev.simulator().params().Jp, 2.0e-5);
    let sf = load(&format!(
        "{OPENLOOP}\n[plant.true]\nJp = 2.0e-5\n[plant.device]\nkind = \"sim\"\n[plant.device.mismatch]\nJp = 1.5\n"
    ))
    .unwrap();
    assert!((sf.build_sim().unwrap().simulator().params().Jp - 3.0e-5).abs() < 1e-18);
    // The log's metadata names the simulated unit; without the table there is no record.
    let meta = sf.metadata();
    let rec = meta.iter().find(|(n, _)| n == "plant_true").unwrap();
    assert_eq!(rec.1["Jp"].parse::<f64>().unwrap(), 2.0e-5);
    let plain = load(OPENLOOP).unwrap();
    assert_eq!(plain.sim_params(), plain.design);
    assert!(plain.metadata().iter().all(|(n, _)| n != "plant_true"));
}

#[test]
fn true_table_errors_name_the_key() {
    for (extra, key) in [
        ("Jp = -1.0e-5", "Jp"),
        ("Bogus = 1.0", "Bogus"),
        ("Ks = \"stiff\"", "Ks"),
        ("Ts = 1.0e-3", "Ts"),
    ] {
        let e = load(&format!("{OPENLOOP}\n[plant.true]\n{extra}\n")).unwrap_err();
        assert!(
            e.starts_with("t.toml: ") && e.contains("[plant.true]") && e.contains(key),
            "{extra}: {e}"
        );
        assert!(!e.contains('\n'), "{e}");
    }
    let sf = load(OPENLOOP).unwrap();
    let bad = Params {
        Ts: 1e-3,
        ..Params::default()
    };
    let e = sf.with_true_params(&bad).unwrap_err().to_string();
    assert!(e.contains("Ts"), "{e}");
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube_true_plant_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn qube(args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::cargo_bin("qube")
        .unwrap()
        .args(args)
        .output()
        .unwrap()
}

/// `qube run ident_pendulum.toml --params TRUE.toml`, then `qube identify pendulum` finds
/// the given unit's pendulum, not the design set's.
#[test]
fn run_with_params_rehearses_the_experiment_on_the_given_unit() {
    let d = tmp("cli");
    let truth = Params {
        Jp: 1.3 * Params::default().Jp,
        Bp: 0.8 * Params::default().Bp,
        ..Params::default()
    };
    let tp = d.join("true.toml");
    truth.save(&tp).unwrap();
    let log = d.join("pend.mcap");
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/ident_pendulum.toml");
    let o = qube(&[
        "run".as_ref(),
        scenario.as_os_str(),
        "--params".as_ref(),
        tp.as_os_str(),
        "--out".as_ref(),
        log.as_os_str(),
        "--no-plot".as_ref(),
        "--json".as_ref(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = qube(&[
        "identify".as_ref(),
        "pendulum".as_ref(),
        log.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let jp = v["jp"].as_f64().unwrap();
    assert!(
        ((jp - truth.Jp) / truth.Jp).abs() < 0.02,
        "Jp {jp:e} vs true {:e}",
        truth.Jp
    );
    // A bad file is one line naming it; --params with a device is refused.
    let bad = d.join("bad.toml");
    std::fs::write(&bad, "Jp = 1.0\n").unwrap();
    let o = qube(&[
        "run".as_ref(),
        scenario.as_os_str(),
        "--params".as_ref(),
        bad.as_os_str(),
        "--no-plot".as_ref(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("bad.toml"), "{e}");
    let o = qube(&[
        "run".as_ref(),
        scenario.as_os_str(),
        "--params".as_ref(),
        tp.as_os_str(),
        "--device".as_ref(),
        "hil".as_ref(),
    ]);
    assert!(!o.status.success());
    std::fs::remove_dir_all(&d).ok();
}
