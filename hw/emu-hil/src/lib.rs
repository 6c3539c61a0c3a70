//! An emulated Quanser HIL library: a `cdylib` exporting the `hil_*` C symbols that
//! `qube-hw`'s HIL backend uses, with the semantics Quanser's `hil.h` and `quanser_messages.h`
//! document and Quanser's own error codes (`qube_hw::hil::ffi::qerr`, each checked against
//! `quanser_errors.h`), backed by `qube_hw::emu::EmuPlant` in the device's raw conventions (raw
//! counts, `V_raw = -V_model`, +-15 V, stall detected when stalled with more than 5 V, stall
//! error after 3 s, injectable amplifier fault).
//!
//! The backend loads it through exactly the same path as the real `libhil.so`: point
//! `QUANSER_HIL_LIB` (or `[device.hil] library`) at `target/<profile>/libqube_emu_hil.so`
//! (`cargo build -p qube-emu-hil` builds it; `qube_hw::emu_hil::ensure_built` does that for
//! tests).
//!
//! **Boards**: `qube_servo2_usb` and `qube_servo3_usb` (anything else: -179
//! `QERR_UNRECOGNIZED_BOARD_TYPE`). Each identifier is its own board. An identifier of the form
//! `<id>@tcpip://...` is a *virtual* QUBE (Quanser Interactive Labs): its reader task accepts
//! the simulated-card buffer modes WAIT (3) and SYNCHRONIZE (4), which a hardware card refuses
//! (-6 `QERR_NOT_SUPPORTED`; `hil.h`: "not supported by hardware cards").
//!
//! **Options** ride on the identifier as a query string, after the URI's own options when there
//! is one (`"0?clock=fast&amp_fault_at=1.5"`, `"0@tcpip://localhost:18921?nagle='off'&clock=fast"`;
//! `&` or `,` separate them), so parallel tests do not race on environment variables; the
//! environment variables `QUBE_EMU_HIL_CLOCK` (`fast` | `realtime`, default realtime) and
//! `QUBE_EMU_HIL_AMP_FAULT` (seconds of simulated time) set the defaults. An unknown option is
//! -401 `QERR_INVALID_BOARD_IDENTIFIER`, a bad value -22 `QERR_INVALID_URI_OPTION_VALUE`.
//! - `clock=fast|realtime`: `fast` advances the plant by one period per sample read without
//!   sleeping (simulated time: nothing ever queues); `realtime` produces sample k at
//!   `start + k / rate` on the wall clock, so a reader that stalls finds samples queued.
//! - `amp_fault_at=<s>`: assert the amplifier-fault input from that simulated time on.
//! - `read_fail_at=<n>`: `hil_task_read` fails from the n-th sample on with -1160
//!   `QERR_DEVICE_DISCONNECTED` (a lost USB link).
//! - `end_stop_deg=<deg>`: mechanical end stops (default 137 deg), e.g. small to stall the motor.
//! - `watchdog=0`: no watchdog (each `hil_watchdog_*` returns its own "function not supported
//!   by this particular card" code, -591 .. -599); `watchdog=tristate`: the board accepts only
//!   tri-state as the digital expiration state and answers -602
//!   `QERR_DIGITAL_EXPIRATION_STATE_NOT_TRISTATE` otherwise.
//! - `stall_at=<s>`, `stall_ms=<ms>`: the first `hil_write_analog` at or after that simulated
//!   time takes `stall_ms` of wall-clock time (a stalled loop; the reader task runs on).
//!
//! **Buffer overflow modes** (`hil_task_set_buffer_overflow_mode`): ERROR (0, the default: a
//! full buffer makes every later read fail with -111 `QERR_BUFFER_OVERFLOW`), OVERWRITE (1:
//! the oldest samples are lost and counted by `hil_task_get_buffer_overflows`), and for a virtual
//! board WAIT (3) and SYNCHRONIZE (4): the simulated plant waits for the reader, so a read
//! blocks until its sample is produced, nothing is overwritten and nothing queues after a
//! stall. DISCARD (2) is not emulated (-6); any other value is -1080 `QERR_INVALID_BUFFER_MODE`.
//!
//! **Card-specific options** (`hil_set_card_specific_options`): the QUBE-Servo 3 takes the
//! options of Quanser's Python library (`deadband_compensation`, `pwm_en`, `enc0_velocity`,
//! `enc1_velocity`, `min_diode_compensation`, `max_diode_compensation`; unknown: -573, bad
//! value: -574); with `pwm_en=1` analog output 0 is not available (-133, as the QS3 manual says
//! that the PWM output then replaces it). The QUBE-Servo 2 takes none (-573 for any option).
//!
//! **Watchdog**: expiration states AO0 = 0 V (any other voltage: -601) and DO0 = low or
//! tri-state (high: -1051; `watchdog=tristate` boards: low is -602). On expiry AO0 goes to 0 V
//! and DO0 to its state, each only if it was configured (`hil.h`). Tri-state leaves the enable
//! line floating; the emulator treats the amplifier as disabled, which the QUBE's behaviour is
//! not documented to guarantee. Writes are ignored until `hil_watchdog_clear` (Quanser
//! documents that access is blocked, not which code a write returns).
//!
//! **One open only, across processes.** Each open board holds a lock file
//! `$QUBE_EMU_HIL_LOCK_DIR` (default the temp dir) `/qube-emu-hil-<board>-<id>.lock` holding
//! the owner's PID, the amplifier enable and the last commanded AO0. A second open while the
//! owner's PID is alive fails with -1073 `QERR_BOARD_ALREADY_OPEN` (also inside one process).
//! When the owner died without closing (killed mid-run), the lock is stale: the next open
//! succeeds, records what the dead session last commanded ([`EmuStats::stale_ao0`]), and the
//! emulator records the new session's first AO0 write ([`EmuStats::first_ao0`]), which the HIL
//! backend's open sequence makes 0 V before anything is enabled. A lock file that cannot be
//! written is -110 `QERR_UNABLE_TO_LOCK_DEVICE`.
//!
//! **Messages**: `msg_get_error_messageA` behaves as `quanser_messages.h` says: with a buffer
//! it returns the number of characters copied (truncated to fit, NUL-terminated), with a NULL
//! buffer the message's length (truncated to `length`), and for a code it has no message for
//! -172 `QERR_ERROR_MESSAGE_NOT_FOUND`. The messages are short paraphrases of Quanser's.

#![warn(missing_docs)]
#![allow(clippy::missing_safety_doc)]

use qube_hw::emu::{EmuPlant, EmuPlantConfig};
pub use qube_hw::emu_hil::EmuStats;
use qube_hw::hil::ffi::qerr::*;
use qube_hw::hil::ffi::{buffer_mode, digital_state};
use std::collections::HashMap;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Quanser's `t_error`: 0 or positive on success, a negative `QERR_*` code on failure.
pub type TError = c_int;

