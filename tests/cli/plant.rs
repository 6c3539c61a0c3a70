//! `qube params | linearize | analyze` end to end: the JSON numbers reproduce the report,
//! a perturbed parameter file changes them as physics says, bad files give one-line errors.

use crate::common::{complex_pairs as roots, json, qube};
use serde_json::Value;
use std::path::PathBuf;
use std::process::Output;

fn r4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

fn assert_roots4(v: &Value, want: &[(f64, f64)]) {
    let got: Vec<(f64, f64)> = roots(v).into_iter().map(|(a, b)| (r4(a), r4(b))).collect();
    assert_eq!(got, want);
}

fn temp_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qube-cli-plant-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn default_toml() -> String {
    let out = qube(&["params"]);
    assert!(out.status.success());
    String::from_utf8(out.stdout).unwrap()
}

/// stderr must be exactly one line starting with `error:`.
fn one_line_error(out: &Output) -> String {
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr.clone()).unwrap();
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.starts_with("error: "), "{err}");
    assert!(out.stdout.is_empty());
    err
}

#[test]
fn analyze_json_matches_the_report() {
    let v = json(&["analyze", "--json"]);
    assert_eq!(v["down"]["at"], "down");
    assert_eq!(v["up"]["at"], "up");
    assert_roots4(
        &v["down"]["poles"],
        &[
            (-0.5981, 15.6308),
            (-0.5981, -15.6308),
            (-0.5845, 2.7734),
            (-0.5845, -2.7734),
        ],
    );
    assert_roots4(
        &v["up"]["poles"],
        &[
            (-15.8255, 0.0),
            (14.7571, 0.0),
            (-0.6484, 2.8278),
            (-0.6484, -2.8278),
        ],
    );
    assert_roots4(
        &v["down"]["zeros_theta"],
        &[(-0.0294, 11.4262), (-0.0294, -11.4262)],
    );
    assert_eq!(roots(&v["down"]["zeros_alpha"]), vec![(0.0, 0.0); 2]);
    let d = &v["dominant"];
    let f = |k: &str, dec: i32| {
        let s = 10f64.powi(dec);
        (d[k].as_f64().unwrap() * s).round() / s
    };
    assert_eq!(f("omega_n", 2), 2.83);
    assert_eq!(f("xi", 3), 0.206);
    assert_eq!(f("peak_time_s", 2), 1.13);
    assert_eq!(f("overshoot_pct", 1), 51.6);
    assert_eq!(f("settling_time_s", 2), 7.87);
    // Shapes: A 4x4, B 4x1.
    let a = v["down"]["A"].as_array().unwrap();
    assert_eq!(a.len(), 4);
    assert!(a.iter().all(|r| r.as_array().unwrap().len() == 4));
    let b = v["down"]["B"].as_array().unwrap();
    assert!(b.len() == 4 && b.iter().all(|r| r.as_array().unwrap().len() == 1));
    // The theta row of A is [0, 0, 1, 0] (x = [theta, alpha, theta_dot, alpha_dot]).
    assert_eq!(a[0], serde_json::json!([0.0, 0.0, 1.0, 0.0]));
}

#[test]
fn linearize_agrees_with_analyze_and_tables_print() {
    let v = json(&["analyze", "--json"]);
    for at in ["down", "up"] {
        let l = json(&["linearize", "--at", at, "--json"]);
        assert_eq!(l, v[at]);
        let keys: Vec<&String> = l.as_object().unwrap().keys().collect();
        assert_eq!(keys.len(), 6);
        let table = qube(&["linearize", "--at", at]);
        assert!(table.status.success());
        let t = String::from_utf8(table.stdout).unwrap();
        assert!(t.contains("poles:") && t.contains("zeros theta/V:"), "{t}");
    }
    let t = String::from_utf8(qube(&["analyze"]).stdout).unwrap();
    assert!(
        t.contains("-0.5845 + 2.7734i") && t.contains("overshoot      51.6 %"),
        "{t}"
    );
}

