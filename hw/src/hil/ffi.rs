//! The C ABI of Quanser's HIL API (`hil.h`), loaded at run time with `libloading`.
//!
//! Types (`QUBE_HARDWARE.md` 1.1.4): `t_card`/`t_task` are opaque pointers, `t_error` is a C
//! `int` (negative = error), `t_boolean` is one byte (`char`, signed on x86 and unsigned on
//! ARM, so we use `u8` with 0/1), `t_clock` / `t_buffer_overflow_mode` / `t_digital_state` are
//! C enums (`int`). Nothing here links against the SDK: qube builds and tests without it, and
//! when the library is missing the error lists every place that was tried.

use libloading::Library;
use std::ffi::{c_char, c_int, c_void};
use std::path::PathBuf;

/// `t_card`: an open board's handle.
pub type TCard = *mut c_void;
/// `t_task`: a task's handle.
pub type TTask = *mut c_void;
/// `t_error`: 0 or positive on success, a negative `QERR_*` code on failure.
pub type TError = c_int;
/// `t_boolean`: 0 false, anything else true.
pub type TBoolean = u8;
/// `t_clock`: a hardware or system clock index.
pub type TClock = c_int;
/// `t_buffer_overflow_mode`: see [`buffer_mode`].
pub type TBufferOverflowMode = c_int;
/// `t_digital_state`: see [`digital_state`].
pub type TDigitalState = c_int;

/// `HARDWARE_CLOCK_0` (`hil.h`, `t_clock`).
pub const HARDWARE_CLOCK_0: TClock = 0;

/// `t_buffer_overflow_mode` (`hil.h`): what a task does when its buffer is full.
pub mod buffer_mode {
    use super::TBufferOverflowMode;
    /// `BUFFER_MODE_ERROR_ON_OVERFLOW` (the default): the next read fails with
    /// `QERR_BUFFER_OVERFLOW` and the task must be stopped.
    pub const ERROR_ON_OVERFLOW: TBufferOverflowMode = 0;
    /// `BUFFER_MODE_OVERWRITE_ON_OVERFLOW`: old samples are discarded to make room; the
    /// reader gets the more recent samples. Quanser's QUBE library uses it for hardware.
    pub const OVERWRITE_ON_OVERFLOW: TBufferOverflowMode = 1;
    /// `BUFFER_MODE_DISCARD_ON_OVERFLOW`: new samples are discarded when the buffer is full.
    pub const DISCARD_ON_OVERFLOW: TBufferOverflowMode = 2;
    /// `BUFFER_MODE_WAIT_ON_OVERFLOW`: "not supported by hardware cards, only for use by
    /// simulated cards".
    pub const WAIT_ON_OVERFLOW: TBufferOverflowMode = 3;
    /// `BUFFER_MODE_SYNCHRONIZE`: "complete buffer synchronization (not supported by hardware
    /// cards, only for use by simulated cards)". Quanser's QUBE library uses it for the
    /// virtual QUBE of Quanser Interactive Labs.
    pub const SYNCHRONIZE: TBufferOverflowMode = 4;
}

/// `t_digital_state` (`hil.h`): the states a digital output can be given on watchdog expiry.
pub mod digital_state {
    use super::TDigitalState;
    /// Driven low.
    pub const LOW: TDigitalState = 0;
    /// Driven high.
    pub const HIGH: TDigitalState = 1;
    /// High impedance.
    pub const TRISTATE: TDigitalState = 2;
    /// Left as it is.
    pub const NO_CHANGE: TDigitalState = 3;
}

/// `num_samples` for an infinite task (`HIL.INFINITE` in Quanser's Python API, `(t_uint32) -1`).
pub const INFINITE: u32 = u32::MAX;

/// The Quanser error codes qube acts on or that the emulated library returns. The enum
/// `tag_error` of Quanser's `quanser_errors.h` numbers its entries from 0 and the functions
/// return them negated; each value here was counted in Quanser's own header (the copy shipped in
/// `quanser/Quanser_Academic_Resources`, `5_research/sdcs/qcar/.../C++libraries/quanser_errors.h`)
/// and agrees with the Clang-generated `src/QuanserBindings.jl` of `JuliaComputing/QuanserInterface.jl`
/// (made from the HIL SDK's `/opt/quanser/hil_sdk/include`). `hw/README.md` lists them with
/// Quanser's messages.
pub mod qerr {
    use super::TError;