/// The message for a code this library returns (paraphrasing `quanser_errors.h`).
fn message(code: TError) -> Option<&'static str> {
    Some(match code {
        INVALID_ARGUMENT => "An argument is invalid.",
        NOT_SUPPORTED => "The option or operation is not supported here.",
        STRING_TOO_SMALL => "The string buffer is too small for the result.",
        INVALID_URI_OPTION_VALUE => "A URI option has an invalid value.",
        INVALID_CARD_HANDLE => "The t_card handle is not a valid card.",
        CARD_ARGUMENT_IS_NULL => "The card argument to hil_open is NULL.",
        CARD_TYPE_ARGUMENT_IS_NULL => "The card type argument to hil_open is NULL.",
        MISSING_ANALOG_INPUTS => "Analog input channels are missing although their number is nonzero.",
        MISSING_ANALOG_OUTPUTS => "Analog output channels are missing although their number is nonzero.",
        MISSING_ENCODER_INPUTS => "Encoder input channels are missing although their number is nonzero.",
        MISSING_DIGITAL_INPUTS => "Digital input channels are missing although their number is nonzero.",
        MISSING_DIGITAL_OUTPUTS => "Digital output channels are missing although their number is nonzero.",
        MISSING_OTHER_INPUTS => "Other input channels are missing although their number is nonzero.",
        MISSING_OTHER_OUTPUTS => "Other output channels are missing although their number is nonzero.",
        TASK_ARGUMENT_IS_NULL => "The task argument is NULL.",
        INVALID_TASK_HANDLE => "The task handle is invalid.",
        UNABLE_TO_LOCK_DEVICE => "Exclusive access to the device could not be obtained.",
        BUFFER_OVERFLOW => "The task buffer overflowed: samples were not read fast enough.",
        INVALID_ANALOG_INPUT_CHANNEL => "An analog input channel number is not valid.",
        INVALID_ENCODER_INPUT_CHANNEL => "An encoder input channel number is not valid.",
        INVALID_DIGITAL_INPUT_CHANNEL => "A digital input channel number is not valid.",
        INVALID_OTHER_INPUT_CHANNEL => "An other input channel number is not valid.",
        INVALID_ANALOG_OUTPUT_CHANNEL => "An analog output channel number is not valid.",
        INVALID_PWM_OUTPUT_CHANNEL => "A PWM output channel number is not valid.",
        INVALID_DIGITAL_OUTPUT_CHANNEL => "A digital output channel number is not valid.",
        INVALID_OTHER_OUTPUT_CHANNEL => "An other output channel number is not valid.",
        CLOCK_NOT_SUPPORTED => "The clock is not supported by this board.",
        CLOCK_FREQUENCY_NOT_POSITIVE => "The clock frequency is zero or negative.",
        CLOCK_FREQUENCY_TOO_HIGH => "The clock frequency is too high for this clock.",
        MISSING_ANALOG_INPUT_BUFFER => "No buffer was given for the analog inputs.",
        MISSING_ENCODER_INPUT_BUFFER => "No buffer was given for the encoder inputs.",
        MISSING_DIGITAL_INPUT_BUFFER => "No buffer was given for the digital inputs.",
        MISSING_OTHER_INPUT_BUFFER => "No buffer was given for the other inputs.",
        MISSING_ANALOG_OUTPUT_BUFFER => "No values were given for the analog outputs.",
        MISSING_DIGITAL_OUTPUT_BUFFER => "No values were given for the digital outputs.",
        MISSING_OTHER_OUTPUT_BUFFER => "No values were given for the other outputs.",
        UNRECOGNIZED_BOARD_TYPE => "The board type is not recognized.",
        INVALID_NUMBER_OF_SAMPLES_IN_BUFFER => "The task buffer must hold more than zero samples.",
        CARD_IDENTIFIER_ARGUMENT_IS_NULL => "The card identifier argument is NULL.",
        INVALID_BOARD_IDENTIFIER => "The board identifier is not valid.",
        CARD_SPECIFIC_OPTION_NOT_RECOGNIZED => "A card-specific option is not recognized.",
        CARD_SPECIFIC_OPTION_VALUE_NOT_RECOGNIZED => "The value of a card-specific option is not recognized.",
        HIL_WATCHDOG_SET_ANALOG_EXPIRATION_STATE_NOT_SUPPORTED => "This card does not support hil_watchdog_set_analog_expiration_state.",
        HIL_WATCHDOG_SET_DIGITAL_EXPIRATION_STATE_NOT_SUPPORTED => "This card does not support hil_watchdog_set_digital_expiration_state.",
        HIL_WATCHDOG_START => "This card does not support hil_watchdog_start.",
        HIL_WATCHDOG_STOP => "This card does not support hil_watchdog_stop.",
        HIL_WATCHDOG_RELOAD => "This card does not support hil_watchdog_reload.",
        HIL_WATCHDOG_CLEAR => "This card does not support hil_watchdog_clear.",
        ANALOG_EXPIRATION_STATE_NOT_ZERO => "This board can only reset the analog outputs to zero on watchdog expiry.",
        DIGITAL_EXPIRATION_STATE_NOT_TRISTATE => "This board can only tri-state the digital outputs on watchdog expiry.",
        DIGITAL_EXPIRATION_STATE_NOT_ZERO => "This board can only reset the digital outputs to zero on watchdog expiry.",
        BOARD_ALREADY_OPEN => "The board is already open in another process; it allows one at a time.",
        INVALID_BUFFER_MODE => "The buffer mode is invalid.",
        DEVICE_DISCONNECTED => "The device was disconnected (outside intervention, firmware error or insufficient power).",
        _ => return None,
    })
}

/// The channel kinds, each with Quanser's codes for missing channels and a missing buffer.
#[derive(Clone, Copy)]
enum Kind {
    AnalogIn,
    EncoderIn,
    DigitalIn,
    OtherIn,
    AnalogOut,
    DigitalOut,
    OtherOut,
}

impl Kind {
    fn missing_channels(self) -> TError {
        match self {
            Kind::AnalogIn => MISSING_ANALOG_INPUTS,
            Kind::EncoderIn => MISSING_ENCODER_INPUTS,
            Kind::DigitalIn => MISSING_DIGITAL_INPUTS,
            Kind::OtherIn => MISSING_OTHER_INPUTS,
            Kind::AnalogOut => MISSING_ANALOG_OUTPUTS,
            Kind::DigitalOut => MISSING_DIGITAL_OUTPUTS,
            Kind::OtherOut => MISSING_OTHER_OUTPUTS,
        }
    }
    fn missing_buffer(self) -> TError {
        match self {
            Kind::AnalogIn => MISSING_ANALOG_INPUT_BUFFER,
            Kind::EncoderIn => MISSING_ENCODER_INPUT_BUFFER,
            Kind::DigitalIn => MISSING_DIGITAL_INPUT_BUFFER,
            Kind::OtherIn => MISSING_OTHER_INPUT_BUFFER,
            Kind::AnalogOut => MISSING_ANALOG_OUTPUT_BUFFER,
            Kind::DigitalOut => MISSING_DIGITAL_OUTPUT_BUFFER,
            Kind::OtherOut => MISSING_OTHER_OUTPUT_BUFFER,
        }
    }
}

/// What the board answers to the watchdog functions.
#[derive(Debug, Clone, Copy, PartialEq)]
enum WatchdogKind {
    None,
    /// Accepts DO0 = low or tri-state.
    Normal,
    /// Accepts only tri-state (-602 otherwise).
    TristateOnly,
}

#[derive(Debug, Clone, Copy)]
struct Options {
    fast: bool,
    amp_fault_at: Option<f64>,
    read_fail_at: Option<u64>,
    end_stop_deg: Option<f64>,
    watchdog: WatchdogKind,
    stall_at: Option<f64>,
    stall_ms: f64,
}

