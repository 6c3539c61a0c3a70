//! Finding (and, for tests, building) the emulated HIL library `libqube_emu_hil.so`.
//!
//! The emulated library is the `hw/emu-hil` crate (a cdylib). Cargo does not build a cdylib
//! for `cargo test -p qube-hw`, so tests call [`ensure_built`], which runs
//! `cargo build -p qube-emu-hil` once per process (same profile, same target dir) and returns
//! the path; the HIL backend then loads it exactly like the real `libhil.so` (pass it as
//! `HilConfig::library` or in `QUANSER_HIL_LIB`).

use std::path::PathBuf;
use std::sync::OnceLock;

/// File name of the emulated library.
pub const LIB_NAME: &str = "libqube_emu_hil.so";

/// The workspace root (compile-time location of this crate's parent).
fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn profile_dir() -> &'static str {
    let exe = std::env::current_exe().unwrap_or_default();
    if exe.components().any(|c| c.as_os_str() == "release") {
        "release"
    } else {
        "debug"
    }
}

/// Where the emulated library is looked for, in order: `$QUBE_EMU_HIL_LIB`, next to the
/// running executable (and one level up, for test binaries in `target/<profile>/deps`),
/// `$CARGO_TARGET_DIR/<profile>`, the workspace's `target/<profile>`.
pub fn candidates() -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = std::env::var_os("QUBE_EMU_HIL_LIB") {
        v.push(PathBuf::from(p));
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(d) = exe.parent() {
            v.push(d.join(LIB_NAME));
            if let Some(up) = d.parent() {
                v.push(up.join(LIB_NAME));
            }
        }
    }
    if let Some(t) = std::env::var_os("CARGO_TARGET_DIR") {
        v.push(PathBuf::from(t).join(profile_dir()).join(LIB_NAME));
    }
    v.push(
        workspace_root()
            .join("target")
            .join(profile_dir())
            .join(LIB_NAME),
    );
    v
}

/// The first candidate that exists.
pub fn locate() -> Option<PathBuf> {
    candidates().into_iter().find(|p| p.is_file())
}

/// Build the emulated library (once per process) and return its path.
pub fn ensure_built() -> Result<PathBuf, String> {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            let mut cmd = std::process::Command::new(cargo);
            cmd.current_dir(workspace_root())
                .args(["build", "-q", "-p", "qube-emu-hil"]);
            if profile_dir() == "release" {
                cmd.arg("--release");
            }
            let out = cmd
                .output()
                .map_err(|e| format!("cannot run cargo to build qube-emu-hil: {e}"))?;
            if !out.status.success() {
                return Err(format!(
                    "cargo build -p qube-emu-hil failed: {}",
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
            Ok(())
        })
        .clone()?;
    locate().ok_or_else(|| {
        format!(
            "{LIB_NAME} not found after building; looked in: {}",
            candidates()
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })
}
