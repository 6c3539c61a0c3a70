//! MCAP logs survive the ways a run can end: SIGKILL mid-run leaves everything but the last
//! second readable by the streaming reader; SIGINT finalises the file (summary, end magic).

use qube_plant::log::{log_is_finalised, read_log};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn scenario(dir: &Path) -> PathBuf {
    let src = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/swingup.toml"),
    )
    .unwrap();
    let text = src
        .replace("duration_s = 20.0", "duration_s = 30.0")
        .replace("clock = \"simulated\"", "clock = \"realtime\"");
    assert!(text.contains("clock = \"realtime\""));
    let p = dir.join("rt_swingup.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn spawn(dir: &Path, log: &Path) -> Child {
    Command::new(assert_cmd::cargo::cargo_bin("qube"))
        .current_dir(dir)
        .args([
            "run",
            scenario(dir).to_str().unwrap(),
            "--no-plot",
            "--out",
            log.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube-mcap-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} failed");
}

#[test]
fn sigkill_leaves_all_but_the_last_second_readable() {
    let dir = tmp("kill");
    let log = dir.join("run.mcap");
    let mut child = spawn(&dir, &log);
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(3500));
    signal(&child, "-KILL");
    child.wait().unwrap();
    let ran = t0.elapsed().as_secs_f64();
    assert!(
        !log_is_finalised(&log).unwrap(),
        "a killed run cannot have written its summary"
    );
    let d = read_log(&log).unwrap();
    let t_last = d.t.last().copied().unwrap_or(0.0);
    // The process needs a moment to start before t = 0; allow that plus the flush period.
    assert!(
        t_last >= ran - 1.0 - 0.6,
        "only {t_last:.2} s readable after {ran:.2} s"
    );
    // Consecutive ticks, no hole: the streaming reader got every complete chunk.
    for w in d.t.windows(2) {
        assert!(
            (w[1] - w[0] - 0.002).abs() < 1e-9,
            "gap {} -> {}",
            w[0],
            w[1]
        );
    }
    assert_eq!(d.t.first().copied(), Some(0.0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sigint_finalises_the_log() {
    let dir = tmp("int");
    let log = dir.join("run.mcap");
    let mut child = spawn(&dir, &log);
    std::thread::sleep(Duration::from_millis(2500));
    signal(&child, "-INT");
    let status = child.wait().unwrap();
    // A run stopped by SIGINT exits 130 after a clean stop (README, exit codes).
    assert_eq!(status.code(), Some(130), "qube run exited with {status}");
    assert!(
        log_is_finalised(&log).unwrap(),
        "SIGINT must leave a finalised MCAP file"
    );
    let d = read_log(&log).unwrap();
    assert!(!d.truncated);
    assert_eq!(
        d.dropped,
        Some(0),
        "the final stats record carries the drop count"
    );
    let t_last = *d.t.last().unwrap();
    assert!(t_last > 1.0 && t_last < 29.0, "stopped at {t_last}");
    assert!(d.metadata.contains_key("params") && d.metadata.contains_key("scenario"));
    assert!(d.metadata["scenario"]["toml"].contains("[controller.swingup]"));
    let _ = std::fs::remove_dir_all(&dir);
}
