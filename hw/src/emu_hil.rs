//! Finding (and, for tests, building) the emulated HIL library `libqube_emu_hil.so`.
//!
//! The emulated library is the `hw/emu-hil` crate (a cdylib). Cargo does not build a cdylib
//! for `cargo test -p qube-hw`, so tests call [`ensure_built`], which runs
//! `cargo build -p qube-emu-hil` once per process (same profile, same target dir) and returns
//! the path; the HIL backend then loads it exactly like the real `libhil.so` (pass it as
//! `HilConfig::library` or in `QUANSER_HIL_LIB`).

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

/// File name of the emulated library.
pub const LIB_NAME: &str = "libqube_emu_hil.so";

/// The workspace root: found at run time by walking up from `$CARGO_MANIFEST_DIR` (cargo sets
/// it for the tests it runs) or the current directory to the `Cargo.toml` with `[workspace]`;
/// the compile-time location of this crate is the last resort (a shared target dir can hold a
/// `qube-hw` built from another checkout, whose baked-in path may no longer exist).
fn workspace_root() -> PathBuf {
    let starts = [
        std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from),
        std::env::current_dir().ok(),
    ];
    for start in starts.into_iter().flatten() {
        let mut d = Some(start.as_path());
        while let Some(dir) = d {
            let toml = dir.join("Cargo.toml");
            if std::fs::read_to_string(&toml).is_ok_and(|t| t.contains("[workspace]"))
                && dir.join("hw").join("emu-hil").is_dir()
            {
                return dir.to_path_buf();
            }
            d = dir.parent();
        }
    }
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

/// Newest modification time of the sources the emulated library is built from.
fn newest_source() -> Option<std::time::SystemTime> {
    fn walk(d: &std::path::Path, newest: &mut Option<std::time::SystemTime>) {
        let Ok(rd) = std::fs::read_dir(d) else { return };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, newest);
            } else if let Ok(t) = e.metadata().and_then(|m| m.modified()) {
                *newest = Some(newest.map_or(t, |n: std::time::SystemTime| n.max(t)));
            }
        }
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut newest = None;
    for d in [
        root.join("src"),
        root.join("emu-hil").join("src"),
        root.join("../plant/src"),
    ] {
        walk(&d, &mut newest);
    }
    for f in [
        root.join("Cargo.toml"),
        root.join("emu-hil").join("Cargo.toml"),
    ] {
        if let Ok(t) = std::fs::metadata(f).and_then(|m| m.modified()) {
            newest = Some(newest.map_or(t, |n: std::time::SystemTime| n.max(t)));
        }
    }
    newest
}

/// The library in this workspace's target dir when it is newer than every source it is
/// built from (then no cargo run is needed, which matters when other builds hold cargo's lock).
fn up_to_date() -> Option<PathBuf> {
    let lib = workspace_root()
        .join("target")
        .join(profile_dir())
        .join(LIB_NAME);
    let built = std::fs::metadata(&lib).and_then(|m| m.modified()).ok()?;
    (built > newest_source()?).then_some(lib)
}

