//! `qube identify all` and `qube identify plan` end to end on a unit the project has not
//! seen (set with `qube run --params TRUE.toml`), and a log of another experiment refused
//! with its name.

use assert_cmd::Command;
use qube_plant::Params;
use serde_json::Value;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};

fn tmp() -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube_cli_ident_all_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn qube<I: AsRef<OsStr>>(args: impl IntoIterator<Item = I>) -> std::process::Output {
    Command::cargo_bin("qube")
        .unwrap()
        .args(args)
        .output()
        .unwrap()
}

fn run(d: &Path, scenario: &Path, truth: Option<&Path>, extra: &[&str]) -> PathBuf {
    let log = d.join(format!(
        "{}.mcap",
        scenario.file_stem().unwrap().to_string_lossy()
    ));
    let mut args: Vec<&OsStr> = vec![
        "run".as_ref(),
        scenario.as_os_str(),
        "--out".as_ref(),
        log.as_os_str(),
        "--no-plot".as_ref(),
    ];
    if let Some(t) = truth {
        args.extend(["--params".as_ref(), t.as_os_str()]);
    }
    args.extend(extra.iter().map(|s| OsStr::new(*s)));
    let o = qube(args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    log
}

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"))
}

#[test]
fn identify_all_and_plan_on_an_unseen_unit() {
    let d = tmp();
    let dflt = Params::default();
    let truth = Params {
        Jp: 1.18 * dflt.Jp,
        Jtot: Some(0.91 * dflt.jtot()),
        Br: 1.2 * dflt.Br,
        Bp: 0.82 * dflt.Bp,
        Ks: 1.15 * dflt.Ks,
        ..dflt
    };
    let tp = d.join("true.toml");
    truth.save(&tp).unwrap();
    let sine = run(&d, &shipped("ident_sine_sawtooth"), Some(&tp), &[]);
    let pend = run(&d, &shipped("ident_pendulum"), Some(&tp), &[]);
    let arm = run(&d, &shipped("ident_arm"), Some(&tp), &[]);
    let (out, fig) = (d.join("new.toml"), d.join("fit.png"));
    let o = qube([
        "identify".as_ref(),
        "all".as_ref(),
        sine.as_os_str(),
        pend.as_os_str(),
        arm.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--plot".as_ref(),
        fig.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let est = v["estimates"].as_array().unwrap();
    // Every method ran and was compared: 2 pendulum + 3 arm + 5 SEM estimates.
    assert_eq!(est.len(), 10, "{v}");
    assert!(est.iter().all(|e| e["rejected"].is_null()), "{v}");
    let new = Params::load(&out).unwrap();
    for (a, b, k) in [
        (new.Jp, truth.Jp, "Jp"),
        (new.jtot(), truth.jtot(), "Jtot"),
        (new.Br, truth.Br, "Br"),
        (new.Bp, truth.Bp, "Bp"),
        (new.Ks, truth.Ks, "Ks"),
    ] {
        assert!(((a - b) / b).abs() < 0.02, "{k}: {a:e} vs {b:e}");
    }
    assert!(std::fs::metadata(&fig).unwrap().len() > 10_000);

    // plan: the next sine sits on the unit's resonance, and the file runs.
    let next = d.join("next.toml");
    let o = qube([
        "identify".as_ref(),
        "plan".as_ref(),
        sine.as_os_str(),
        "--scenario".as_ref(),
        next.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let f_true = qube_ident::plan::resonances(&truth)
        .unwrap()
        .pendulum
        .omega_d
        / (2.0 * std::f64::consts::PI);
    let f_plan = v["plan"]["sine_hz"].as_f64().unwrap();
    assert!(
        (f_plan - f_true).abs() < 0.002 * f_true,
        "{f_plan} vs {f_true}"
    );
    run(&d, &next, Some(&tp), &[]);

    // A log of another experiment: a clear error naming it, not numbers.
    let bal = run(&d, &shipped("balance_fd_lqr"), None, &["--duration", "1"]);
    let o = qube(["identify".as_ref(), "all".as_ref(), bal.as_os_str()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("balance_fd_lqr") && e.contains("not an identification"),
        "{e}"
    );
    for (kind, log) in [("motor", &arm), ("stiffness", &pend), ("arm", &pend)] {
        let o = qube(["identify".as_ref(), kind.as_ref(), log.as_os_str()]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{kind} on {}: accepted", log.display());
        assert!(
            e.trim().lines().count() == 1 && e.contains(&*log.to_string_lossy()),
            "{e}"
        );
    }
    std::fs::remove_dir_all(&d).ok();
}