/// Split an identifier into the board's name (lock key), whether it is virtual, and the
/// emulator's options. The URI's own options (`nagle`) are accepted and ignored.
fn parse_identifier(ident: &str) -> Result<(String, bool, Options), TError> {
    let mut o = Options {
        fast: std::env::var("QUBE_EMU_HIL_CLOCK")
            .map(|v| v.eq_ignore_ascii_case("fast"))
            .unwrap_or(false),
        amp_fault_at: std::env::var("QUBE_EMU_HIL_AMP_FAULT")
            .ok()
            .and_then(|v| v.parse().ok()),
        read_fail_at: None,
        end_stop_deg: Some(137.0),
        watchdog: WatchdogKind::Normal,
        stall_at: None,
        stall_ms: 0.0,
    };
    let is_virtual = ident.contains("@tcpip://");
    let (name, query) = match ident.split_once('?') {
        Some((n, q)) => (n.to_string(), q),
        None => (ident.to_string(), ""),
    };
    if name.is_empty() {
        return Err(INVALID_BOARD_IDENTIFIER);
    }
    for kv in query.split(['&', ',']).filter(|s| !s.is_empty()) {
        let (k, v) = kv.split_once('=').ok_or(INVALID_BOARD_IDENTIFIER)?;
        let num = || {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or(INVALID_URI_OPTION_VALUE)
        };
        match k {
            "nagle" if is_virtual => {}
            "clock" => {
                o.fast = match v {
                    "fast" => true,
                    "realtime" => false,
                    _ => return Err(INVALID_URI_OPTION_VALUE),
                }
            }
            "amp_fault_at" => o.amp_fault_at = Some(num()?),
            "read_fail_at" => {
                o.read_fail_at = Some(v.parse().map_err(|_| INVALID_URI_OPTION_VALUE)?)
            }
            "end_stop_deg" => o.end_stop_deg = Some(num()?),
            "watchdog" => {
                o.watchdog = match v {
                    "0" => WatchdogKind::None,
                    "1" => WatchdogKind::Normal,
                    "tristate" => WatchdogKind::TristateOnly,
                    _ => return Err(INVALID_URI_OPTION_VALUE),
                }
            }
            "stall_at" => o.stall_at = Some(num()?),
            "stall_ms" => o.stall_ms = num()?.max(0.0),
            _ => return Err(INVALID_BOARD_IDENTIFIER),
        }
    }
    Ok((name, is_virtual, o))
}

struct Task {
    ai: Vec<u32>,
    enc: Vec<u32>,
    di: Vec<u32>,
    oth: Vec<u32>,
    buffer: u32,
    mode: c_int,
    running: bool,
    rate: f64,
    start: Instant,
    /// Wall-clock time the simulated plant waited for the reader (SYNCHRONIZE / WAIT).
    paused: Duration,
    consumed: u64,
    overflows: i32,
    /// ERROR mode: the buffer overflowed; every later read fails.
    overflowed: bool,
}

struct Watchdog {
    running: bool,
    timeout: f64,
    deadline: f64,
    expired: bool,
    analog_set: bool,
    digital: Option<c_int>,
}

struct Card {
    board: String,
    is_virtual: bool,
    plant: EmuPlant,
    opts: Options,
    ao0: f64,
    do0: bool,
    led: [f64; 3],
    pwm_en: bool,
    options: String,
    stalled: bool,
    lock: PathBuf,
    lock_t: f64,
    lock_ao0: f64,
    stats: EmuStats,
    task: Option<Task>,
    wd: Watchdog,
    t_open: Instant,
}

#[derive(Default)]
struct Registry {
    cards: HashMap<usize, Card>,
    next: usize,
}

static REG: Mutex<Option<Registry>> = Mutex::new(None);

fn reg() -> MutexGuard<'static, Option<Registry>> {
    REG.lock().unwrap_or_else(|p| p.into_inner())
}

const TASK_BIT: usize = 1 << 30;

fn lock_dir() -> PathBuf {
    std::env::var_os("QUBE_EMU_HIL_LOCK_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
}

/// The lock file of a board (exported logic, so tests can look at it).
pub fn lock_path(board: &str, ident: &str) -> PathBuf {
    let clean: String = ident
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    lock_dir().join(format!("qube-emu-hil-{board}-{clean}.lock"))
}

fn pid_alive(pid: i32) -> bool {
    if pid <= 0 {
        return false;
    }
    // SAFETY: signal 0 only checks for existence/permission.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

struct LockInfo {
    pid: i32,
    enabled: bool,
    ao0: f64,
}

fn read_lock(p: &PathBuf) -> Option<LockInfo> {
    let s = std::fs::read_to_string(p).ok()?;
    let mut li = LockInfo {
        pid: 0,
        enabled: false,
        ao0: f64::NAN,
    };
    for line in s.lines() {
        if let Some((k, v)) = line.split_once('=') {
            match k {
                "pid" => li.pid = v.trim().parse().unwrap_or(0),
                "enabled" => li.enabled = v.trim() == "1",
                "ao0" => li.ao0 = v.trim().parse().unwrap_or(f64::NAN),
                _ => {}
            }
        }
    }
    Some(li)
}

impl Card {
    fn write_lock(&mut self) {
        let s = format!(
            "pid={}\nenabled={}\nao0={:.4}\n",
            std::process::id(),
            self.do0 as u8,
            self.ao0
        );
        let _ = std::fs::write(&self.lock, s);
        self.lock_t = self.plant.time();
        self.lock_ao0 = self.ao0;
    }

    fn set_ao0(&mut self, v: f64) {
        let v = if v.is_finite() {
            v.clamp(-15.0, 15.0)
        } else {
            0.0
        };
        if self.stats.first_ao0.is_nan() {
            self.stats.first_ao0 = v;
            self.stats.first_ao0_before_enable = (!self.do0) as u8;
        }
        self.stats.ao_writes += 1;
        self.ao0 = v;
        self.plant.set_voltage(v);
        // The lock file carries the last command for the kill-mid-run check; rewrite it when
        // the command moved by more than 0.25 V from what it records, at most every 20 ms of
        // plant time (and at once when it returns to 0 V).
        let moved = (v - self.lock_ao0).abs() > 0.25 || (v == 0.0 && self.lock_ao0 != 0.0);
        if moved && (self.plant.time() - self.lock_t >= 0.02 || v == 0.0) {
            self.write_lock();
        }
    }

    fn set_do0(&mut self, on: bool) {
        if on != self.do0 {
            self.do0 = on;
            self.plant.set_enable(on);
            self.write_lock();
        }
    }

    fn channel_value_other(&self, ch: u32) -> Option<f64> {
        let s = self.plant.sample();
        match ch {
            14000 => s.tach0_cps,
            14001 if self.board == "qube_servo3_usb" => {
                let c = self.plant.config();
                Some(self.plant.state()[3] / (c.sign.alpha_sign * c.sign.rad_per_count()))
            }
            11000..=11002 => Some(self.led[(ch - 11000) as usize]),
            _ => None,
        }
    }

    /// The watchdog's clock: simulated time with the fast clock, wall-clock time otherwise.
    fn wd_now(&self) -> f64 {
        if self.opts.fast {
            self.plant.time()
        } else {
            self.t_open.elapsed().as_secs_f64()
        }
    }

    /// Expire the watchdog if its deadline passed: the board applies the expiration states.
    fn check_watchdog(&mut self) {
        if self.wd.running && !self.wd.expired && self.wd_now() > self.wd.deadline {
            self.wd.expired = true;
            // hil.h: outputs without a configured expiration state are not reconfigured.
            if self.wd.analog_set {
                self.ao0 = 0.0;
                self.plant.set_voltage(0.0);
            }
            if self.wd.digital.is_some() {
                // Low and tri-state both leave the amplifier off here (see the module docs).
                self.do0 = false;
                self.plant.set_enable(false);
            }
            self.write_lock();
        }
    }

    /// After the plant moved: fault injection, watchdog expiry, statistics.
    fn after_advance(&mut self) {
        let t = self.plant.time();
        if let Some(ta) = self.opts.amp_fault_at {
            if t >= ta {
                self.plant.set_amp_fault(true);
            }
        }
        self.check_watchdog();
        self.stats.max_abs_applied_v = self
            .stats
            .max_abs_applied_v
            .max(self.plant.applied_voltage().abs());
    }

    /// Apply card-specific options (`hil_set_card_specific_options`).
    fn set_options(&mut self, text: &str) -> Result<(), TError> {
        let qs3 = self.board == "qube_servo3_usb";
        let mut pwm_en = self.pwm_en;
        for kv in text
            .split([';', ','])
            .map(str::trim)
            .filter(|s| !s.is_empty())
        {
            let (k, v) = kv
                .split_once('=')
                .ok_or(CARD_SPECIFIC_OPTION_NOT_RECOGNIZED)?;
            match k {
                "pwm_en" if qs3 => {
                    pwm_en = match v {
                        "0" => false,
                        "1" => true,
                        _ => return Err(CARD_SPECIFIC_OPTION_VALUE_NOT_RECOGNIZED),
                    }
                }
                "deadband_compensation"
                | "enc0_velocity"
                | "enc1_velocity"
                | "min_diode_compensation"
                | "max_diode_compensation"
                    if qs3 =>
                {
                    v.parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite() && *x >= 0.0)
                        .ok_or(CARD_SPECIFIC_OPTION_VALUE_NOT_RECOGNIZED)?;
                }
                _ => return Err(CARD_SPECIFIC_OPTION_NOT_RECOGNIZED),
            }
        }
        self.pwm_en = pwm_en;
        if !self.options.is_empty() {
            self.options.push('\n');
        }
        self.options.push_str(text);
        self.stats.options_calls += 1;
        Ok(())
    }
}

fn card_of(r: &mut Option<Registry>, h: *mut c_void) -> Result<&mut Card, TError> {
    let id = h as usize;
    r.as_mut()
        .and_then(|r| r.cards.get_mut(&id))
        .ok_or(INVALID_CARD_HANDLE)
}

fn code(r: Result<TError, TError>) -> TError {
    r.unwrap_or_else(|e| e)
}

/// A channel list: NULL with a nonzero count is Quanser's "missing channels" code.
unsafe fn channels<'a>(p: *const u32, n: u32, k: Kind) -> Result<&'a [u32], TError> {
    if n == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(k.missing_channels());
    }
    Ok(std::slice::from_raw_parts(p, n as usize))
}

