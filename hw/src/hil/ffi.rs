//! The C ABI of Quanser's HIL API (`hil.h`), loaded at run time with `libloading`.
//!
//! Types (`QUBE_HARDWARE.md` 1.1.4): `t_card`/`t_task` are opaque pointers, `t_error` is a C
//! `int` (negative = error), `t_boolean` is one byte (`char`, signed on x86 and unsigned on
//! ARM, so we use `u8` with 0/1), `t_clock` / `t_buffer_overflow_mode` / `t_digital_state` are
//! C enums (`int`). Nothing here links against the SDK: qube builds and tests without it, and
//! when the library is missing the error lists every place that was tried.

use libloading::Library;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::path::PathBuf;

pub type TCard = *mut c_void;
pub type TTask = *mut c_void;
pub type TError = c_int;
pub type TBoolean = u8;
pub type TClock = c_int;
pub type TBufferOverflowMode = c_int;
pub type TDigitalState = c_int;

/// `HARDWARE_CLOCK_0`.
pub const HARDWARE_CLOCK_0: TClock = 0;
/// `BUFFER_MODE_OVERWRITE_ON_OVERFLOW`.
pub const BUFFER_MODE_OVERWRITE_ON_OVERFLOW: TBufferOverflowMode = 1;
/// `DIGITAL_STATE_LOW`.
pub const DIGITAL_STATE_LOW: TDigitalState = 0;
/// `num_samples` for an infinite task.
pub const INFINITE: u32 = u32::MAX;

/// Error codes named in `QUBE_HARDWARE.md` 1.1.4 (from gym-brt's `error_codes.py`).
pub mod qerr {
    use super::TError;
    pub const NOT_SUPPORTED: TError = -6;
    pub const FUNCTION_NOT_SUPPORTED: TError = -94;
    pub const BOARD_NOT_FOUND: TError = -108;
    pub const BOARD_ALREADY_OPEN: TError = -1073;
}

/// The library's environment variable that overrides the search.
pub const LIB_ENV: &str = "QUANSER_HIL_LIB";

/// Where `libhil` is looked for, in order: `$QUANSER_HIL_LIB`, `libhil.so` on the default
/// search path (new SDK), `/opt/quanser/lib/libhil.so`, `/opt/quanser/hil_sdk/lib/libhil.so`.
pub fn candidates(explicit: Option<&str>) -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = explicit {
        v.push(PathBuf::from(p));
    }
    if let Some(p) = std::env::var_os(LIB_ENV) {
        if !p.is_empty() {
            v.push(PathBuf::from(p));
        }
    }
    v.push(PathBuf::from("libhil.so"));
    v.push(PathBuf::from("/opt/quanser/lib/libhil.so"));
    v.push(PathBuf::from("/opt/quanser/hil_sdk/lib/libhil.so"));
    v
}

macro_rules! hil_fns {
    ($( $field:ident : $name:literal => fn($($arg:ty),*) -> $ret:ty ;)*) => {
        /// The resolved entry points. Copied out of the `Library`, which is kept alive alongside.
        #[allow(missing_docs)]
        pub struct Fns { $( pub $field: unsafe extern "C" fn($($arg),*) -> $ret, )* }
        impl Fns {
            unsafe fn load(lib: &Library) -> Result<Self, String> {
                Ok(Self { $( $field: *lib.get::<unsafe extern "C" fn($($arg),*) -> $ret>(concat!($name, "\0").as_bytes())
                    .map_err(|e| format!("symbol `{}` missing: {e}", $name))?, )* })
            }
        }
    };
}

