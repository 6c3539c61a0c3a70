//! `qube check` against the emulators (non-interactive `--emulate`): the right sign map passes
//! all four steps; a flipped sign fails the step that checks it and prints the fix.

use assert_cmd::Command;

fn qube() -> Command {
    // The HIL emulator is a cdylib that `cargo test` does not build by itself.
    qube_hw::emu_hil::ensure_built().expect("build the emulated HIL library");
    Command::cargo_bin("qube").unwrap()
}

fn run(args: &[&str]) -> (bool, String, String) {
    let o = qube().args(args).output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn check_passes_on_both_emulators() {
    for dev in ["hil", "spi"] {
        let (ok, out, err) = run(&["check", "--device", dev, "--emulate"]);
        assert!(ok, "{dev}: {out}\n{err}");
        assert_eq!(
            out.matches("PASS").count(),
            5,
            "{dev}: step 0 and the four checks\n{out}"
        );
        assert!(out.contains("all steps passed"), "{out}");
    }
    let (_, out, _) = run(&["check", "--device", "hil", "--emulate"]);
    assert!(
        out.contains("tach mean") && out.contains("agrees with enc0"),
        "{out}"
    );
}

#[test]
fn flipped_theta_sign_fails_step_1_with_the_fix() {
    let (ok, out, err) = run(&["check", "--device", "spi", "--emulate", "--theta-sign", "1"]);
    assert!(!ok);
    let step1 = out
        .lines()
        .find(|l| l.contains("theta") && l.contains("saw: enc0"))
        .unwrap();
    assert!(
        step1.contains("FAIL") && step1.contains("theta_sign = -1"),
        "{out}"
    );
    assert!(err.starts_with("error: sign check failed"), "{err}");
}

#[test]
fn flipped_alpha_sign_fails_steps_2_and_4() {
    let (ok, out, _) = run(&[
        "check",
        "--device",
        "hil",
        "--emulate",
        "--alpha-sign",
        "-1",
    ]);
    assert!(!ok);
    let fails: Vec<&str> = out.lines().filter(|l| l.contains("FAIL")).collect();
    assert_eq!(fails.len(), 2, "{out}");
    assert!(fails.iter().all(|l| l.contains("alpha_sign = 1")), "{out}");
}

#[test]
fn flipped_volt_sign_fails_step_3() {
    let (ok, out, _) = run(&["check", "--device", "spi", "--emulate", "--volt-sign", "1"]);
    assert!(!ok);
    let fails: Vec<&str> = out.lines().filter(|l| l.contains("FAIL")).collect();
    assert!(
        !fails.is_empty() && fails[0].contains("volt_sign = -1"),
        "{out}"
    );
}

#[test]
fn missing_hil_library_is_one_clear_line() {
    let (ok, _, err) = run(&[
        "check",
        "--device",
        "hil",
        "--library",
        "/nonexistent/libhil.so",
    ]);
    assert!(!ok);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("/opt/quanser/lib/libhil.so"), "{err}");
}
