//! `qube design` end to end: the JSON reproduces the report's gains and poles, a design file
//! or a parameter file changes them, bad files give one-line errors naming file and key.

use crate::common::{complex_pairs as poles, json, qube};
use serde_json::Value;
use std::path::PathBuf;

/// Every wanted pole has a got pole within `tol` (relative).
fn has_poles(v: &Value, want: &[(f64, f64)], tol: f64) {
    let got = poles(v);
    for w in want {
        let n = (w.0 * w.0 + w.1 * w.1).sqrt();
        assert!(
            got.iter()
                .any(|g| ((g.0 - w.0).powi(2) + (g.1 - w.1).powi(2)).sqrt() < tol * n),
            "{w:?} not in {got:?}"
        );
    }
}

fn tmp(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qube-cli-design-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn json_reproduces_the_report() {
    let v = json(&["design", "--json"]);
    let k: Vec<f64> = v["lqr"]["K"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for (g, w) in k.iter().zip([-1.1002, 18.5731, -0.3100, 1.4081]) {
        assert!((g - w).abs() < 1e-4 * w.abs().max(1.0), "{k:?}");
    }
    has_poles(
        &v["lqr"]["poles"],
        &[
            (-1.0902, 2.6766),
            (-1.0902, -2.6766),
            (-9.0871, 0.0),
            (-26.8665, 0.0),
        ],
        1e-4,
    );
    assert_eq!(v["lqr_integral"]["K"].as_array().unwrap().len(), 5);
    has_poles(
        &v["lqr_integral"]["poles"],
        &[(-1.8962, 3.9480), (-1.8962, -3.9480), (-3.4778, 0.0)],
        1e-4,
    );
    has_poles(
        &v["place"]["poles"],
        &[(-30.0, 0.0), (-20.0, 0.0), (-3.2, 2.4), (-3.2, -2.4)],
        1e-6,
    );
    has_poles(
        &v["place_integral"]["poles"],
        &[(-30.0, 0.0), (-20.0, 0.0), (-3.2, 2.4), (-3.2, -2.4)],
        1e-6,
    );
    assert_eq!(v["luenberger"]["L"].as_array().unwrap().len(), 4);
    has_poles(
        &v["luenberger"]["poles"],
        &[(-200.0, 0.0), (-100.0, 0.0)],
        1e-6,
    );
    has_poles(
        &v["kalman"]["poles"],
        &[
            (-6.2600, 7.4266),
            (-6.2600, -7.4266),
            (-16.8315, 6.1728),
            (-16.8315, -6.1728),
        ],
        5e-4,
    );
    let pid = &v["pid"];
    assert_eq!(pid["Kp"].as_f64(), Some(6.2));
    assert_eq!(pid["N"].as_f64(), Some(20.0));
    assert!(pid["crossover_rad_s"].as_f64().unwrap() > 3.5);
    assert!(pid["phase_margin_deg"].as_f64().unwrap() > 60.0);
    has_poles(
        &pid["closed_loop_poles"],
        &[(-1.26, 10.99), (-1.26, -10.99)],
        2e-3,
    );
}

#[test]
fn design_and_params_files_change_the_gains() {
    let base = json(&["design", "--json"]);
    let d = tmp("heavier_r.toml", "[lqr]\nr = 4.0\n[luenberger]\npoles = [[-150.0, 0.0], [-150.0, 0.0], [-90.0, 0.0], [-90.0, 0.0]]\n");
    let v = json(&["design", "--json", "--design", d.to_str().unwrap()]);
    let k = |v: &Value| v["lqr"]["K"][1].as_f64().unwrap();
    assert!(
        k(&v) < k(&base),
        "a heavier input weight must lower the gain"
    );
    has_poles(
        &v["luenberger"]["poles"],
        &[(-150.0, 0.0), (-90.0, 0.0)],
        1e-6,
    );
    // Same place poles, different plant: different gain, same poles.
    let params = String::from_utf8(qube(&["params"]).stdout).unwrap();
    let heavier = params
        .lines()
        .map(|l| {
            if l.starts_with("mp = ") {
                "mp = 0.03".to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let p = tmp("params.toml", &heavier);
    let v = json(&["design", "--json", "--params", p.to_str().unwrap()]);
    assert_ne!(v["place"]["K"], base["place"]["K"]);
    has_poles(&v["place"]["poles"], &[(-30.0, 0.0), (-3.2, 2.4)], 1e-6);
}

#[test]
fn bad_files_are_one_line_errors() {
    let d = tmp("bad.toml", "[lqr]\nq = [1.0, -2.0, 0.0, 0.0]\n");
    let out = qube(&["design", "--design", d.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("bad.toml") && err.contains("[lqr] q[1] = -2"),
        "{err}"
    );
    let d = tmp("unknown.toml", "[kalman]\nqq = 1\n");
    let out = qube(&["design", "--design", d.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("unknown.toml") && err.contains("qq"),
        "{err}"
    );
    let out = qube(&["design", "--params", "/nonexistent/params.toml"]);
    assert!(!out.status.success());
    assert_eq!(
        String::from_utf8_lossy(&out.stderr).trim().lines().count(),
        1
    );
}

#[test]
fn help_states_the_sign_convention() {
    let out = qube(&["design", "--help"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("u = -K (x - x_ref)"));
    let out = qube(&["design"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("lqr") && text.contains("kalman") && text.contains("phase margin"),
        "{text}"
    );
}
