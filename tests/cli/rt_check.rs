//! `qube rt-check` end to end: a short run prints every field of the machine check (text and
//! JSON), the flags reach the loop, bad values are one-line errors.

use crate::common::qube;
use serde_json::Value;

#[test]
fn text_report_has_every_field() {
    let out = qube(&["rt-check", "--duration", "0.5"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8(out.stdout).unwrap();
    for key in [
        "loop                 500 Hz for 0.5 s (250 ticks)",
        "wake_us              p50 ",
        "p99.9 ",
        "sleep_overshoot_us",
        "deadline_misses",
        "sched_fifo",
        "mlockall",
        "loop_cpu",
        "page_faults",
        "kernel",
        "virtual_machine",
        "cpus                 online",
        "  cpu0 ",
        "SMT siblings",
        "boost",
        "cpuidle_governor",
        "smt_control",
        "isolcpus",
        "nohz_full",
        "rt_throttling",
        "loadavg",
        "verdict              ",
        "for 500 Hz: ",
        "spin_margin          100 us in use",
    ] {
        assert!(s.contains(key), "missing {key:?} in\n{s}");
    }
    // The histogram's rows add up to the ticks.
    let rows: u64 = s
        .lines()
        .filter(|l| l.contains(" us ") && l.trim_start().starts_with(char::is_numeric))
        .map(|l| l.split_whitespace().last().unwrap().parse::<u64>().unwrap())
        .sum();
    assert_eq!(rows, 250, "{s}");
}

#[test]
fn json_report_follows_the_flags() {
    let out = qube(&[
        "rt-check",
        "--duration",
        "0.4",
        "--json",
        "--spin-margin-us",
        "0",
        "--cpu",
        "none",
        "--no-fifo",
        "--no-mlock",
        "--load-us",
        "50",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let t = &v["timing"];
    assert_eq!(t["ticks"], 200);
    assert_eq!(t["spin_margin_us"], 0.0);
    assert_eq!(t["load_us"], 50.0);
    assert_eq!(t["fifo"], Value::Null);
    assert_eq!(t["mlocked"], false);
    assert_eq!(t["cpu"], Value::Null);
    assert_eq!(t["overslept"], 0, "no margin, nothing to overshoot");
    for k in ["p50_us", "p99_us", "p999_us", "max_us", "mean_us"] {
        assert!(t["wake"][k].as_f64().unwrap() >= 0.0, "{k}");
    }
    assert!(t["wake"]["max_us"].as_f64() >= t["wake"]["p999_us"].as_f64());
    let hist: u64 = t["wake_histogram"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["count"].as_u64().unwrap())
        .sum();
    assert_eq!(hist, 200);
    assert!(t["deadline_misses"].is_u64());
    let m = &v["machine"];
    assert!(m["cpus_allowed"].is_string());
    assert!(m["cpufreq"].is_array());
    let verdict = &v["verdict"];
    assert!(["ready", "marginal", "unfit"].contains(&verdict["level"].as_str().unwrap()));
    assert_eq!(verdict["rate_hz"], 500.0);
    assert!(
        verdict["margin_p999_us"].as_f64().unwrap() <= 1950.0,
        "50 us of load"
    );
    assert!(v["advice"].is_array());
    // Asked for no SCHED_FIFO and no mlock: the advice does not blame the machine for them.
    assert_eq!(t["fifo_requested"], Value::Null);
    assert_eq!(t["mlock_requested"], false);
    let advice = v["advice"].to_string();
    assert!(!advice.contains("was refused"), "{advice}");
    assert!(v["suggested_spin_margin_us"].as_f64().unwrap() >= 20.0);
}

#[test]
fn bad_values_are_one_line_errors() {
    for (args, want) in [
        (vec!["--duration", "0"], "--duration"),
        (
            vec!["--spin-margin-us", "5000"],
            "[realtime] key `spin_margin_us`",
        ),
        (vec!["--fifo-priority", "0"], "key `fifo_priority`"),
        (
            vec!["--cpu", "4096"],
            "--cpu: key `cpu`: CPU 4096 is not available",
        ),
        (vec!["--load-us", "2500"], "--load-us"),
    ] {
        let mut a = vec!["rt-check"];
        a.extend(args.iter());
        let out = qube(&a);
        // A flag out of range is a usage error (README, "Exit codes").
        assert_eq!(out.status.code(), Some(2), "{a:?}");
        let e = String::from_utf8(out.stderr).unwrap();
        assert_eq!(e.lines().count(), 1, "{e}");
        assert!(e.contains(want), "{a:?}: {e}");
    }
    let out = qube(&["rt-check", "--cpu", "x"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("\"auto\""));
}

/// `qube run --duration` overrides the file's length (how the soaks of `docs/benchmarks.md`
/// run a shipped scenario for ten minutes); in real time the summary reports the set-up and
/// the misses by phase.
#[test]
fn run_duration_override_and_the_realtime_summary() {
    let dir = std::env::temp_dir().join(format!("qube-rtrun-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("run.mcap");
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/balance_fd_lqr.toml");
    let out = qube(&[
        "run",
        scenario,
        "--realtime",
        "--duration",
        "0.4",
        "--json",
        "--no-plot",
        "--out",
        log.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ticks"], 200);
    assert_eq!(v["clock"], "realtime");
    let rt = &v["realtime"];
    assert_eq!(rt["spin_margin_us"], 100.0);
    assert!(rt["minor_faults"].is_u64() && rt["mlocked"].is_boolean());
    assert!(v["wake_us"]["p999"].is_f64());
    let by = &v["misses_by_phase"];
    let sum: u64 = ["wake", "read", "estimate", "decide", "write", "prepare"]
        .iter()
        .map(|p| by[p].as_u64().unwrap())
        .sum();
    assert_eq!(sum, v["deadline_misses"].as_u64().unwrap());
    assert!(v["miss_bursts"].as_u64().unwrap() <= sum);
    assert_eq!(v["worst_miss"].is_null(), sum == 0);
    let bad = qube(&[
        "run",
        scenario,
        "--duration",
        "0",
        "--no-plot",
        "--out",
        log.to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    let e = String::from_utf8(bad.stderr).unwrap();
    assert!(
        e.contains("balance_fd_lqr.toml: --duration: must be in (0, 86400] s, got 0"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
