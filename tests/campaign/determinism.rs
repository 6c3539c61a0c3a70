//! Campaign determinism: the same file gives the same per-run results whatever the thread
//! count; run `i` alone (also logged, also through `qube run --from-campaign`) is bit for bit
//! run `i` of the campaign; merging two shards gives the unsharded aggregate.

use crate::common::success_json;
use qube_campaign::{self as campaign, Campaign, ShardResult};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn load(name: &str) -> Campaign {
    Campaign::load(&root().join("scenarios/campaigns").join(name)).expect("campaign loads")
}

fn run_on(c: &Campaign, threads: usize, range: std::ops::Range<u64>) -> Vec<campaign::RunOutcome> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let stop = AtomicBool::new(false);
    pool.install(|| campaign::run_range(c, range, &stop, &|_| {}))
        .expect("campaign runs")
}

#[test]
fn same_results_with_one_and_two_threads() {
    let c = load("swingup_energy.toml");
    let a = run_on(&c, 1, 0..60);
    let b = run_on(&c, 2, 0..60);
    assert_eq!(a.len(), 60);
    for (x, y) in a.iter().zip(&b) {
        assert!(
            x.same_run(y),
            "run {} differs between 1 and 2 threads",
            x.index
        );
    }
    // The runs really differ from each other (the draws are not all the same).
    let hashes: std::collections::BTreeSet<u64> = a.iter().map(|o| o.trace_hash).collect();
    assert_eq!(hashes.len(), 60);
    let aa = campaign::aggregate("t", c.fingerprint, &a, 0.0);
    let ab = campaign::aggregate("t", c.fingerprint, &b, 0.0);
    assert!(aa.same_results(&ab));
}

#[test]
fn plan_depends_only_on_seed_and_index() {
    let c = load("swingup_energy.toml");
    assert_eq!(c.plan(17), c.plan(17));
    assert_ne!(c.plan(17), c.plan(18));
    let mut c2 = c.clone();
    c2.spec.seed += 1;
    assert_ne!(c.plan(17), c2.plan(17));
    // The spread stays inside the +-10 % bounds of the file.
    for i in 0..200 {
        let m = c.plan(i).mismatch;
        for f in [m.mp, m.Jp, m.Jtot, m.Br, m.Bp, m.Ks, m.Km, m.Rm, m.tau_s] {
            assert!((0.9..=1.1).contains(&f), "factor {f} out of [0.9, 1.1]");
        }
    }
}