/// The emulated HIL library could not be built, found or called.
#[derive(Debug, Clone, thiserror::Error)]
pub enum EmuHilError {
    /// cargo could not be started.
    #[error("cannot run cargo to build qube-emu-hil: {0}")]
    Cargo(#[source] Arc<std::io::Error>),
    /// `cargo build -p qube-emu-hil` failed; its standard error.
    #[error("cargo build -p qube-emu-hil failed: {stderr}")]
    BuildFailed {
        /// What cargo printed.
        stderr: String,
    },
    /// The library is not where a build puts it.
    #[error("{LIB_NAME} not found after building; looked in: {}", looked_in.join(", "))]
    NotFound {
        /// The paths searched.
        looked_in: Vec<String>,
    },
    /// The library at `path` could not be loaded.
    #[error("{}: {source}", path.display())]
    Load {
        /// The library file.
        path: PathBuf,
        /// The loader's error.
        #[source]
        source: Arc<libloading::Error>,
    },
    /// The library at `path` lacks the emulator's entry points.
    #[error("{} is not the emulated HIL library", path.display())]
    NotEmulator {
        /// The library file.
        path: PathBuf,
    },
    /// A board or identifier holds a NUL byte.
    #[error(transparent)]
    Nul(#[from] std::ffi::NulError),
    /// No card of that board and identifier is open in this process.
    #[error("no open emulated card {board}/{identifier}")]
    NoCard {
        /// The board type.
        board: String,
        /// The board identifier.
        identifier: String,
    },
    /// An entry point is missing.
    #[error("{0}")]
    Symbol(#[source] Arc<libloading::Error>),
    /// An entry point returned an error code.
    #[error("{call}: {code}")]
    Call {
        /// The entry point.
        call: &'static str,
        /// What it returned (< 0).
        code: i32,
    },
}

/// Build the emulated library (once per process, skipped when the built library is newer than
/// its sources) and return its path.
pub fn ensure_built() -> Result<PathBuf, EmuHilError> {
    if std::env::var_os("QUBE_EMU_HIL_LIB").is_none() {
        if let Some(p) = up_to_date() {
            return Ok(p);
        }
    }
    static BUILT: OnceLock<Result<(), EmuHilError>> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            let mut cmd = std::process::Command::new(cargo);
            cmd.current_dir(workspace_root())
                .args(["build", "-q", "-p", "qube-emu-hil"]);
            if profile_dir() == "release" {
                cmd.arg("--release");
            }
            let out = cmd.output().map_err(|e| EmuHilError::Cargo(Arc::new(e)))?;
            if !out.status.success() {
                return Err(EmuHilError::BuildFailed {
                    stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
                });
            }
            Ok(())
        })
        .clone()?;
    locate().ok_or_else(|| EmuHilError::NotFound {
        looked_in: candidates()
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
    })
}

/// What the emulated library saw for one card (layout identical to `qube_emu_hil::EmuStats`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EmuStats {
    /// PID of the dead session whose stale lock this open took over (0: none).
    pub stale_pid: i32,
    /// AO0 [raw V] the dead session last commanded (NaN: none).
    pub stale_ao0: f64,
    /// The dead session had the amplifier enabled (1) or not (0).
    pub stale_enabled: u8,
    /// The first AO0 written by this session [raw V] (NaN: none yet).
    pub first_ao0: f64,
    /// That first write came before the amplifier was enabled (1).
    pub first_ao0_before_enable: u8,
    /// AO writes so far.
    pub ao_writes: u64,
    /// Largest |voltage| the emulated amplifier applied [raw V].
    pub max_abs_applied_v: f64,
    /// Samples the reader task produced.
    pub samples: u64,
    /// Simulated time \[s\].
    pub sim_time: f64,
    /// The amplifier is enabled now (1).
    pub enabled: u8,
    /// The AO0 being applied now [raw V].
    pub ao0: f64,
    /// Samples lost to a full task buffer.
    pub overflows: i32,
    /// `hil_set_card_specific_options` calls that succeeded.
    pub options_calls: u32,
    /// The task's buffer overflow mode (-1 until set).
    pub overflow_mode: i32,
    /// The digital expiration state the watchdog was given (-1 until set).
    pub wd_digital_state: i32,
    /// Injected stalls (`stall_at` / `stall_ms`) that happened.
    pub stalls: u32,
}

/// The emulated library's test-only entry points for one open card: the true plant state
/// (read and overwrite, e.g. the "hands" of `qube check --emulate`), statistics, fault
/// injection. `dlopen` of the path the backend loaded returns the same image, so this sees the
/// backend's card.
pub struct EmuHilHandle {
    lib: libloading::Library,
    card: *mut std::ffi::c_void,
}