    macro_rules! codes {
        ($( $name:ident = $v:literal ; )*) => {
            $( #[doc = concat!("`QERR_", stringify!($name), "`")] pub const $name: TError = -$v; )*
            /// The `QERR_` name of a code, when it is one of the codes above.
            pub fn name(code: TError) -> Option<&'static str> {
                match code {
                    $( $name => Some(concat!("QERR_", stringify!($name))), )*
                    _ => None,
                }
            }
            /// Every code above, in header order.
            pub const ALL: &[TError] = &[$( $name ),*];
        };
    }

    codes! {
        OUT_OF_MEMORY = 1;
        OUT_OF_RANGE = 3;
        INVALID_ARGUMENT = 4;
        NOT_SUPPORTED = 6;
        DEADLOCK = 7;
        TIMED_OUT = 14;
        STRING_TOO_SMALL = 17;
        INVALID_URI_OPTION_VALUE = 22;
        CONNECTION_SHUTDOWN = 44;
        INVALID_CARD_HANDLE = 88;
        CARD_ARGUMENT_IS_NULL = 92;
        CARD_TYPE_ARGUMENT_IS_NULL = 93;
        FUNCTION_NOT_SUPPORTED = 94;
        MISSING_ANALOG_INPUTS = 95;
        MISSING_ANALOG_OUTPUTS = 96;
        MISSING_ENCODER_INPUTS = 97;
        MISSING_DIGITAL_INPUTS = 99;
        MISSING_DIGITAL_OUTPUTS = 100;
        MISSING_OTHER_INPUTS = 101;
        MISSING_OTHER_OUTPUTS = 102;
        TASK_ARGUMENT_IS_NULL = 104;
        INVALID_TASK_HANDLE = 105;
        BOARD_NOT_FOUND = 108;
        UNABLE_TO_LOCK_DEVICE = 110;
        BUFFER_OVERFLOW = 111;
        INVALID_ANALOG_INPUT_CHANNEL = 121;
        INVALID_ENCODER_INPUT_CHANNEL = 124;
        INVALID_DIGITAL_INPUT_CHANNEL = 127;
        INVALID_OTHER_INPUT_CHANNEL = 130;
        INVALID_ANALOG_OUTPUT_CHANNEL = 133;
        INVALID_PWM_OUTPUT_CHANNEL = 136;
        INVALID_DIGITAL_OUTPUT_CHANNEL = 139;
        INVALID_OTHER_OUTPUT_CHANNEL = 142;
        CLOCK_NOT_SUPPORTED = 144;
        HARDWARE_CLOCK_IN_USE = 145;
        CLOCK_FREQUENCY_NOT_POSITIVE = 149;
        CLOCK_FREQUENCY_TOO_HIGH = 150;
        MISSING_ANALOG_INPUT_BUFFER = 160;
        MISSING_ENCODER_INPUT_BUFFER = 161;
        MISSING_DIGITAL_INPUT_BUFFER = 162;
        MISSING_OTHER_INPUT_BUFFER = 163;
        MISSING_ANALOG_OUTPUT_BUFFER = 164;
        MISSING_DIGITAL_OUTPUT_BUFFER = 166;
        MISSING_OTHER_OUTPUT_BUFFER = 167;
        ERROR_MESSAGE_NOT_FOUND = 172;
        UNRECOGNIZED_BOARD_TYPE = 179;
        INVALID_NUMBER_OF_SAMPLES_IN_BUFFER = 320;
        CARD_IDENTIFIER_ARGUMENT_IS_NULL = 399;
        INVALID_BOARD_IDENTIFIER = 401;
        HIL_SET_CARD_SPECIFIC_OPTIONS_NOT_SUPPORTED = 462;
        CARD_SPECIFIC_OPTION_NOT_RECOGNIZED = 573;
        CARD_SPECIFIC_OPTION_VALUE_NOT_RECOGNIZED = 574;
        HIL_WATCHDOG_SET_ANALOG_EXPIRATION_STATE_NOT_SUPPORTED = 591;
        HIL_WATCHDOG_SET_DIGITAL_EXPIRATION_STATE_NOT_SUPPORTED = 592;
        HIL_WATCHDOG_START = 595;
        HIL_WATCHDOG_STOP = 596;
        HIL_WATCHDOG_RELOAD = 597;
        HIL_WATCHDOG_CLEAR = 599;
        ANALOG_EXPIRATION_STATE_NOT_ZERO = 601;
        DIGITAL_EXPIRATION_STATE_NOT_TRISTATE = 602;
        DIGITAL_EXPIRATION_STATE_TRISTATE_INVALID = 797;
        DIGITAL_EXPIRATION_STATE_NOT_ZERO = 1051;
        BOARD_ALREADY_OPEN = 1073;
        INVALID_BUFFER_MODE = 1080;
        DEVICE_DISCONNECTED = 1160;
    }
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
            unsafe fn load(lib: &Library) -> Result<Self, (&'static str, libloading::Error)> {
                Ok(Self { $( $field: *lib.get::<unsafe extern "C" fn($($arg),*) -> $ret>(concat!($name, "\0").as_bytes())
                    .map_err(|e| ($name, e))?, )* })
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
    set_card_specific_options: "hil_set_card_specific_options" => fn(TCard, *const c_char, usize) -> TError;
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

/// The HIL library could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum HilLibError {
    /// A library was found but lacks an entry point.
    #[error("{}: symbol `{symbol}` missing: {source}", path.display())]
    MissingSymbol {
        /// The library file.
        path: PathBuf,
        /// The entry point.
        symbol: &'static str,
        /// The loader's error.
        #[source]
        source: libloading::Error,
    },
    /// No candidate loaded; each with why.
    #[error(
        "Quanser HIL library not found; looked for: {}. Install the Quanser SDK (see the README, \
         'Running on a real QUBE') or set {LIB_ENV} to libhil.so",
        tried.join("; ")
    )]
    NotFound {
        /// Each candidate and the loader's error (`/usr/lib/libhil.so (cannot open ...)`).
        tried: Vec<String>,
    },
}