/// The values for `n` output channels: NULL is Quanser's "missing buffer" code.
unsafe fn values<'a, T>(p: *const T, n: usize, k: Kind) -> Result<&'a [T], TError> {
    if n == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(k.missing_buffer());
    }
    Ok(std::slice::from_raw_parts(p, n))
}

/// The buffer for `n` input values: NULL is Quanser's "missing buffer" code.
unsafe fn buffer<'a, T>(p: *mut T, n: usize, k: Kind) -> Result<&'a mut [T], TError> {
    if n == 0 {
        return Ok(&mut []);
    }
    if p.is_null() {
        return Err(k.missing_buffer());
    }
    Ok(std::slice::from_raw_parts_mut(p, n))
}

/// The body every `hil_read_*` shares: the card, the channel list and the caller's buffer
/// checked (Quanser's codes for each), then `read` fills the buffer.
unsafe fn read_into<T>(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut T,
    kind: Kind,
    read: impl FnOnce(&mut Card, &[u32], &mut [T]) -> Result<(), TError>,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let ch = channels(ch, n, kind)?;
        let out = buffer(out, ch.len(), kind)?;
        read(c, ch, out)?;
        Ok(0)
    })())
}

/// The body every `hil_write_*` (and `hil_set_encoder_counts`) shares: the card, the channel
/// list and the caller's values checked, then `write` applies them.
unsafe fn write_from<T>(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const T,
    kind: Kind,
    write: impl FnOnce(&mut Card, &[u32], &[T]) -> Result<(), TError>,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let ch = channels(ch, n, kind)?;
        let v = values(v, ch.len(), kind)?;
        write(c, ch, v)?;
        Ok(0)
    })())
}

/// `hil_open(card_type, card_identifier, &card)`: open the emulated board (one open per
/// board and identifier across processes, see the crate docs); writes the handle to `card`.
#[no_mangle]
pub unsafe extern "C" fn hil_open(
    card_type: *const c_char,
    ident: *const c_char,
    card: *mut *mut c_void,
) -> TError {
    if card_type.is_null() {
        return CARD_TYPE_ARGUMENT_IS_NULL;
    }
    if ident.is_null() {
        return CARD_IDENTIFIER_ARGUMENT_IS_NULL;
    }
    if card.is_null() {
        return CARD_ARGUMENT_IS_NULL;
    }
    let board = CStr::from_ptr(card_type).to_string_lossy().into_owned();
    let ident = CStr::from_ptr(ident).to_string_lossy().into_owned();
    if board != "qube_servo2_usb" && board != "qube_servo3_usb" {
        return UNRECOGNIZED_BOARD_TYPE;
    }
    let (name, is_virtual, opts) = match parse_identifier(&ident) {
        Ok(x) => x,
        Err(e) => return e,
    };
    let mut g = reg();
    let r = g.get_or_insert_with(Registry::default);
    let lock = lock_path(&board, &name);
    if r.cards.values().any(|c| c.lock == lock) {
        return BOARD_ALREADY_OPEN;
    }
    let mut stats = EmuStats {
        stale_ao0: f64::NAN,
        first_ao0: f64::NAN,
        overflow_mode: -1,
        wd_digital_state: -1,
        ..Default::default()
    };
    if let Some(li) = read_lock(&lock) {
        if li.pid != std::process::id() as i32 && pid_alive(li.pid) {
            return BOARD_ALREADY_OPEN;
        }
        // Stale: the owner died without hil_close.
        stats.stale_pid = li.pid;
        stats.stale_ao0 = li.ao0;
        stats.stale_enabled = li.enabled as u8;
    }
    let cfg = EmuPlantConfig {
        end_stop_rad: opts.end_stop_deg.map(f64::to_radians),
        ..Default::default()
    };
    let mut c = Card {
        board,
        is_virtual,
        plant: EmuPlant::new(cfg),
        opts,
        ao0: 0.0,
        do0: false,
        led: [1.0, 0.0, 0.0],
        pwm_en: false,
        options: String::new(),
        stalled: false,
        lock,
        lock_t: f64::NEG_INFINITY,
        lock_ao0: 0.0,
        stats,
        task: None,
        wd: Watchdog {
            running: false,
            timeout: 0.0,
            deadline: 0.0,
            expired: false,
            analog_set: false,
            digital: None,
        },
        t_open: Instant::now(),
    };
    c.write_lock();
    if !c.lock.exists() {
        return UNABLE_TO_LOCK_DEVICE;
    }
    r.next += 1;
    let id = r.next;
    r.cards.insert(id, c);
    *card = id as *mut c_void;
    0
}