#[test]
fn perturbed_params_change_the_poles_as_physics_says() {
    let base = json(&["analyze", "--json"]);
    // 30 % more arm inertia: the slow (arm) mode gets slower.
    let text = default_toml().replace("Jtot = 0.00032818", "Jtot = 0.000426634");
    assert!(text.contains("Jtot = 0.000426634"));
    let p = temp_file("heavy.toml", &text);
    let v = json(&["analyze", "--params", p.to_str().unwrap(), "--json"]);
    let slow = |v: &Value| roots(&v["down"]["poles"])[2].1;
    assert!(
        slow(&v) < slow(&base) - 0.2,
        "{} vs {}",
        slow(&v),
        slow(&base)
    );
    // ... and the pendulum mode, less damped by the (now more inert) arm's back-EMF damping,
    // becomes the one closest to the imaginary axis: the dominant pair switches to it.
    let fast_re = |v: &Value| roots(&v["down"]["poles"])[0].0;
    assert!(fast_re(&v) > fast_re(&base) + 0.1);
    assert!(v["dominant"]["omega_n"].as_f64().unwrap() > 10.0);
    // A stiffer cable: the slow mode gets faster.
    let text = default_toml().replace("Ks = 0.0027", "Ks = 0.0054");
    let p = temp_file("stiff.toml", &text);
    let v = json(&[
        "linearize",
        "--at",
        "down",
        "--params",
        p.to_str().unwrap(),
        "--json",
    ]);
    assert!(roots(&v["poles"])[2].1 > slow(&base) + 0.3);
    // Stronger gravity: the upright model's unstable pole moves right.
    let text = default_toml().replace("g = 9.81", "g = 12.0");
    let p = temp_file("heavy-g.toml", &text);
    let v = json(&[
        "linearize",
        "--at",
        "up",
        "--params",
        p.to_str().unwrap(),
        "--json",
    ]);
    let unstable = |v: &Value| roots(v).iter().map(|z| z.0).fold(f64::MIN, f64::max);
    assert!(unstable(&v["poles"]) > unstable(&base["up"]["poles"]) + 0.5);
}

#[test]
fn params_prints_and_round_trips() {
    let text = default_toml();
    assert!(text.starts_with('#') && text.contains("Ks = 0.0027"));
    let p = temp_file("default.toml", &text);
    let out = qube(&["params", "--params", p.to_str().unwrap()]);
    assert!(out.status.success());
    assert_eq!(String::from_utf8(out.stdout).unwrap(), text);
}

#[test]
fn bad_files_give_one_line_errors() {
    let p = temp_file(
        "neg.toml",
        &default_toml().replace("mp = 0.024", "mp = -0.024"),
    );
    let e = one_line_error(&qube(&["analyze", "--params", p.to_str().unwrap()]));
    assert!(e.contains("neg.toml") && e.contains("mp = -0.024"), "{e}");

    let p = temp_file("garbage.toml", "mr = 0.095\nthis is not toml [\n");
    let e = one_line_error(&qube(&[
        "linearize",
        "--at",
        "down",
        "--params",
        p.to_str().unwrap(),
    ]));
    assert!(e.contains("garbage.toml"), "{e}");

    let p = temp_file("unknown.toml", &(default_toml() + "\nfoo = 1.0\n"));
    let e = one_line_error(&qube(&["params", "--params", p.to_str().unwrap()]));
    assert!(e.contains("foo"), "{e}");

    let e = one_line_error(&qube(&[
        "analyze",
        "--params",
        "/nonexistent/p.toml",
        "--json",
    ]));
    assert!(e.contains("/nonexistent/p.toml"), "{e}");

    let e = one_line_error(&qube(&["linearize", "--at", "sideways"]));
    assert!(e.contains("sideways"), "{e}");
}
