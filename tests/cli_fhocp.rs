//! `qube fhocp` end to end on a short problem (fast): JSON summary on stdout, progress on
//! stderr, trajectory file; bad input is one error line.

use assert_cmd::Command;

fn tmpdir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("qube_cli_fhocp_{tag}_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn fhocp_solves_a_short_problem_and_writes_the_trajectory() {
    let d = tmpdir("ok");
    let prob = d.join("short.toml");
    std::fs::write(&prob, "horizon = 1.0\nintervals = 50\nsubsteps = 4\n").unwrap();
    let out = d.join("traj.json");
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["fhocp", "--problem"])
        .arg(&prob)
        .args(["--init", "zero", "--json", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("iter") && stderr.contains("cost") && stderr.contains("infeas"),
        "{stderr}"
    );
    let sum: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(sum["status"], "Solved");
    assert!(sum["kkt"]["stationarity"].as_f64().unwrap() <= 1e-6);
    assert!(sum.get("u").is_none(), "summary must not carry the arrays");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(file["u"].as_array().unwrap().len(), 50);
    assert_eq!(file["x"].as_array().unwrap().len(), 51);
    assert_eq!(file["cost"], sum["cost"]);
    // Warm start from the file: converged at once.
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["fhocp", "--quiet", "--json", "--problem"])
        .arg(&prob)
        .arg("--init")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let warm: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(warm["iterations"].as_u64().unwrap() <= 2, "{warm}");
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_bad_problem_file_is_one_error_line_naming_the_key() {
    let d = tmpdir("bad");
    let prob = d.join("bad.toml");
    std::fs::write(&prob, "horizon = 1.0\n[weights]\nvoltage = -3.0\n").unwrap();
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["fhocp", "--problem"])
        .arg(&prob)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    assert!(
        e.contains("bad.toml") && e.contains("weights.voltage"),
        "{e}"
    );
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["fhocp", "--init", "/nonexistent/t.json"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/t.json"));
    std::fs::remove_dir_all(&d).ok();
}