/// `hil_close(card)`: motor to 0 V, amplifier off, release the board's lock.
#[no_mangle]
pub unsafe extern "C" fn hil_close(card: *mut c_void) -> TError {
    let mut g = reg();
    let Some(r) = g.as_mut() else {
        return INVALID_CARD_HANDLE;
    };
    match r.cards.remove(&(card as usize)) {
        Some(mut c) => {
            c.ao0 = 0.0;
            c.do0 = false;
            let _ = std::fs::remove_file(&c.lock);
            0
        }
        None => INVALID_CARD_HANDLE,
    }
}

/// `hil_close_all()`: close every card this process opened.
#[no_mangle]
pub unsafe extern "C" fn hil_close_all() -> TError {
    let mut g = reg();
    if let Some(r) = g.as_mut() {
        for (_, c) in r.cards.drain() {
            let _ = std::fs::remove_file(&c.lock);
        }
    }
    0
}

/// `hil_is_valid(card)`: 1 if `card` is an open handle, else 0.
#[no_mangle]
pub unsafe extern "C" fn hil_is_valid(card: *mut c_void) -> u8 {
    card_of(&mut reg(), card).is_ok() as u8
}

/// `options_size` is the most characters used from `options` (`hil.h`); the string may end
/// earlier with a NUL.
#[no_mangle]
pub unsafe extern "C" fn hil_set_card_specific_options(
    card: *mut c_void,
    options: *const c_char,
    options_size: usize,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        if options.is_null() {
            return Err(INVALID_ARGUMENT);
        }
        let bytes = std::slice::from_raw_parts(options as *const u8, options_size.min(4096));
        let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
        let text = std::str::from_utf8(&bytes[..end]).map_err(|_| INVALID_ARGUMENT)?;
        c.set_options(text)?;
        Ok(0)
    })())
}

/// A stall injected by `stall_at` / `stall_ms`: decided under the lock, slept outside it.
fn take_stall(card: *mut c_void) -> Option<Duration> {
    let mut g = reg();
    let c = card_of(&mut g, card).ok()?;
    let at = c.opts.stall_at?;
    if c.stalled || c.plant.time() < at {
        return None;
    }
    c.stalled = true;
    c.stats.stalls += 1;
    Some(Duration::from_secs_f64(c.opts.stall_ms * 1e-3))
}

/// `hil_write_analog(card, channels, n, buffer)`: AO0 is the motor voltage [raw V].
#[no_mangle]
pub unsafe extern "C" fn hil_write_analog(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const f64,
) -> TError {
    if let Some(d) = take_stall(card) {
        std::thread::sleep(d);
    }
    write_from(card, ch, n, v, Kind::AnalogOut, |c, ch, v| {
        if ch.iter().any(|&k| k != 0 || c.pwm_en) {
            return Err(INVALID_ANALOG_OUTPUT_CHANNEL);
        }
        c.check_watchdog();
        if c.wd.expired {
            // Access is blocked until hil_watchdog_clear: the outputs keep their states.
            return Ok(());
        }
        for &x in v {
            c.set_ao0(x);
        }
        Ok(())
    })
}

/// `hil_write_digital(card, channels, n, buffer)`: DO0 is the amplifier enable.
#[no_mangle]
pub unsafe extern "C" fn hil_write_digital(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const u8,
) -> TError {
    write_from(card, ch, n, v, Kind::DigitalOut, |c, ch, v| {
        if ch.iter().any(|&k| k != 0) {
            return Err(INVALID_DIGITAL_OUTPUT_CHANNEL);
        }
        if c.wd.expired {
            return Ok(());
        }
        for &x in v {
            c.set_do0(x != 0);
        }
        Ok(())
    })
}

/// `hil_write_other(card, channels, n, buffer)`: the LED colour channels.
#[no_mangle]
pub unsafe extern "C" fn hil_write_other(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const f64,
) -> TError {
    write_from(card, ch, n, v, Kind::OtherOut, |c, ch, v| {
        if ch.iter().any(|&k| !(11000..=11002).contains(&k)) {
            return Err(INVALID_OTHER_OUTPUT_CHANNEL);
        }
        for (&k, &x) in ch.iter().zip(v) {
            c.led[(k - 11000) as usize] = x.clamp(0.0, 1.0);
        }
        Ok(())
    })
}

/// `hil_write(card, ...)`: analog, PWM, digital and other outputs in one call.
#[no_mangle]
pub unsafe extern "C" fn hil_write(
    card: *mut c_void,
    ao: *const u32,
    nao: u32,
    _pwm: *const u32,
    npwm: u32,
    dout: *const u32,
    ndo: u32,
    oth: *const u32,
    noth: u32,
    ao_buf: *const f64,
    _pwm_buf: *const f64,
    do_buf: *const u8,
    oth_buf: *const f64,
) -> TError {
    if npwm != 0 {
        return INVALID_PWM_OUTPUT_CHANNEL;
    }
    for r in [
        hil_write_analog(card, ao, nao, ao_buf),
        hil_write_digital(card, dout, ndo, do_buf),
        hil_write_other(card, oth, noth, oth_buf),
    ] {
        if r < 0 {
            return r;
        }
    }
    0
}

/// `hil_read_encoder(card, channels, n, buffer)`: encoder 0 (arm) and 1 (pendulum) \[counts\].
#[no_mangle]
pub unsafe extern "C" fn hil_read_encoder(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut i32,
) -> TError {
    read_into(card, ch, n, out, Kind::EncoderIn, |c, ch, out| {
        let s = c.plant.sample();
        for (o, &k) in out.iter_mut().zip(ch) {
            *o = match k {
                0 => s.enc0,
                1 => s.enc1,
                _ => return Err(INVALID_ENCODER_INPUT_CHANNEL),
            };
        }
        Ok(())
    })
}

/// `hil_read_digital(card, channels, n, buffer)`: the amplifier fault (0), stall detected (1)
/// and stall error (2) inputs.
#[no_mangle]
pub unsafe extern "C" fn hil_read_digital(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut u8,
) -> TError {
    read_into(card, ch, n, out, Kind::DigitalIn, |c, ch, out| {
        let s = c.plant.sample();
        for (o, &k) in out.iter_mut().zip(ch) {
            *o = match k {
                0 => s.amp_fault,
                1 => s.stall_detected,
                2 => s.stall_error,
                _ => return Err(INVALID_DIGITAL_INPUT_CHANNEL),
            } as u8;
        }
        Ok(())
    })
}

/// `hil_read_analog(card, channels, n, buffer)`: channel 0, the motor current \[A\].
#[no_mangle]
pub unsafe extern "C" fn hil_read_analog(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut f64,
) -> TError {
    read_into(card, ch, n, out, Kind::AnalogIn, |c, ch, out| {
        for (o, &k) in out.iter_mut().zip(ch) {
            if k != 0 {
                return Err(INVALID_ANALOG_INPUT_CHANNEL);
            }
            *o = c.plant.sample().current_a;
        }
        Ok(())
    })
}