type FindFn =
    unsafe extern "C" fn(*const std::ffi::c_char, *const std::ffi::c_char) -> *mut std::ffi::c_void;
type StateFn = unsafe extern "C" fn(*mut std::ffi::c_void, *mut f64) -> i32;
type SetStateFn = unsafe extern "C" fn(*mut std::ffi::c_void, *const f64) -> i32;
type StatsFn = unsafe extern "C" fn(*mut std::ffi::c_void, *mut EmuStats) -> i32;
type InjectFn = unsafe extern "C" fn(*mut std::ffi::c_void, std::ffi::c_int, u8) -> i32;

impl EmuHilHandle {
    /// Attach to the open card `board`/`identifier` of the emulated library at `path`.
    pub fn attach(
        path: &std::path::Path,
        board: &str,
        identifier: &str,
    ) -> Result<Self, EmuHilError> {
        // SAFETY: the emulated library has no initialisers with side effects.
        let lib = unsafe { libloading::Library::new(path) }.map_err(|e| EmuHilError::Load {
            path: path.to_path_buf(),
            source: Arc::new(e),
        })?;
        let card = unsafe {
            let f = lib
                .get::<FindFn>(b"qube_emu_hil_card_by_ident\0")
                .map_err(|_| EmuHilError::NotEmulator {
                    path: path.to_path_buf(),
                })?;
            let b = std::ffi::CString::new(board)?;
            let i = std::ffi::CString::new(identifier)?;
            f(b.as_ptr(), i.as_ptr())
        };
        if card.is_null() {
            return Err(EmuHilError::NoCard {
                board: board.to_string(),
                identifier: identifier.to_string(),
            });
        }
        Ok(Self { lib, card })
    }

    fn sym<T>(&self, name: &[u8]) -> Result<libloading::Symbol<'_, T>, EmuHilError> {
        unsafe { self.lib.get::<T>(name) }.map_err(|e| EmuHilError::Symbol(Arc::new(e)))
    }

    /// The true plant state `[theta, alpha, theta_dot, alpha_dot]` in model units.
    pub fn state(&self) -> Result<[f64; 4], EmuHilError> {
        let f = self.sym::<StateFn>(b"qube_emu_hil_state\0")?;
        let mut x = [0.0; 4];
        match unsafe { f(self.card, x.as_mut_ptr()) } {
            r if r < 0 => Err(EmuHilError::Call {
                call: "qube_emu_hil_state",
                code: r,
            }),
            _ => Ok(x),
        }
    }

    /// Overwrite the true plant state.
    pub fn set_state(&self, x: [f64; 4]) -> Result<(), EmuHilError> {
        let f = self.sym::<SetStateFn>(b"qube_emu_hil_set_state\0")?;
        match unsafe { f(self.card, x.as_ptr()) } {
            r if r < 0 => Err(EmuHilError::Call {
                call: "qube_emu_hil_set_state",
                code: r,
            }),
            _ => Ok(()),
        }
    }

    /// The card's statistics.
    pub fn stats(&self) -> Result<EmuStats, EmuHilError> {
        let f = self.sym::<StatsFn>(b"qube_emu_hil_stats\0")?;
        let mut s = EmuStats::default();
        match unsafe { f(self.card, &mut s) } {
            r if r < 0 => Err(EmuHilError::Call {
                call: "qube_emu_hil_stats",
                code: r,
            }),
            _ => Ok(s),
        }
    }

    /// Assert or clear the amplifier-fault input.
    pub fn inject_amp_fault(&self, on: bool) -> Result<(), EmuHilError> {
        let f = self.sym::<InjectFn>(b"qube_emu_hil_inject\0")?;
        match unsafe { f(self.card, 0, on as u8) } {
            r if r < 0 => Err(EmuHilError::Call {
                call: "qube_emu_hil_inject",
                code: r,
            }),
            _ => Ok(()),
        }
    }
}
