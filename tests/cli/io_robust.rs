//! Issue 15, I/O half: what `qube` does with careless or hostile inputs, closed streams and
//! signals. Every case asserts the exit code class (README, "Exit codes"), a one-line error
//! naming the input, and no panic.

use assert_cmd::Command;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube-io-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn qube(args: &[&str]) -> std::process::Output {
    Command::cargo_bin("qube")
        .unwrap()
        .current_dir(root())
        .args(args)
        .timeout(Duration::from_secs(120))
        .output()
        .unwrap()
}

/// Exit code, and stderr checked to be at most one line without a panic.
fn code_and_err(o: &std::process::Output) -> (i32, String) {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!err.contains("panicked"), "a panic: {err}");
    assert!(err.lines().count() <= 1, "more than one line: {err}");
    (o.status.code().unwrap_or(-1), err)
}

#[test]
fn a_full_stdout_is_one_line_and_exit_4_a_closed_one_is_quiet() {
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full");
    if let Ok(full) = full {
        let o = std::process::Command::new(assert_cmd::cargo::cargo_bin("qube"))
            .arg("params")
            .stdout(full)
            .output()
            .unwrap();
        let (code, err) = code_and_err(&o);
        assert_eq!(code, 4, "{err}");
        assert!(err.contains("cannot write to stdout"), "{err}");
    }
    // A reader that goes away at once: EPIPE ends the program quietly (141, or 0 when the
    // pipe buffer took everything before the reader left).
    let mut c = std::process::Command::new(assert_cmd::cargo::cargo_bin("qube"))
        .args(["params"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(c.stdout.take());
    let o = c.wait_with_output().unwrap();
    let (code, err) = code_and_err(&o);
    assert!(code == 141 || code == 0, "{code}: {err}");
    assert!(err.is_empty(), "{err}");
}

#[test]
fn devices_fifos_and_missing_files_are_refused_at_once() {
    let d = tmp("kinds");
    let fifo = d.join("fifo.toml");
    let _ = std::fs::remove_file(&fifo);
    let have_fifo = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .is_ok_and(|s| s.success());
    let mut cases: Vec<(Vec<String>, i32, &str)> = vec![
        (
            vec!["params".into(), "--params".into(), "/dev/zero".into()],
            3,
            "not a regular file",
        ),
        (
            vec!["run".into(), "/dev/zero".into()],
            3,
            "not a regular file",
        ),
        (
            vec!["plot".into(), "/dev/zero".into()],
            3,
            "not a regular file",
        ),
        (
            vec!["fhocp".into(), "--problem".into(), "/dev/zero".into()],
            3,
            "not a regular file",
        ),
        (
            vec!["fhocp".into(), "--problem".into(), "/no/such.toml".into()],
            4,
            "cannot read",
        ),
        (
            vec!["log".into(), "check".into(), "/dev/zero".into()],
            3,
            "not a regular file",
        ),
        (
            vec![
                "log".into(),
                "recover".into(),
                "/no/such.mcap".into(),
                "/tmp/x.mcap".into(),
            ],
            4,
            "cannot read",
        ),
    ];
    // Every command tells a missing input (4) from one that is there but cannot be used (3).
    let v = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<String>>();
    for (args, want, msg) in [
        (v(&["run", "/no/such.toml"]), 4, "cannot read"),
        (v(&["campaign", "/no/such.toml"]), 4, "cannot read"),
        (
            v(&["design", "--params", "/dev/zero"]),
            3,
            "not a regular file",
        ),
        (
            v(&["design", "--design", "/no/such.toml"]),
            4,
            "cannot read",
        ),
        (v(&["identify", "motor", "/no/such.mcap"]), 4, "cannot read"),
        (
            v(&["identify", "motor", "/dev/zero"]),
            3,
            "expected a .mcap or .csv",
        ),
        (v(&["identify", "all", "/no/such.mcap"]), 4, "cannot read"),
        (v(&["freq", "open", "/no/such.mcap"]), 4, "cannot read"),
        (v(&["freq", "closed", "/no/such.csv"]), 4, "cannot read"),
        (v(&["plot", "/no/such.mcap"]), 4, "cannot read"),
        (v(&["plot", "/no/such.json"]), 4, "cannot read"),
        (v(&["qp", "replay", "/no/such.mcap"]), 4, "cannot read"),
        (v(&["qp", "replay", "/no/such.json"]), 4, "cannot read"),
        (
            v(&["check", "--device", "spi", "--config", "/no/such.toml"]),
            4,
            "cannot read",
        ),
        (
            v(&["check", "--device", "spi", "--config", "/dev/zero"]),
            3,
            "not a regular file",
        ),
        (
            v(&["rt-check", "--config", "/dev/zero"]),
            3,
            "not a regular file",
        ),
        (
            v(&["rt-check", "--config", "/no/such.toml"]),
            4,
            "cannot read",
        ),
    ] {
        cases.push((args, want, msg));
    }
    let garbage = d.join("garbage.json");
    std::fs::write(&garbage, "{").unwrap();
    let g = garbage.display().to_string();
    cases.push((v(&["qp", "replay", &g]), 3, "garbage.json"));
    cases.push((v(&["plot", &g]), 3, "garbage.json"));
    // Flags out of range are usage errors (2), with numbers in short form.
    cases.push((v(&["rt-check", "--duration", "1e300"]), 2, "got 1e300"));
    cases.push((
        v(&["rt-check", "--cpu", "9999"]),
        2,
        "--cpu: key `cpu`: CPU 9999",
    ));
    let scenario = root()
        .join("scenarios/mpc_balance.toml")
        .display()
        .to_string();
    cases.push((
        v(&["run", &scenario, "--live", "1.1.1.1:99999"]),
        2,
        "--live",
    ));
    // An empty log is refused naming the log, not the figure it would have made.
    let empty = d.join("empty.mcap");
    std::fs::write(&empty, "").unwrap();
    let e = empty.display().to_string();
    cases.push((
        v(&["plot", &e]),
        3,
        "empty.mcap: the log has no measurements",
    ));
    if have_fifo {
        let f = fifo.display().to_string();
        cases.push((
            vec!["params".into(), "--params".into(), f.clone()],
            3,
            "a FIFO",
        ));
        cases.push((vec!["run".into(), f], 3, "a FIFO"));
    }
    for (args, want, msg) in cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let t0 = Instant::now();
        let o = qube(&a);
        let (code, err) = code_and_err(&o);
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{args:?} took {:?}",
            t0.elapsed()
        );
        assert!(err.contains(msg), "{args:?}: {err}");
        if want != 1 {
            assert_eq!(code, want, "{args:?}: {err}");
        } else {
            assert_ne!(code, 0, "{args:?}: {err}");
        }
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_scenario_name_cannot_leave_the_output_directory() {
    let d = tmp("names");
    for name in ["../../x", "/abs/x", "a/b", ".."] {
        let f = d.join("s.toml");
        std::fs::write(
            &f,
            format!(
                "name = \"{name}\"\nduration_s = 0.1\n[controller.stabiliser]\nkind = \"lqr\"\n"
            ),
        )
        .unwrap();
        let o = qube(&["run", f.to_str().unwrap(), "--no-plot"]);
        let (code, err) = code_and_err(&o);
        assert_eq!(code, 3, "{name}: {err}");
        assert!(
            err.contains("key `name`") && err.contains("not a plain file name"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn device_errors_name_the_key() {
    let d = tmp("device");
    let f = d.join("s.toml");
    let text = std::fs::read_to_string(root().join("scenarios/balance_fd_lqr.toml")).unwrap();
    std::fs::write(
        &f,
        format!("{text}\n[device]\nkind = \"hil\"\n[device.safety]\nv_limit = \"ten\"\n"),
    )
    .unwrap();
    let o = qube(&["run", f.to_str().unwrap(), "--no-plot"]);
    let (code, err) = code_and_err(&o);
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("device.safety.v_limit"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn fhocp_without_a_solution_exits_5_and_its_file_reads_back() {
    let d = tmp("fhocp");
    let out = d.join("t.json");
    let o = qube(&[
        "fhocp",
        "--quiet",
        "--max-iter",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let (code, err) = code_and_err(&o);
    assert_eq!(code, 5, "{err}");
    assert!(err.contains("MaxIterations"), "{err}");
    // The last iterate was written, marked, and is accepted as a warm start.
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["status"], "MaxIterations");
    let o = qube(&[
        "fhocp",
        "--quiet",
        "--max-iter",
        "2",
        "--init",
        out.to_str().unwrap(),
    ]);
    let (code, err) = code_and_err(&o);
    assert!(code == 0 || code == 5, "{err}");
    // The shipped compact trajectory warm-starts the solver (no `resim` in the file).
    let o = qube(&[
        "fhocp",
        "--quiet",
        "--init",
        "scenarios/data/fhocp_default.json",
    ]);
    let (code, err) = code_and_err(&o);
    assert_eq!(code, 0, "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

fn realtime_run(log: &Path, signal: &str) -> std::process::Output {
    let c = std::process::Command::new(assert_cmd::cargo::cargo_bin("qube"))
        .current_dir(root())
        .args([
            "run",
            "scenarios/balance_fd_lqr.toml",
            "--realtime",
            "--no-plot",
            "--out",
        ])
        .arg(log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let ok = std::process::Command::new("kill")
        .args([signal, &c.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    c.wait_with_output().unwrap()
}

/// The Python `mcap` package's default reader, when python3 and the package are there.
fn python_mcap_messages(log: &Path) -> Option<usize> {
    let script = "import sys\nfrom mcap.reader import make_reader\nwith open(sys.argv[1], 'rb') as f:\n    print(sum(1 for _ in make_reader(f).iter_messages()))\n";
    let o = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(log)
        .output()
        .ok()?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        if err.contains("No module named") {
            eprintln!(
                "skipping the Python reader: python3 has no `mcap` package (pip install mcap)"
            );
            return None;
        }
        panic!("the Python mcap reader failed on {}: {err}", log.display());
    }
    String::from_utf8_lossy(&o.stdout).trim().parse().ok()
}

fn strict_messages(b: &[u8]) -> usize {
    let mut n = 0;
    for m in mcap::MessageStream::new(b).expect("a strict MCAP reader opens it") {
        m.expect("every message whole");
        n += 1;
    }
    n
}

#[test]
fn a_log_killed_by_sigkill_reads_everywhere_and_recovers_indexed() {
    let d = tmp("kill");
    let log = d.join("k.mcap");
    let o = realtime_run(&log, "-KILL");
    assert_eq!(o.status.code(), None, "killed by the signal");
    // qube's reader: the first 1.5 s less at most one flush period (0.1 s).
    let data = qube_plant::log::read_log(&log).unwrap();
    let messages = data.messages as usize;
    assert!(
        data.measurements >= 600,
        "{} measurements",
        data.measurements
    );
    assert!(data.end.damage.is_none(), "{:?}", data.end);
    assert!(data.metadata.contains_key("scenario"));
    // The mcap crate's strict reader (end magic and every record checked).
    let bytes = std::fs::read(&log).unwrap();
    let strict = strict_messages(&bytes);
    assert_eq!(strict, messages);
    if let Some(n) = python_mcap_messages(&log) {
        assert_eq!(n, messages);
    }
    assert!(!qube_plant::log::log_is_finalised(&log).unwrap());
    let (code, _) = code_and_err(&qube(&["log", "check", log.to_str().unwrap()]));
    assert_eq!(code, 7);
    // Recovered: finished, indexed, the same messages.
    let fixed = d.join("fixed.mcap");
    let (code, err) = code_and_err(&qube(&[
        "log",
        "recover",
        log.to_str().unwrap(),
        fixed.to_str().unwrap(),
    ]));
    assert_eq!(code, 0, "{err}");
    let b = std::fs::read(&fixed).unwrap();
    let s = mcap::Summary::read(&b).unwrap().expect("an indexed file");
    assert_eq!(s.stats.unwrap().message_count as usize, messages);
    assert!(qube_plant::log::log_is_finalised(&fixed).unwrap());
    let (code, _) = code_and_err(&qube(&["log", "check", fixed.to_str().unwrap()]));
    assert_eq!(code, 0);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn sigterm_stops_cleanly_and_exits_143() {
    let d = tmp("term");
    let log = d.join("t.mcap");
    let o = realtime_run(&log, "-TERM");
    let (code, err) = code_and_err(&o);
    assert_eq!(code, 143, "{err}");
    assert!(err.contains("stopped by signal 15"), "{err}");
    // The summary was printed and the log finished.
    assert!(String::from_utf8_lossy(&o.stdout).contains("scenario"));
    assert!(qube_plant::log::log_is_finalised(&log).unwrap());
    if let Some(n) = python_mcap_messages(&log) {
        assert!(n > 0);
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_bogus_record_length_in_a_compressed_chunk_is_damage_not_an_abort() {
    let d = tmp("bogus");
    let good = d.join("good.mcap");
    let o = qube(&[
        "run",
        "scenarios/balance_fd_lqr.toml",
        "--no-plot",
        "--out",
        good.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let b = std::fs::read(&good).unwrap();
    let bad_bytes = qube_testkit::mcap_bytes::with_bogus_inner_length(&b, 1 << 40);
    let bad = d.join("bad.mcap");
    std::fs::write(&bad, &bad_bytes).unwrap();
    let png = d.join("p.png");
    for args in [
        vec![
            "plot",
            bad.to_str().unwrap(),
            "--out",
            png.to_str().unwrap(),
        ],
        vec!["qp", "replay", bad.to_str().unwrap()],
        vec!["identify", "pendulum", bad.to_str().unwrap()],
        vec!["log", "check", bad.to_str().unwrap()],
    ] {
        let o = qube(&args);
        let (code, err) = code_and_err(&o);
        // An abort would be 134 (SIGABRT) or no code at all.
        assert!((1..=7).contains(&code), "{args:?}: {code} {err}");
    }
    let fixed = d.join("fixed.mcap");
    let (code, err) = code_and_err(&qube(&[
        "log",
        "recover",
        bad.to_str().unwrap(),
        fixed.to_str().unwrap(),
    ]));
    assert_eq!(code, 0, "{err}");
    let _ = std::fs::remove_dir_all(&d);
}
