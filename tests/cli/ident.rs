//! `qube identify` and `qube freq` end to end on CSV exports of synthetic experiments.

use assert_cmd::Command;
use qube_ident::excite::Excitation;
use qube_ident::log::to_csv;
use qube_ident::synth::{synthesize, Rig, SynthSettings, ENCODER_RES};
use qube_plant::Params;
use std::path::PathBuf;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube_cli_ident_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn truth() -> Params {
    let mut p = Params::default();
    p.Jp *= 1.12;
    p.Jtot = Some(p.jtot() * 0.9);
    p.Br *= 1.15;
    p.Bp *= 0.85;
    p
}

fn write(path: &PathBuf, p: &Params, e: &Excitation, s: &SynthSettings) {
    let out = synthesize(p, |t| e.value(t), s);
    std::fs::write(path, to_csv(&out.record, None)).unwrap();
}

#[test]
fn identify_sem_writes_params_within_2_percent() {
    let d = dir("sem");
    let log = d.join("res_saw.csv");
    let p = truth();
    let s = SynthSettings {
        noise_std: 0.5 * ENCODER_RES,
        ..Default::default()
    };
    write(&log, &p, &Excitation::resonance_plus_sawtooth(15.6308), &s);
    let out = d.join("fitted.toml");
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["identify", "sem"])
        .arg(&log)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["status"], "converged");
    let fitted = Params::load(&out).unwrap();
    for (a, b, k) in [
        (fitted.Jp, p.Jp, "Jp"),
        (fitted.jtot(), p.jtot(), "Jtot"),
        (fitted.Br, p.Br, "Br"),
        (fitted.Bp, p.Bp, "Bp"),
    ] {
        assert!(((a - b) / b).abs() < 0.02, "{k}: {a} vs {b}");
    }
}

#[test]
fn identify_pendulum_and_arm_text_output() {
    let d = dir("byhand");
    let p = truth();
    let log = d.join("free.csv");
    let s = SynthSettings {
        rig: Rig::ArmHeld,
        n: 10_000,
        x0: [0.0, 0.15, 0.0, 0.0],
        ..Default::default()
    };
    write(
        &log,
        &p,
        &Excitation::Step {
            amplitude: 0.0,
            t0: 0.0,
        },
        &s,
    );
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["identify", "pendulum"])
        .arg(&log)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("Bp =") && text.contains("wd ="), "{text}");

    let log = d.join("arm.csv");
    let s = SynthSettings {
        rig: Rig::PendulumHeld,
        n: 8000,
        ..Default::default()
    };
    write(
        &log,
        &p,
        &Excitation::Step {
            amplitude: 0.5,
            t0: 0.5,
        },
        &s,
    );
    let out = d.join("arm.toml");
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["identify", "arm"])
        .arg(&log)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let q = Params::load(&out).unwrap();
    assert!(((q.jtot() - p.jtot()) / p.jtot()).abs() < 0.01);
}

#[test]
fn freq_open_table_json_and_plots() {
    let d = dir("freq");
    let p = Params::default();
    let mut logs = vec![];
    for (i, w) in [3.0f64, 8.0, 20.0].iter().enumerate() {
        let log = d.join(format!("sine{i}.csv"));
        let s = SynthSettings {
            n: 10_000,
            ..Default::default()
        };
        write(
            &log,
            &p,
            &Excitation::Sine {
                amplitude: 0.2,
                w: *w,
            },
            &s,
        );
        logs.push(log);
    }
    for fig in ["bode.png", "bode.svg"] {
        let f = d.join(fig);
        let o = Command::cargo_bin("qube")
            .unwrap()
            .args(["freq", "open"])
            .args(&logs)
            .args(["--settle", "10", "--simulate", "--json", "--plot"])
            .arg(&f)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let m = v["measured"].as_array().unwrap();
        assert_eq!(m.len(), 3);
        for q in m {
            if q["theta_valid"].as_bool().unwrap() {
                assert!(q["theta_err_db"].as_f64().unwrap().abs() < 0.5);
                assert!(q["theta_err_deg"].as_f64().unwrap().abs() < 3.0);
            }
        }
        assert!(std::fs::metadata(&f).unwrap().len() > 1000);
    }
}

#[test]
fn bad_input_is_one_line_error() {
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["identify", "sem", "/nonexistent/log.mcap"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("cannot read"), "{err}");
    let d = dir("bad");
    let f = d.join("x.csv");
    std::fs::write(&f, "t,V,theta\n0,1,2\n").unwrap();
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["freq", "open"])
        .arg(&f)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("alpha"));
    // A window that is not an interval is a usage error naming the flags, not an empty record
    // (and NaN is not silently ignored).
    let ok = d.join("ok.csv");
    std::fs::write(&ok, "t,V,theta,alpha\n0,0,0,0\n0.002,1,0,0\n").unwrap();
    for window in [["1.5", "0.5"], ["nan", "2"], ["0", "nan"]] {
        let o = Command::cargo_bin("qube")
            .unwrap()
            .args(["identify", "motor"])
            .arg(&ok)
            .args(["--from", window[0], "--to", window[1]])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{window:?}: {err}");
        assert!(err.contains("--from") && err.contains("window"), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
}

#[test]
fn identify_noise_gives_a_covariance() {
    let d = dir("noise");
    let log = d.join("chirp.csv");
    let s = SynthSettings {
        noise_std: 0.5 * ENCODER_RES,
        ..Default::default()
    };
    write(&log, &Params::default(), &Excitation::default_chirp(), &s);
    for model in ["nonlinear", "linear"] {
        let o = Command::cargo_bin("qube")
            .unwrap()
            .args(["identify", "noise"])
            .arg(&log)
            .args(["--model", model, "--json"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let q: Vec<Vec<f64>> = serde_json::from_value(v["q"].clone()).unwrap();
        assert_eq!(q.len(), 4);
        for i in 0..4 {
            assert!(q[i][i] > 0.0);
            for j in 0..4 {
                assert!((q[i][j] - q[j][i]).abs() <= 1e-12 * q[i][i].max(q[j][j]));
            }
        }
        // The angles are measured, so their one-step errors are at the quantisation and
        // noise level (a few counts^2), far below the velocities'.
        assert!(
            q[0][0] < 1e-4 && q[1][1] < 1e-4 && q[3][3] > q[1][1],
            "{q:?}"
        );
    }
}