/// The first failing run of the first 200 is replayed alone, with a log (as the artefact
/// and `qube run --from-campaign` do): same trace bit for bit.
#[test]
fn replayed_failing_run_is_bit_identical() {
    let c = load("swingup_energy.toml");
    let outs = run_on(&c, 2, 0..200);
    let fail = outs
        .iter()
        .find(|o| !o.success)
        .expect("a campaign of 200 faulted runs has a failing run");
    let dir = std::env::temp_dir().join(format!("qube_campaign_replay_{}", std::process::id()));
    let log = dir.join("replay.mcap");
    let stop = AtomicBool::new(false);
    let e = campaign::execute(&c, &c.plan(fail.index), Some(&log), &stop).expect("replay");
    assert!(
        e.outcome.same_run(fail),
        "replay of run {} differs",
        fail.index
    );
    assert!(log.metadata().map(|m| m.len() > 0).unwrap_or(false));
    // Through the CLI.
    let out = assert_cmd::Command::cargo_bin("qube")
        .unwrap()
        .args(["run", "--from-campaign"])
        .arg(root().join("scenarios/campaigns/swingup_energy.toml"))
        .args([
            "--index",
            &fail.index.to_string(),
            "--no-plot",
            "--json",
            "--out",
        ])
        .arg(dir.join("cli.mcap"))
        .output()
        .unwrap();
    let v = success_json(&out);
    assert_eq!(
        v["campaign_outcome"]["trace_hash"].as_u64(),
        Some(fail.trace_hash),
        "qube run --from-campaign differs from the campaign's run"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn merge_of_two_shards_equals_unsharded() {
    let c = load("balance_kalman_lqr.toml");
    let runs = 81;
    let all = run_on(&c, 2, 0..runs);
    let mut shards = Vec::new();
    for i in 0..2 {
        let r = campaign::shard_range(runs, Some((i, 2)));
        let outs = run_on(&c, 1, r);
        shards.push(ShardResult {
            campaign: c.name(),
            campaign_file: c.path.display().to_string(),
            fingerprint: format!("{:016x}", c.fingerprint),
            runs_total: runs,
            shard: Some([i, 2]),
            wall_s: 1.0,
            outcomes: outs,
            failures: vec![],
        });
    }
    // Through JSON, as the shards travel between machines.
    let dir = std::env::temp_dir().join(format!("qube_campaign_merge_{}", std::process::id()));
    let mut loaded = Vec::new();
    for (i, s) in shards.iter().enumerate() {
        let p = dir.join(format!("s{i}.json"));
        s.save(&p).unwrap();
        loaded.push(ShardResult::load(&p).unwrap());
    }
    let merged = campaign::merge(&loaded).unwrap();
    let direct = campaign::aggregate(&c.name(), c.fingerprint, &all, 2.0);
    assert_eq!(merged.runs, runs);
    assert!(
        merged.same_results(&direct),
        "merged:\n{}\ndirect:\n{}",
        merged.table(),
        direct.table()
    );
    assert_eq!(merged.wall_s, 2.0);
    // A shard twice is refused.
    let dup = vec![loaded[0].clone(), loaded[0].clone()];
    let e = campaign::merge(&dup).unwrap_err();
    assert!(matches!(e, campaign::ShardError::Overlap(_)), "{e:?}");
    assert!(e.to_string().contains("appears in two shards"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn shards_cover_every_run_once() {
    for (runs, n) in [(10u64, 3u64), (10000, 7), (5, 5), (3, 4)] {
        let mut seen = vec![0; runs as usize];
        for i in 0..n {
            for k in campaign::shard_range(runs, Some((i, n))) {
                seen[k as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&s| s == 1), "runs {runs} shards {n}");
    }
}

#[test]
fn cli_campaign_json_and_merge() {
    let dir = std::env::temp_dir().join(format!("qube_campaign_cli_{}", std::process::id()));
    let file = root().join("scenarios/campaigns/balance_fd_lqr.toml");
    let run = |extra: &[&str]| {
        let out = assert_cmd::Command::cargo_bin("qube")
            .unwrap()
            .arg("campaign")
            .arg(&file)
            .args([
                "--runs",
                "40",
                "--threads",
                "2",
                "--quiet",
                "--json",
                "--keep",
                "1",
                "--out",
            ])
            .arg(&dir)
            .args(extra)
            .output()
            .unwrap();
        success_json(&out)
    };
    let full = run(&[]);
    for k in [
        "runs",
        "success_rate",
        "success_ci95",
        "by_fault_class",
        "constraint_violations",
        "worst_abs_theta_deg",
        "worst_abs_v",
        "t_catch_s",
        "fallbacks",
        "faults",
        "wall_s",
        "failures",
    ] {
        assert!(full.get(k).is_some(), "--json lacks `{k}`");
    }
    assert_eq!(full["runs"], 40);
    let classes = &full["by_fault_class"];
    let by_class: u64 = ["no_fault", "transient", "persistent"]
        .iter()
        .map(|c| classes[c]["runs"].as_u64().expect("class runs"))
        .sum();
    assert_eq!(by_class, 40, "{classes}");
    for k in ["p50", "p90", "p99", "max"] {
        assert!(full["t_catch_s"].get(k).is_some());
    }
    assert!(dir.join("summary.png").exists());
    run(&["--shard", "0/2"]);
    run(&["--shard", "1/2"]);
    let out = assert_cmd::Command::cargo_bin("qube")
        .unwrap()
        .args(["campaign", "merge", "--json"])
        .arg(dir.join("shard_0_of_2.json"))
        .arg(dir.join("shard_1_of_2.json"))
        .output()
        .unwrap();
    let merged = success_json(&out);
    for k in [
        "runs",
        "successes",
        "success_ci95",
        "by_fault_class",
        "t_catch_s",
        "faults",
        "fallbacks",
        "worst_abs_theta_deg",
    ] {
        assert_eq!(merged[k], full[k], "merged `{k}` differs");
    }
    // Bad input: one line, no panic.
    let out = assert_cmd::Command::cargo_bin("qube")
        .unwrap()
        .args(["campaign"])
        .arg(&file)
        .args(["--shard", "2/2"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--shard"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn errors_name_the_file_and_the_key() {
    let base = root().join("scenarios/campaigns/x.toml");
    let head = "base = \"base/balance_kalman_lqr.toml\"\nruns = 10\nseed = 1\n";
    let cases = [
        (format!("{head}[scale]\nmq = {{ dist = \"uniform\", lo = 0.9, hi = 1.1 }}\n"), "mq"),
        (format!("{head}[scale]\nmp = {{ dist = \"uniform\", lo = 1.1, hi = 0.9 }}\n"), "scale.mp"),
        (format!("{head}[scale]\nmp = {{ dist = \"normal\", mean = 1.0, std = 0.1 }}\n"), "scale.mp"),
        (format!("{head}[faults.nan]\nprob = 1.5\nwindow_s = [0, 1]\nticks = [1, 2]\n"), "faults.nan.prob"),
        (format!("{head}[faults.nan]\nprob = 0.5\nwindow_s = [0, 99]\nticks = [1, 2]\n"), "faults.nan.window_s"),
        (format!("{head}[faults.solver_timeout]\nprob = 0.5\nwindow_s = [0, 1]\nticks = [1, 2]\ncontroller = \"swingup\"\n"), "faults.solver_timeout.controller"),
        ("base = \"nope.toml\"\nruns = 1\nseed = 1\n".to_string(), "base"),
        (format!("{head}bogus = 1\n"), "bogus"),
    ];
    for (text, key) in cases {
        let e = Campaign::from_str(&text, &base).unwrap_err().to_string();
        assert!(e.contains("x.toml"), "no file in: {e}");
        assert!(e.contains(key), "no key `{key}` in: {e}");
    }
    assert!(Campaign::from_str(head, Path::new(&base)).is_ok());
}

#[test]
fn wilson_interval_matches_closed_form() {
    // k = 0: [0, z^2 / (n + z^2)].
    let z: f64 = 1.959963984540054;
    let w = campaign::wilson95(0, 100);
    assert!(w[0].abs() < 1e-15);
    assert!((w[1] - z * z / (100.0 + z * z)).abs() < 1e-12);
    // Symmetric: k and n - k mirror.
    let a = campaign::wilson95(37, 120);
    let b = campaign::wilson95(83, 120);
    assert!((a[0] - (1.0 - b[1])).abs() < 1e-12 && (a[1] - (1.0 - b[0])).abs() < 1e-12);
    // Textbook value: 8 of 10 -> [0.4902, 0.9433].
    let c = campaign::wilson95(8, 10);
    assert!(
        (c[0] - 0.4902).abs() < 1e-4 && (c[1] - 0.9433).abs() < 1e-4,
        "{c:?}"
    );
}

/// Trace hashes and success of fixed runs of the two swing-up campaigns (no fault, each
/// fault class, failing runs), pinned from the code before the campaign path was made fast
/// (issue 14: lean outcome path, structured RK4 sensitivities, one codegen unit): every run
/// stays bit for bit what it was. A deliberate change of a controller, estimator, the
/// validation or the simulator changes them: re-pin from the failure message.
/// (run index, trace hash, success).
type Pin = (u64, u64, bool);

const PINNED: [(&str, [Pin; 10]); 2] = [
    (
        "swingup_energy.toml",
        [
            (0, 0x49813d99abc5d69e, true),
            (1, 0x971190710225caf3, true),
            (2, 0x8c569a1a65874bc4, true),
            (3, 0xd3315d529cc08802, true),
            (9, 0xd6a1f345a8f0a5b7, true),
            (10, 0x648354d701806b8e, true),
            (13, 0x9b487b066de74731, true),
            (22, 0xf5ac0b2dcf22b854, false),
            (28, 0x0110161049d62638, false),
            (62, 0xec616a2bc3693132, false),
        ],
    ),
    (
        "swingup_mpc.toml",
        [
            (0, 0x2b6ec0d584dfec1b, true),
            (1, 0xd4c920af93cc8859, true),
            (2, 0xc64d57cff80b82eb, true),
            (3, 0x1276f3bbb5c57761, true),
            (9, 0x8ec0fb1a7ff933b3, true),
            (10, 0x8c7db2ff33743181, true),
            (13, 0x3333fac3302a08c7, true),
            (62, 0xc98bcc78635d8147, false),
            (111, 0xa2ae3fe5f8b11b1d, false),
            (143, 0xb3dddf4f2ef40469, false),
        ],
    ),
];

#[test]
fn pinned_runs_keep_their_bits() {
    let mut got = Vec::new();
    let mut differ = false;
    for (file, pins) in PINNED {
        let c = load(file);
        for (i, hash, success) in pins {
            let o = run_on(&c, 1, i..i + 1).remove(0);
            differ |= o.trace_hash != hash || o.success != success;
            got.push(format!(
                "{file} ({i}, 0x{:016x}, {}),",
                o.trace_hash, o.success
            ));
        }
    }
    assert!(
        !differ,
        "runs differ from the pinned ones; now:\n{}",
        got.join("\n")
    );
}