/// A loaded HIL library.
pub struct HilLib {
    /// The entry points.
    pub fns: Fns,
    msg: Option<MsgFn>,
    path: PathBuf,
    _common: Option<Library>,
    _lib: Library,
}

impl HilLib {
    /// Probe the candidates in order; the error names every one and why it failed.
    pub fn load(explicit: Option<&str>) -> Result<Self, HilLibError> {
        let mut tried = Vec::new();
        for p in candidates(explicit) {
            // SAFETY: loading a shared library runs its initialisers; these are the HIL SDK (or
            // our emulator), which is what the user asked for.
            match unsafe { Library::new(&p) } {
                Ok(lib) => {
                    let fns = unsafe { Fns::load(&lib) }.map_err(|(symbol, source)| {
                        HilLibError::MissingSymbol {
                            path: p.clone(),
                            symbol,
                            source,
                        }
                    })?;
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
        Err(HilLibError::NotFound { tried })
    }

    /// Where the library was loaded from.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// The library's text for an error code, with the code and its `QERR_` name:
    /// `"<message> (HIL error -1073 QERR_BOARD_ALREADY_OPEN)"`; without a message, the code and
    /// name alone.
    pub fn error_text(&self, code: TError) -> String {
        let tag = match qerr::name(code) {
            Some(n) => format!("HIL error {code} {n}"),
            None => format!("HIL error {code}"),
        };
        match self.message(code) {
            Some(m) => format!("{m} ({tag})"),
            None => tag,
        }
    }

    /// `msg_get_error_messageA` as `quanser_messages.h` documents it: with a NULL buffer it
    /// returns the message's length (truncated to `length`); with a buffer, the number of
    /// characters copied; a negative value means there is no message for the code. Not for the
    /// tick (it allocates): error paths only.
    fn message(&self, code: TError) -> Option<String> {
        const MAX_LEN: usize = 4096;
        let f = self.msg?;
        // SAFETY: a NULL buffer asks for the length only.
        let n = unsafe { f(std::ptr::null(), code, std::ptr::null_mut(), MAX_LEN) };
        if n <= 0 {
            return None;
        }
        let mut buf = vec![0 as c_char; (n as usize).min(MAX_LEN) + 1];
        // SAFETY: the buffer and its length are valid; NULL locale = the current one.
        let r = unsafe { f(std::ptr::null(), code, buf.as_mut_ptr(), buf.len()) };
        if r <= 0 {
            return None;
        }
        let bytes: Vec<u8> = buf[..(r as usize).min(buf.len())]
            .iter()
            .map(|&c| c as u8)
            .take_while(|&c| c != 0)
            .collect();
        let s = String::from_utf8_lossy(&bytes).trim().to_string();
        (!s.is_empty()).then_some(s)
    }
}
