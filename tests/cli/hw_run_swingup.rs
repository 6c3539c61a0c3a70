//! `qube run` on the emulated devices, through the whole path a lab user takes: scenario file ->
//! `crate::cli::device` -> `qube_hw::SafeDevice` (calibrate, arm, supervisor modes) -> the
//! emulated HIL library (loaded like `libhil.so`) or the emulated SPI peer -> the runtime loop
//! in simulated time (HIL: the library's `clock=fast`; SPI: the peer steps one period per
//! frame). The swing-up scenario must catch and balance through both; an amplifier fault
//! injected by the HIL emulator and an arm-travel trip of the driver must end the run in a
//! latched Fault that the summary reports.

use assert_cmd::Command;
use serde_json::Value;
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A fresh directory for this test's log and the emulator's lock files (so parallel tests
/// and other test binaries never share a board lock).
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube-hw-run-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `qube run ... --json`: the summary object, or the failure's output.
fn run(name: &str, args: &[&str]) -> (Value, PathBuf) {
    // The HIL emulator is a cdylib that `cargo test` does not build by itself.
    qube_hw::emu_hil::ensure_built().expect("build the emulated HIL library");
    let dir = scratch(name);
    let log = dir.join("run.mcap");
    let o = Command::cargo_bin("qube")
        .unwrap()
        .current_dir(&dir)
        .env("QUBE_EMU_HIL_LOCK_DIR", &dir)
        .arg("run")
        .args(args)
        .args(["--json", "--no-plot", "--out"])
        .arg(&log)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{args:?}: {out}\n{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    (v, log)
}

fn scenario(f: &str) -> String {
    root().join("scenarios").join(f).display().to_string()
}

/// Caught and balancing, within the limits the spec's safety layer enforces.
fn assert_caught_and_balanced(what: &str, v: &Value) {
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "{what}: caught {} t_catch {:.3} s  max|V| {:.3} V  max|theta| {:.2} deg  final alpha err {:.3} deg",
        v["caught"],
        f("t_catch_s"),
        f("max_abs_v"),
        f("max_abs_theta_deg"),
        f("final_alpha_err_deg")
    );
    assert_eq!(v["end"], "completed", "{what}: {v}");
    assert_eq!(v["caught"], true, "{what}: {v}");
    let t_catch = f("t_catch_s");
    assert!(t_catch > 0.2 && t_catch < 5.0, "{what}: t_catch {t_catch}");
    assert!(f("max_abs_v") <= 10.0 + 1e-9, "{what}: {v}");
    assert!(f("max_abs_v") > 5.0, "{what}: a swing-up saturates: {v}");
    assert!(f("max_abs_theta_deg") <= 120.0, "{what}: {v}");
    assert!(
        f("final_alpha_err_deg") < 5.0,
        "{what}: still upright at the end: {v}"
    );
    assert_eq!(v["faults"].as_array().unwrap().len(), 0, "{what}: {v}");
    let d = &v["device"];
    assert!(d["fault"].is_null(), "{what}: {d}");
    assert_eq!(d["state"], "Disabled", "{what}: stopped cleanly: {d}");
    // Armed -> SwingUp -> Balance: the driver followed the supervisor.
    assert!(d["mode_changes"].as_u64().unwrap() >= 2, "{what}: {d}");
    let tr: Vec<&str> = v["transitions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["to"].as_str().unwrap())
        .collect();
    assert_eq!(tr, ["swing_up", "catch", "balance"], "{what}: {v}");
}

#[test]
fn swingup_catches_and_balances_through_the_emulated_hil_library() {
    let (v, log) = run("hil", &[&scenario("swingup_hil.toml")]);
    assert_caught_and_balanced("emulated HIL", &v);
    assert!(v["device"]["name"].as_str().unwrap().contains("hil"), "{v}");
    let data = qube_plant::log::read_log(&log).unwrap();
    assert_eq!(data.t.len() as u64, v["ticks"].as_u64().unwrap());
}

#[test]
fn swingup_catches_and_balances_through_the_emulated_spi_peer() {
    // The simulator's scenario, unchanged, on the device: --device overrides the file.
    let (v, _) = run(
        "spi",
        &[&scenario("swingup.toml"), "--device", "spi", "--emulate"],
    );
    assert_caught_and_balanced("emulated SPI", &v);
    assert_eq!(v["device"]["name"], "safe(spi)");
}

#[test]
fn amplifier_fault_from_the_hil_emulator_latches_fault_at_0_v() {
    // The emulator asserts the amplifier-fault input 3 s into its (simulated) time: 0.5 s of
    // calibration, then about 2.5 s of the run, while balancing.
    let (v, log) = run(
        "ampfault",
        &[
            &scenario("swingup.toml"),
            "--device",
            "hil",
            "--emulate",
            "--identifier",
            "ampfault?amp_fault_at=3.0",
        ],
    );
    println!("amp fault: {}", v["faults"]);
    assert_eq!(v["end"], "stopped", "the fault ends the run: {v}");
    let t_end = v["duration_s"].as_f64().unwrap();
    assert!(t_end > 2.0 && t_end < 3.0, "{v}");
    let d = &v["device"];
    assert_eq!(d["state"], "Fault", "latched: {d}");
    assert!(
        d["fault"].as_str().unwrap().contains("amplifier fault"),
        "{d}"
    );
    let faults: Vec<&str> = v["faults"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["fault"].as_str().unwrap())
        .collect();
    assert!(
        faults.contains(&"amplifier_fault"),
        "runtime saw it: {faults:?}"
    );
    assert!(
        faults.iter().any(|f| f.starts_with("device ")),
        "{faults:?}"
    );
    assert_eq!(
        v["transitions"].as_array().unwrap().last().unwrap()["to"],
        "fault"
    );
    let data = qube_plant::log::read_log(&log).unwrap();
    assert_eq!(*data.v_applied.last().unwrap(), 0.0, "0 V after the fault");
    assert!(
        data.faults.iter().any(|(_, f)| f.contains("amplifier")),
        "{:?}",
        data.faults
    );
}

#[test]
fn driver_arm_travel_trip_through_the_spi_peer_ends_the_run_in_fault() {
    // The driver's own limit (30 deg) is tighter than the runtime's (120 deg): the swing-up
    // runs the arm past it, the driver latches Fault and the run stops.
    let dir = scratch("armtravel");
    let text = std::fs::read_to_string(root().join("scenarios/swingup.toml")).unwrap();
    let file = dir.join("swingup_trip.toml");
    std::fs::write(
        &file,
        format!(
            "{text}\n[device]\nkind = \"spi\"\nemulate = true\n[device.safety]\ntheta_trip_deg = 30.0\n"
        ),
    )
    .unwrap();
    let (v, _) = run("armtravel-run", &[file.to_str().unwrap()]);
    let d = &v["device"];
    println!("arm travel: {d}");
    assert_eq!(v["end"], "stopped", "{v}");
    assert_eq!(d["state"], "Fault", "{d}");
    assert!(d["fault"].as_str().unwrap().contains("arm travel"), "{d}");
    assert!(v["duration_s"].as_f64().unwrap() < 5.0, "{v}");
    assert!(
        v["faults"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f["fault"].as_str().unwrap().contains("arm travel")),
        "the summary reports it: {v}"
    );
}

#[test]
fn device_flag_errors_are_one_line() {
    let o = Command::cargo_bin("qube")
        .unwrap()
        .args(["run", &scenario("swingup.toml"), "--emulate", "--no-plot"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("need --device"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[test]
fn missing_hil_library_is_one_line_naming_the_paths() {
    let o = Command::cargo_bin("qube")
        .unwrap()
        .env("QUANSER_HIL_LIB", "/nonexistent/qube-test/libhil.so")
        .args([
            "run",
            &scenario("swingup.toml"),
            "--device",
            "hil",
            "--no-plot",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    let last = err.trim().lines().last().unwrap();
    assert!(last.starts_with("error: cannot open device"), "{err}");
    assert!(last.contains("/nonexistent/qube-test/libhil.so"), "{err}");
    assert!(last.contains("/opt/quanser/lib/libhil.so"), "{err}");
    // A real device never runs in simulated time.
    assert!(err.contains("real-time clock"), "{err}");
}

/// A loop that stalls (the emulated library holds one `hil_write_analog` for 40 ms of wall
/// time, 1 s into its simulated time) finds ~20 samples queued in the HIL task buffer. The
/// backend reads past them and the loop acts on the newest; the run summary, the device info
/// and the MCAP log's `/timing` channel report the skipped samples. Real time (the emulator's
/// `clock=realtime`), with the host watchdog off and a board without a watchdog, so that the
/// stall (or a loaded test machine) does not end the run: at the defaults a 40 ms stall trips
/// the host watchdog, as it should.
#[test]
fn stalled_loop_skips_queued_samples_and_reports_them() {
    let dir = scratch("stall");
    let text = std::fs::read_to_string(root().join("scenarios/swingup_hil.toml"))
        .unwrap()
        .replace("duration_s = 20.0", "duration_s = 1.5")
        .replace("clock = \"simulated\"", "clock = \"realtime\"")
        .replace("[device.safety]", "[device.safety]\nhost_watchdog = false");
    assert!(text.contains("host_watchdog = false"), "{text}");
    let file = dir.join("stall.toml");
    std::fs::write(&file, text).unwrap();
    let (v, log) = run(
        "stall",
        &[
            &file.display().to_string(),
            "--identifier",
            "stall?stall_at=1.0&stall_ms=40&watchdog=0",
        ],
    );
    println!(
        "stall: skipped {} device {}",
        v["skipped_samples"], v["device"]
    );
    assert_eq!(v["end"], "completed", "{v}");
    assert_eq!(v["clock"], "realtime");
    // ~20 from the injected stall; a loaded machine may add a few stalls of its own.
    let skipped = v["skipped_samples"].as_u64().unwrap();
    assert!(skipped >= 12, "~20 samples queued: {v}");
    assert_eq!(v["device"]["skipped_samples"].as_u64(), Some(skipped));
    assert_eq!(v["device"]["overflows"].as_u64(), Some(0));
    assert!(
        v["device"]["setup"]
            .as_str()
            .unwrap()
            .contains("HIL watchdog unsupported"),
        "{v}"
    );
    let timing = qube_plant::log::read_topic(&log, "/timing").unwrap();
    let per_tick: Vec<u64> = timing
        .iter()
        .map(|m| m["skipped"].as_u64().unwrap())
        .collect();
    assert_eq!(
        per_tick.iter().sum::<u64>(),
        skipped,
        "the log has them too"
    );
    let most = per_tick.iter().copied().max().unwrap();
    assert!(
        most >= 12,
        "the stall's samples are read past on the tick after it: {most}"
    );
}