hil_fns! {
    open: "hil_open" => fn(*const c_char, *const c_char, *mut TCard) -> TError;
    close: "hil_close" => fn(TCard) -> TError;
    write_analog: "hil_write_analog" => fn(TCard, *const u32, u32, *const f64) -> TError;
    write_digital: "hil_write_digital" => fn(TCard, *const u32, u32, *const TBoolean) -> TError;
    write_other: "hil_write_other" => fn(TCard, *const u32, u32, *const f64) -> TError;
    read_encoder: "hil_read_encoder" => fn(TCard, *const u32, u32, *mut i32) -> TError;
    read_digital: "hil_read_digital" => fn(TCard, *const u32, u32, *mut TBoolean) -> TError;
    read_analog: "hil_read_analog" => fn(TCard, *const u32, u32, *mut f64) -> TError;
    read_other: "hil_read_other" => fn(TCard, *const u32, u32, *mut f64) -> TError;
    set_encoder_counts: "hil_set_encoder_counts" => fn(TCard, *const u32, u32, *const i32) -> TError;
    set_digital_directions: "hil_set_digital_directions" => fn(TCard, *const u32, u32, *const u32, u32) -> TError;
    task_create_reader: "hil_task_create_reader" => fn(TCard, u32, *const u32, u32, *const u32, u32, *const u32, u32, *const u32, u32, *mut TTask) -> TError;
    task_set_buffer_overflow_mode: "hil_task_set_buffer_overflow_mode" => fn(TTask, TBufferOverflowMode) -> TError;
    task_start: "hil_task_start" => fn(TTask, TClock, f64, u32) -> TError;
    task_read: "hil_task_read" => fn(TTask, u32, *mut f64, *mut i32, *mut TBoolean, *mut f64) -> TError;
    task_get_buffer_overflows: "hil_task_get_buffer_overflows" => fn(TTask) -> c_int;
    task_stop: "hil_task_stop" => fn(TTask) -> TError;
    task_delete: "hil_task_delete" => fn(TTask) -> TError;
    watchdog_set_analog_expiration_state: "hil_watchdog_set_analog_expiration_state" => fn(TCard, *const u32, u32, *const f64) -> TError;
    watchdog_set_digital_expiration_state: "hil_watchdog_set_digital_expiration_state" => fn(TCard, *const u32, u32, *const TDigitalState) -> TError;
    watchdog_start: "hil_watchdog_start" => fn(TCard, f64) -> TError;
    watchdog_reload: "hil_watchdog_reload" => fn(TCard) -> TError;
    watchdog_stop: "hil_watchdog_stop" => fn(TCard) -> TError;
    watchdog_clear: "hil_watchdog_clear" => fn(TCard) -> TError;
}

type MsgFn = unsafe extern "C" fn(*const c_char, TError, *mut c_char, usize) -> TError;

/// A loaded HIL library.
pub struct HilLib {
    pub fns: Fns,
    msg: Option<MsgFn>,
    path: PathBuf,
    _common: Option<Library>,
    _lib: Library,
}

impl HilLib {
    /// Probe the candidates in order; the error names every one and why it failed.
    pub fn load(explicit: Option<&str>) -> Result<Self, String> {
        let mut tried = Vec::new();
        for p in candidates(explicit) {
            // SAFETY: loading a shared library runs its initialisers; these are the HIL SDK (or
            // our emulator), which is what the user asked for.
            match unsafe { Library::new(&p) } {
                Ok(lib) => {
                    let fns =
                        unsafe { Fns::load(&lib) }.map_err(|e| format!("{}: {e}", p.display()))?;
                    // msg_get_error_messageA may live in libhil or in libquanser_common.
                    let mut msg: Option<MsgFn> =
                        unsafe { lib.get::<MsgFn>(b"msg_get_error_messageA\0") }
                            .ok()
                            .map(|s| *s);
                    let mut common = None;
                    if msg.is_none() {
                        let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
                        let cands: Vec<PathBuf> = dir
                            .map(|d| d.join("libquanser_common.so"))
                            .into_iter()
                            .chain(std::iter::once(PathBuf::from("libquanser_common.so")))
                            .collect();
                        for c in cands {
                            if let Ok(l) = unsafe { Library::new(&c) } {
                                msg = unsafe { l.get::<MsgFn>(b"msg_get_error_messageA\0") }
                                    .ok()
                                    .map(|s| *s);
                                if msg.is_some() {
                                    common = Some(l);
                                    break;
                                }
                            }
                        }
                    }
                    return Ok(Self {
                        fns,
                        msg,
                        path: p,
                        _common: common,
                        _lib: lib,
                    });
                }
                Err(e) => tried.push(format!("{} ({e})", p.display())),
            }
        }
        Err(format!(
            "Quanser HIL library not found; looked for: {}. Install the Quanser SDK (see the README, \
             'Running on a real QUBE') or set {LIB_ENV} to libhil.so",
            tried.join("; ")
        ))
    }

    /// Where the library was loaded from.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// The library's text for an error code (falls back to the code when there is no text).
    pub fn error_text(&self, code: TError) -> String {
        if let Some(f) = self.msg {
            let mut buf = [0 as c_char; 512];
            // SAFETY: the buffer and its length are valid; NULL locale = default.
            let r = unsafe { f(std::ptr::null(), code, buf.as_mut_ptr(), buf.len()) };
            if r >= 0 {
                buf[buf.len() - 1] = 0;
                let s = unsafe { CStr::from_ptr(buf.as_ptr()) }
                    .to_string_lossy()
                    .trim()
                    .to_string();
                if !s.is_empty() {
                    return format!("{s} (HIL error {code})");
                }
            }
        }
        format!("HIL error {code}")
    }
}
