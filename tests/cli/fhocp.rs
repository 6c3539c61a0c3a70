//! `qube fhocp` end to end on a short problem (fast): JSON summary on stdout, progress on
//! stderr, trajectory file; bad input is one error line.

use crate::common::{one_error_line, path, qube, succeeded, success_json};

fn tmpdir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("qube_cli_fhocp_{tag}_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The short problem of these tests (1 s, 50 intervals of 4 RK4 steps) as `short.toml` in
/// a fresh temporary directory `tag`; returns the directory and the file.
fn short_problem(tag: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let d = tmpdir(tag);
    let prob = d.join("short.toml");
    std::fs::write(&prob, SHORT).unwrap();
    (d, prob)
}

/// `qube fhocp --quiet --problem PROB` with `args` after it.
fn fhocp_quiet(prob: &std::path::Path, args: &[&str]) -> std::process::Output {
    let mut all = vec!["fhocp", "--quiet", "--problem", path(prob)];
    all.extend_from_slice(args);
    qube(&all)
}

const SHORT: &str = "horizon = 1.0\nintervals = 50\nsubsteps = 4\n";

#[test]
fn fhocp_solves_a_short_problem_and_writes_the_trajectory() {
    let (d, prob) = short_problem("ok");
    let out = d.join("traj.json");
    let o = qube(&[
        "fhocp",
        "--problem",
        path(&prob),
        "--init",
        "zero",
        "--json",
        "--out",
        path(&out),
    ]);
    succeeded(&o);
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
    let o = fhocp_quiet(&prob, &["--json", "--init", path(&out)]);
    let warm = success_json(&o);
    assert!(warm["iterations"].as_u64().unwrap() <= 2, "{warm}");
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_bad_problem_file_is_one_error_line_naming_the_key() {
    let d = tmpdir("bad");
    let prob = d.join("bad.toml");
    std::fs::write(&prob, "horizon = 1.0\n[weights]\nvoltage = -3.0\n").unwrap();
    let o = qube(&["fhocp", "--problem", path(&prob)]);
    let e = one_error_line(&o);
    assert!(
        e.contains("bad.toml") && e.contains("[weights] voltage = -3"),
        "{e}"
    );
    let o = qube(&["fhocp", "--init", "/nonexistent/t.json"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/t.json"));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_replans_from_a_given_state_and_refuses_a_bad_one() {
    let (d, prob) = short_problem("x0");
    let out = d.join("traj.json");
    // Arm displaced, pendulum past upright and moving: degrees and deg/s at the edge.
    let o = fhocp_quiet(
        &prob,
        &["--json", "--x0", "-20,200,30,-60", "--out", path(&out)],
    );
    let sum = success_json(&o);
    assert_eq!(sum["status"], "Solved");
    let tr = qube_ocp::fhocp::Trajectory::load(&out).unwrap();
    let x0 = [-20f64, 200.0, 30.0, -60.0].map(f64::to_radians);
    for (a, b) in tr.x[0].iter().zip(&x0) {
        assert!((a - b).abs() < 1e-12, "{:?}", tr.x[0]);
    }
    assert!(tr.resim.max_abs_theta <= 120f64.to_radians() + 1e-9);
    // The same state from that file as the neighbouring solution: no seed solve needed.
    let o = fhocp_quiet(
        &prob,
        &["--json", "--x0", "-18,195,30,-50", "--init", path(&out)],
    );
    let sum = success_json(&o);
    assert_eq!(sum["status"], "Solved");
    for (x0, what) in [("1,2,3", "four numbers"), ("130,0,0,0", "theta_max_deg")] {
        let o = qube(&["fhocp", "--x0", x0]);
        let e = one_error_line(&o);
        assert!(e.contains("--x0") && e.contains(what), "{e}");
    }
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_min_time_reports_the_free_final_time_optimum() {
    // T* = 0.40269 s of the report's [min_time] grid (verified by the fine bisection of
    // ocp/tests/fhocp/min_time.rs); the search's T is a verified horizon within 0.1 %.
    let o = qube(&["fhocp", "--min-time", "--quiet", "--json"]);
    let sum = success_json(&o);
    let t = sum["min_time_s"].as_f64().unwrap();
    assert!(
        (0.40269 * (1.0 - 2e-5)..=0.40269 * 1.001).contains(&t),
        "T = {t}"
    );
    assert!((sum["horizon_s"].as_f64().unwrap() - t).abs() < 1e-12);
}

#[test]
fn fhocp_problem_file_from_an_arbitrary_state_warm_starts_from_init() {
    // The problem file's x0 is a swinging state with the arm displaced; --init is a plan
    // from rest on the same grid: a re-plan from the nearest node of that plan.
    let d = tmpdir("init");
    let rest = d.join("rest.toml");
    std::fs::write(&rest, SHORT).unwrap();
    let plan = d.join("rest.json");
    let o = fhocp_quiet(&rest, &["--out", path(&plan)]);
    succeeded(&o);
    let moving = d.join("moving.toml");
    std::fs::write(&moving, format!("{SHORT}x0 = [0.5, 2.0, -3.0, 6.0]\n")).unwrap();
    let o = fhocp_quiet(&moving, &["--json", "--init", path(&plan)]);
    let sum = success_json(&o);
    assert_eq!(sum["status"], "Solved");
    assert!(
        sum["init"].as_str().unwrap().starts_with("replan:"),
        "{sum}"
    );
    assert!(sum["resim"]["max_abs_theta"].as_f64().unwrap() <= 120f64.to_radians() + 1e-9);
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_exports_every_format_plots_and_reads_each_back_with_init() {
    let (d, prob) = short_problem("export");
    let json = d.join("traj.json");
    let o = fhocp_quiet(
        &prob,
        &["--out", path(&json), "--plot", path(&d.join("fig.svg"))],
    );
    succeeded(&o);
    assert!(std::fs::metadata(d.join("fig.svg")).unwrap().len() > 20_000);
    let reference = qube_ocp::fhocp::Trajectory::load(&json).unwrap();
    for (name, by_flag) in [("csv", false), ("npz", true), ("mat", false)] {
        // The format by the extension, or by --format on a file named otherwise.
        let out = if by_flag {
            d.join(format!("traj_{name}.bin"))
        } else {
            d.join(format!("traj.{name}"))
        };
        let mut args = vec![
            "fhocp",
            "--quiet",
            "--problem",
            path(&prob),
            "--init",
            path(&json),
            "--out",
            path(&out),
        ];
        if by_flag {
            args.extend(["--format", name]);
        }
        succeeded(&qube(&args));
        let read = if by_flag {
            let p = d.join(format!("traj.{name}"));
            std::fs::rename(&out, &p).unwrap();
            p
        } else {
            out
        };
        let back = qube_ocp::fhocp::Trajectory::load(&read).unwrap();
        assert_eq!(back.u.len(), reference.u.len());
        // Warm start from the export: at the optimum at once.
        let o = fhocp_quiet(&prob, &["--json", "--init", path(&read)]);
        let warm = success_json(&o);
        assert!(warm["iterations"].as_u64().unwrap() <= 2, "{name}: {warm}");
        // qube plot draws a saved sequence.
        let png = d.join(format!("plot_{name}.png"));
        let o = qube(&["plot", path(&read), "--out", path(&png)]);
        succeeded(&o);
        assert!(std::fs::metadata(&png).unwrap().len() > 20_000);
    }
    let csv = std::fs::read_to_string(d.join("traj.csv")).unwrap();
    assert!(csv
        .lines()
        .any(|l| l == "t,u,theta,alpha,theta_dot,alpha_dot"));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_sweep_writes_points_table_and_family_and_refuses_bad_keys() {
    let (d, prob) = short_problem("sweep");
    let out = d.join("family");
    let o = fhocp_quiet(
        &prob,
        &[
            "--sweep",
            "mp=0.0216:0.0264:3",
            "--sweep",
            "voltage_max=8:10:2",
            "--format",
            "csv",
            "--out",
            path(&out),
        ],
    );
    succeeded(&o);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("6/6 solved"), "{stdout}");
    let table = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let mut lines = table.lines();
    assert!(lines
        .next()
        .unwrap()
        .starts_with("point,mp,voltage_max,status,cost,t_upright_s,max_abs_theta_deg,max_abs_v"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 6);
    for (k, r) in rows.iter().enumerate() {
        let f: Vec<&str> = r.split(',').collect();
        assert_eq!(f[3], "Solved", "{r}");
        let vmax: f64 = f[2].parse().unwrap();
        assert!(f[7].parse::<f64>().unwrap() <= vmax + 1e-9, "{r}");
        let tr = qube_ocp::fhocp::Trajectory::load(out.join(format!("point_{k:04}.csv"))).unwrap();
        assert_eq!(
            tr.params.mp.to_bits(),
            f[1].parse::<f64>().unwrap().to_bits()
        );
        assert_eq!(tr.problem.voltage_max, vmax);
    }
    assert!(std::fs::metadata(out.join("family.png")).unwrap().len() > 20_000);
    for (flag, want) in [
        ("mq=1:2:3", "unknown key `mq` (allowed: horizon"),
        ("theta_max_deg=90:200:3", "theta_max_deg = 200"),
        ("mp=1:2", "expected KEY=LO:HI:N"),
    ] {
        let o = qube(&["fhocp", "--sweep", flag]);
        assert_eq!(o.status.code(), Some(2));
        let e = one_error_line(&o);
        assert!(e.contains(flag) && e.contains(want), "{e}");
    }
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn fhocp_check_replays_and_tracks_a_sequence_over_a_campaign() {
    // The shipped sequence over 4 runs of the MPC campaign's spread: the MPC-tracked runs
    // reach the catch window (the campaign's documented result); the open loop is counted.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let o = qube(&[
        "fhocp",
        "--quiet",
        "--json",
        "--check",
        path(&root.join("scenarios/data/fhocp_default.json")),
        "--campaign",
        path(&root.join("scenarios/campaigns/swingup_mpc.toml")),
        "--runs",
        "4",
    ]);
    let v = success_json(&o);
    let r = v["results"].as_array().unwrap();
    assert_eq!(r.len(), 2);
    assert_eq!(r[0]["mode"], "open_loop");
    assert_eq!(r[1]["mode"], "mpc_tracked");
    for m in r {
        assert_eq!(m["runs"], 4);
        let ci = m["reached_ci95"].as_array().unwrap();
        let rate = m["reached_rate"].as_f64().unwrap();
        assert!(ci[0].as_f64().unwrap() <= rate && rate <= ci[1].as_f64().unwrap());
    }
    assert!(r[1]["reached"].as_u64().unwrap() >= 3, "{v}");
    let o = qube(&[
        "fhocp",
        "--check",
        "/nonexistent/t.json",
        "--campaign",
        path(&root.join("scenarios/campaigns/swingup_mpc.toml")),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/t.json"));
}