/// `hil_read_other(card, channels, n, buffer)`: the tachometer [counts/s] (14000; 14001 the
/// pendulum's on a QUBE-Servo 3) and the LED colours read back (11000-11002).
#[no_mangle]
pub unsafe extern "C" fn hil_read_other(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut f64,
) -> TError {
    read_into(card, ch, n, out, Kind::OtherIn, |c, ch, out| {
        for (o, &k) in out.iter_mut().zip(ch) {
            *o = c
                .channel_value_other(k)
                .ok_or(INVALID_OTHER_INPUT_CHANNEL)?;
        }
        Ok(())
    })
}

/// `hil_set_encoder_counts(card, channels, n, buffer)`: zero (or preset) the encoder counts.
#[no_mangle]
pub unsafe extern "C" fn hil_set_encoder_counts(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    counts: *const i32,
) -> TError {
    write_from(card, ch, n, counts, Kind::EncoderIn, |c, ch, v| {
        for (&k, &x) in ch.iter().zip(v) {
            match k {
                0 => c.plant.preset_encoders(Some(x), None),
                1 => c.plant.preset_encoders(None, Some(x)),
                _ => return Err(INVALID_ENCODER_INPUT_CHANNEL),
            }
        }
        Ok(())
    })
}

/// `hil_set_digital_directions(card, inputs, n_in, outputs, n_out)`: configure DO0 as an
/// output.
#[no_mangle]
pub unsafe extern "C" fn hil_set_digital_directions(
    card: *mut c_void,
    inp: *const u32,
    nin: u32,
    out: *const u32,
    nout: u32,
) -> TError {
    code((|| {
        let mut g = reg();
        card_of(&mut g, card)?;
        let i = channels(inp, nin, Kind::DigitalIn)?;
        let o = channels(out, nout, Kind::DigitalOut)?;
        if i.iter().any(|&k| k > 2) {
            return Err(INVALID_DIGITAL_INPUT_CHANNEL);
        }
        if o.iter().any(|&k| k != 0) {
            return Err(INVALID_DIGITAL_OUTPUT_CHANNEL);
        }
        Ok(0)
    })())
}

/// `hil_task_create_reader(card, buffer_size, analog, encoder, digital, other channels, &task)`:
/// a hardware-clocked reader task that queues one sample per period.
#[no_mangle]
pub unsafe extern "C" fn hil_task_create_reader(
    card: *mut c_void,
    buffer_size: u32,
    ai: *const u32,
    nai: u32,
    enc: *const u32,
    nenc: u32,
    di: *const u32,
    ndi: u32,
    oth: *const u32,
    noth: u32,
    task: *mut *mut c_void,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        if task.is_null() {
            return Err(TASK_ARGUMENT_IS_NULL);
        }
        if buffer_size == 0 {
            return Err(INVALID_NUMBER_OF_SAMPLES_IN_BUFFER);
        }
        if c.task.is_some() {
            // One task per card is all the emulator does.
            return Err(NOT_SUPPORTED);
        }
        let t = Task {
            ai: channels(ai, nai, Kind::AnalogIn)?.to_vec(),
            enc: channels(enc, nenc, Kind::EncoderIn)?.to_vec(),
            di: channels(di, ndi, Kind::DigitalIn)?.to_vec(),
            oth: channels(oth, noth, Kind::OtherIn)?.to_vec(),
            buffer: buffer_size,
            mode: buffer_mode::ERROR_ON_OVERFLOW,
            running: false,
            rate: 0.0,
            start: Instant::now(),
            paused: Duration::ZERO,
            consumed: 0,
            overflows: 0,
            overflowed: false,
        };
        if t.ai.iter().any(|&k| k != 0) {
            return Err(INVALID_ANALOG_INPUT_CHANNEL);
        }
        if t.enc.iter().any(|&k| k > 1) {
            return Err(INVALID_ENCODER_INPUT_CHANNEL);
        }
        if t.di.iter().any(|&k| k > 2) {
            return Err(INVALID_DIGITAL_INPUT_CHANNEL);
        }
        if t.oth.iter().any(|&k| c.channel_value_other(k).is_none()) {
            return Err(INVALID_OTHER_INPUT_CHANNEL);
        }
        c.task = Some(t);
        *task = (card as usize | TASK_BIT) as *mut c_void;
        Ok(0)
    })())
}

fn task_card(task: *mut c_void) -> *mut c_void {
    ((task as usize) & !TASK_BIT) as *mut c_void
}

fn with_task<R>(
    task: *mut c_void,
    f: impl FnOnce(&mut Card) -> Result<R, TError>,
) -> Result<R, TError> {
    if task.is_null() {
        return Err(TASK_ARGUMENT_IS_NULL);
    }
    if (task as usize) & TASK_BIT == 0 {
        return Err(INVALID_TASK_HANDLE);
    }
    let mut g = reg();
    let c = card_of(&mut g, task_card(task)).map_err(|_| INVALID_TASK_HANDLE)?;
    if c.task.is_none() {
        return Err(INVALID_TASK_HANDLE);
    }
    f(c)
}

/// `hil_task_set_buffer_overflow_mode(task, mode)`: what the task does when its buffer fills.
#[no_mangle]
pub unsafe extern "C" fn hil_task_set_buffer_overflow_mode(
    task: *mut c_void,
    mode: c_int,
) -> TError {
    code(with_task(task, |c| {
        let ok = match mode {
            buffer_mode::ERROR_ON_OVERFLOW | buffer_mode::OVERWRITE_ON_OVERFLOW => true,
            // hil.h: "not supported by hardware cards, only for use by simulated cards".
            buffer_mode::WAIT_ON_OVERFLOW | buffer_mode::SYNCHRONIZE => c.is_virtual,
            buffer_mode::DISCARD_ON_OVERFLOW => false,
            _ => return Err(INVALID_BUFFER_MODE),
        };
        if !ok {
            return Err(NOT_SUPPORTED);
        }
        c.stats.overflow_mode = mode;
        if let Some(t) = c.task.as_mut() {
            t.mode = mode;
        }
        Ok(0)
    }))
}

/// `hil_task_start(task, clock, frequency, samples)`: start sampling at `frequency` \[Hz\].
#[no_mangle]
pub unsafe extern "C" fn hil_task_start(
    task: *mut c_void,
    clock: c_int,
    freq: f64,
    _n: u32,
) -> TError {
    code(with_task(task, |c| {
        if clock != 0 {
            return Err(CLOCK_NOT_SUPPORTED);
        }
        if freq.is_nan() || freq <= 0.0 {
            return Err(CLOCK_FREQUENCY_NOT_POSITIVE);
        }
        if freq > 10_000.0 {
            return Err(CLOCK_FREQUENCY_TOO_HIGH);
        }
        let t = c.task.as_mut().ok_or(INVALID_TASK_HANDLE)?;
        t.rate = freq;
        t.start = Instant::now();
        t.paused = Duration::ZERO;
        t.consumed = 0;
        t.overflowed = false;
        t.running = true;
        Ok(0)
    }))
}

/// `hil_task_stop(task)`: stop sampling.
#[no_mangle]
pub unsafe extern "C" fn hil_task_stop(task: *mut c_void) -> TError {
    code(with_task(task, |c| {
        if let Some(t) = c.task.as_mut() {
            t.running = false;
        }
        Ok(0)
    }))
}

