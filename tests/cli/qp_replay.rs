//! `qube qp replay`: re-solves captured failed-tick QPs with each backend; bad input is one
//! clear error line, never a panic.

use assert_cmd::Command;

const ART: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/mpc/tests/ltv_data/riccati_soft_l1_stall.json"
);

#[test]
fn replays_a_captured_qp_with_clarabel() {
    let out = Command::cargo_bin("qube")
        .unwrap()
        .args(["qp", "replay", ART, "--backend", "clarabel"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(s.contains("recorded: Fallback { reason: Timeout }"), "{s}");
    assert!(s.contains("replay (clarabel): Solved"), "{s}");
}

#[test]
fn bad_inputs_are_one_line_errors() {
    for args in [
        vec!["qp", "replay", "/no/such/log.mcap"],
        vec!["qp", "replay", ART, "--index", "7"],
        vec![
            "qp",
            "replay",
            concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml"),
        ],
    ] {
        let out = Command::cargo_bin("qube")
            .unwrap()
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let e = String::from_utf8_lossy(&out.stderr);
        assert_eq!(e.trim().lines().count(), 1, "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{e}");
    }
}