/// `hil_task_flush(task)`: no-op for a reader (there is nothing to flush).
#[no_mangle]
pub unsafe extern "C" fn hil_task_flush(task: *mut c_void) -> TError {
    code(with_task(task, |_| Ok(0)))
}

/// `hil_task_delete(task)`: delete the task.
#[no_mangle]
pub unsafe extern "C" fn hil_task_delete(task: *mut c_void) -> TError {
    code(with_task(task, |c| {
        c.task = None;
        Ok(0)
    }))
}

/// `hil_task_get_buffer_overflows(task)`: samples lost to a full buffer so far.
#[no_mangle]
pub unsafe extern "C" fn hil_task_get_buffer_overflows(task: *mut c_void) -> c_int {
    code(with_task(task, |c| {
        Ok(c.task.as_ref().map_or(0, |t| t.overflows))
    }))
}

/// Read `num` samples, sample-major like the real library. Each sample is produced at its time
/// on the task's clock (real-time clock: blocks until then; fast clock: at once): `hil.h`'s
/// `hil_task_read` blocks until the requested samples are in the buffer, so samples queued
/// behind a stalled reader come back without blocking. Returns the number of samples read,
/// fewer when the task is stopped.
#[no_mangle]
pub unsafe extern "C" fn hil_task_read(
    task: *mut c_void,
    num: u32,
    ai: *mut f64,
    enc: *mut i32,
    di: *mut u8,
    oth: *mut f64,
) -> TError {
    code((|| {
        let (nai, nenc, ndi, noth) = with_task(task, |c| {
            let t = c.task.as_ref().ok_or(INVALID_TASK_HANDLE)?;
            Ok((t.ai.len(), t.enc.len(), t.di.len(), t.oth.len()))
        })?;
        let n = num as usize;
        let ai = buffer(ai, n * nai, Kind::AnalogIn)?;
        let enc = buffer(enc, n * nenc, Kind::EncoderIn)?;
        let di = buffer(di, n * ndi, Kind::DigitalIn)?;
        let oth = buffer(oth, n * noth, Kind::OtherIn)?;
        for k in 0..n {
            // Phase 1: when is the next sample due (lock released while sleeping)?
            let due = with_task(task, |c| {
                let fast = c.opts.fast;
                let t = c.task.as_ref().ok_or(INVALID_TASK_HANDLE)?;
                if !t.running {
                    return Ok(None);
                }
                if t.overflowed {
                    return Err(BUFFER_OVERFLOW);
                }
                if let Some(f) = c.opts.read_fail_at {
                    if t.consumed + 1 >= f {
                        return Err(DEVICE_DISCONNECTED);
                    }
                }
                let due =
                    t.start + t.paused + Duration::from_secs_f64((t.consumed + 1) as f64 / t.rate);
                Ok(Some((due, fast)))
            })?;
            let Some((due, fast)) = due else {
                return Ok(k as TError);
            };
            if !fast {
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
            }
            // Phase 2: produce the sample.
            with_task(task, |c| {
                let t = c.task.as_mut().ok_or(INVALID_TASK_HANDLE)?;
                let period = 1.0 / t.rate;
                let mut advance = period;
                if !fast {
                    let late = Instant::now().saturating_duration_since(due);
                    match t.mode {
                        buffer_mode::SYNCHRONIZE | buffer_mode::WAIT_ON_OVERFLOW => {
                            // The simulated plant waited for the reader: nothing queued.
                            t.paused += late;
                        }
                        _ => {
                            // Samples older than the buffer are lost (OVERWRITE: counted;
                            // ERROR: the read fails and so will every later one).
                            let behind = (late.as_secs_f64() * t.rate) as u64;
                            if behind > t.buffer as u64 {
                                let lost = behind - t.buffer as u64;
                                if t.mode == buffer_mode::ERROR_ON_OVERFLOW {
                                    t.overflowed = true;
                                    return Err(BUFFER_OVERFLOW);
                                }
                                t.overflows = t.overflows.saturating_add(lost as i32);
                                t.consumed += lost;
                                advance += lost as f64 * period;
                            }
                        }
                    }
                }
                t.consumed += 1;
                let (ach, ech, dch, och) =
                    (t.ai.clone(), t.enc.clone(), t.di.clone(), t.oth.clone());
                c.plant.advance(advance);
                c.after_advance();
                c.stats.samples += 1;
                let s = c.plant.sample();
                for (o, _) in ai[k * nai..(k + 1) * nai].iter_mut().zip(&ach) {
                    *o = s.current_a;
                }
                for (o, &ch) in enc[k * nenc..(k + 1) * nenc].iter_mut().zip(&ech) {
                    *o = if ch == 0 { s.enc0 } else { s.enc1 };
                }
                for (o, &ch) in di[k * ndi..(k + 1) * ndi].iter_mut().zip(&dch) {
                    *o = match ch {
                        0 => s.amp_fault,
                        1 => s.stall_detected,
                        _ => s.stall_error,
                    } as u8;
                }
                for (o, &ch) in oth[k * noth..(k + 1) * noth].iter_mut().zip(&och) {
                    *o = c.channel_value_other(ch).unwrap_or(0.0);
                }
                Ok(())
            })?;
        }
        Ok(num as TError)
    })())
}

/// A watchdog call: `unsupported` is the function's own "not supported by this particular
/// card" code, returned when the board has no watchdog.
fn wd_card(
    card: *mut c_void,
    unsupported: TError,
    f: impl FnOnce(&mut Card) -> Result<TError, TError>,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        if c.opts.watchdog == WatchdogKind::None {
            return Err(unsupported);
        }
        f(c)
    })())
}

/// `hil_watchdog_set_analog_expiration_state(card, channels, n, volts)`: the AO values the
/// watchdog writes on expiry (0 V).
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_set_analog_expiration_state(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const f64,
) -> TError {
    wd_card(
        card,
        HIL_WATCHDOG_SET_ANALOG_EXPIRATION_STATE_NOT_SUPPORTED,
        |c| {
            let ch = channels(ch, n, Kind::AnalogOut)?;
            let v = values(v, ch.len(), Kind::AnalogOut)?;
            if ch.iter().any(|&k| k != 0) {
                return Err(INVALID_ANALOG_OUTPUT_CHANNEL);
            }
            // Like most boards, only the safe state (0 V).
            if v.iter().any(|&x| x != 0.0) {
                return Err(ANALOG_EXPIRATION_STATE_NOT_ZERO);
            }
            c.wd.analog_set = true;
            Ok(0)
        },
    )
}

/// `hil_watchdog_set_digital_expiration_state(card, channels, n, states)`: the DO states on
/// expiry (amplifier enable low).
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_set_digital_expiration_state(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const c_int,
) -> TError {
    wd_card(
        card,
        HIL_WATCHDOG_SET_DIGITAL_EXPIRATION_STATE_NOT_SUPPORTED,
        |c| {
            let ch = channels(ch, n, Kind::DigitalOut)?;
            let v = values(v, ch.len(), Kind::DigitalOut)?;
            if ch.iter().any(|&k| k != 0) {
                return Err(INVALID_DIGITAL_OUTPUT_CHANNEL);
            }
            for &s in v {
                match (c.opts.watchdog, s) {
                    (WatchdogKind::TristateOnly, digital_state::TRISTATE) => {}
                    (WatchdogKind::TristateOnly, _) => {
                        return Err(DIGITAL_EXPIRATION_STATE_NOT_TRISTATE)
                    }
                    (_, digital_state::LOW | digital_state::TRISTATE) => {}
                    (_, digital_state::HIGH | digital_state::NO_CHANGE) => {
                        return Err(DIGITAL_EXPIRATION_STATE_NOT_ZERO)
                    }
                    _ => return Err(INVALID_ARGUMENT),
                }
                c.wd.digital = Some(s);
                c.stats.wd_digital_state = s;
            }
            Ok(0)
        },
    )
}

/// `hil_watchdog_start(card, timeout)`: arm the watchdog with `timeout` \[s\].
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_start(card: *mut c_void, timeout: f64) -> TError {
    wd_card(card, HIL_WATCHDOG_START, |c| {
        if !(timeout > 0.0 && timeout.is_finite()) {
            return Err(INVALID_ARGUMENT);
        }
        c.wd.running = true;
        c.wd.timeout = timeout;
        c.wd.deadline = c.wd_now() + timeout;
        c.wd.expired = false;
        Ok(0)
    })
}

/// 1 when reloaded in time, 0 when it had already expired.
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_reload(card: *mut c_void) -> TError {
    wd_card(card, HIL_WATCHDOG_RELOAD, |c| {
        c.check_watchdog();
        if c.wd.expired {
            return Ok(0);
        }
        if c.wd.running {
            c.wd.deadline = c.wd_now() + c.wd.timeout;
        }
        Ok(1)
    })
}

/// `hil_watchdog_stop(card)`: disarm the watchdog.
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_stop(card: *mut c_void) -> TError {
    wd_card(card, HIL_WATCHDOG_STOP, |c| {
        c.wd.running = false;
        Ok(0)
    })
}

/// `hil_watchdog_clear(card)`: reload the watchdog (and, after an expiry, unblock the
/// outputs).
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_clear(card: *mut c_void) -> TError {
    wd_card(card, HIL_WATCHDOG_CLEAR, |c| {
        c.wd.expired = false;
        c.wd.running = false;
        Ok(0)
    })
}

/// `quanser_messages.h`: the number of characters copied into `buf`; with a NULL `buf`, the
/// message's length (truncated to `len`); a negative code when there is no message.
#[no_mangle]
pub unsafe extern "C" fn msg_get_error_messageA(
    _locale: *const c_char,
    err: TError,
    buf: *mut c_char,
    len: usize,
) -> TError {
    let Some(m) = message(err) else {
        return ERROR_MESSAGE_NOT_FOUND;
    };
    let m = m.as_bytes();
    if buf.is_null() {
        return m.len().min(len) as TError;
    }
    if len == 0 {
        return STRING_TOO_SMALL;
    }
    let n = m.len().min(len - 1);
    std::ptr::copy_nonoverlapping(m.as_ptr() as *const c_char, buf, n);
    *buf.add(n) = 0;
    n as TError
}

// ---- test-only exports (not part of Quanser's API) ----

/// Copy what the emulator saw for this card into `out`.
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_stats(card: *mut c_void, out: *mut EmuStats) -> TError {
    code((|| {
        if out.is_null() {
            return Err(INVALID_ARGUMENT);
        }
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let mut s = c.stats;
        s.sim_time = c.plant.time();
        s.enabled = c.do0 as u8;
        s.ao0 = c.ao0;
        s.overflows = c.task.as_ref().map_or(0, |t| t.overflows);
        *out = s;
        Ok(0)
    })())
}

/// The card-specific options this card received, one call per line; returns the number of
/// bytes copied (NUL-terminated, truncated to fit), or with a NULL `buf` the length.
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_card_options(
    card: *mut c_void,
    buf: *mut c_char,
    len: usize,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let m = c.options.as_bytes();
        if buf.is_null() {
            return Ok(m.len() as TError);
        }
        if len == 0 {
            return Err(STRING_TOO_SMALL);
        }
        let n = m.len().min(len - 1);
        std::ptr::copy_nonoverlapping(m.as_ptr() as *const c_char, buf, n);
        *buf.add(n) = 0;
        Ok(n as TError)
    })())
}

/// The most recently opened card's handle (tests reach the backend's card without its handle).
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_last_card() -> *mut c_void {
    reg().as_ref().map_or(0, |r| r.next) as *mut c_void
}

/// Inject a fault: `what` 0 = amplifier fault (on/off).
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_inject(card: *mut c_void, what: c_int, on: u8) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        match what {
            0 => c.plant.set_amp_fault(on != 0),
            _ => return Err(INVALID_ARGUMENT),
        }
        Ok(0)
    })())
}

/// Overwrite the true plant state `[theta, alpha, theta_dot, alpha_dot]` (model units).
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_set_state(card: *mut c_void, x: *const f64) -> TError {
    code((|| {
        let x = values(x, 4, Kind::OtherOut)?;
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        c.plant.set_state([x[0], x[1], x[2], x[3]]);
        Ok(0)
    })())
}

/// Copy the true plant state into `x` (4 doubles).
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_state(card: *mut c_void, x: *mut f64) -> TError {
    code((|| {
        let x = buffer(x, 4, Kind::OtherIn)?;
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        x.copy_from_slice(&c.plant.state());
        Ok(0)
    })())
}

/// The handle of the open card with this board type and identifier name (the part before any
/// `?`), or NULL. Tests use it to inspect the card a backend opened.
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_card_by_ident(
    card_type: *const c_char,
    ident: *const c_char,
) -> *mut c_void {
    if card_type.is_null() || ident.is_null() {
        return std::ptr::null_mut();
    }
    let board = CStr::from_ptr(card_type).to_string_lossy().into_owned();
    let ident = CStr::from_ptr(ident).to_string_lossy().into_owned();
    let name = ident.split('?').next().unwrap_or("");
    let lock = lock_path(&board, name);
    reg()
        .as_ref()
        .and_then(|r| {
            r.cards
                .iter()
                .find(|(_, c)| c.lock == lock)
                .map(|(&k, _)| k)
        })
        .unwrap_or(0) as *mut c_void
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_message_belongs_to_a_quanser_code() {
        // The messages are for checked Quanser codes only.
        for &c in ALL {
            if let Some(m) = message(c) {
                assert!(!m.is_empty(), "{c}");
            }
        }
        assert!(message(-1).is_none(), "-1 is OUT_OF_MEMORY, never returned");
    }

    #[test]
    fn identifiers_virtual_and_options() {
        let (n, v, o) =
            parse_identifier("0@tcpip://localhost:18921?nagle='off'&clock=fast").unwrap();
        assert_eq!(n, "0@tcpip://localhost:18921");
        assert!(v && o.fast);
        let (_, v, o) = parse_identifier("7?watchdog=tristate,stall_at=1.5,stall_ms=30").unwrap();
        assert!(!v);
        assert_eq!(o.watchdog, WatchdogKind::TristateOnly);
        assert_eq!((o.stall_at, o.stall_ms), (Some(1.5), 30.0));
        assert_eq!(
            parse_identifier("7?colour=red").err(),
            Some(INVALID_BOARD_IDENTIFIER)
        );
        assert_eq!(
            parse_identifier("7?clock=slow").err(),
            Some(INVALID_URI_OPTION_VALUE)
        );
        assert_eq!(
            parse_identifier("7?nagle='off'").err(),
            Some(INVALID_BOARD_IDENTIFIER),
            "nagle is a URI option: only with an @tcpip:// identifier"
        );
    }
}
