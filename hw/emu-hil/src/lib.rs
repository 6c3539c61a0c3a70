//! An emulated Quanser HIL library: a `cdylib` exporting the `hil_*` C symbols that
//! `qube-hw`'s HIL backend uses, with the same semantics, backed by `qube_hw::emu::EmuPlant`
//! in the device's raw conventions (raw counts, `V_raw = -V_model`, +-15 V, stall detected when
//! stalled with more than 5 V, stall error after 3 s, injectable amplifier fault).
//!
//! The backend loads it through exactly the same path as the real `libhil.so`: point
//! `QUANSER_HIL_LIB` (or `[device.hil] library`) at `target/<profile>/libqube_emu_hil.so`
//! (`cargo build -p qube-emu-hil` builds it; `qube_hw::emu_hil::ensure_built` does that for
//! tests).
//!
//! Boards: `qube_servo2_usb` and `qube_servo3_usb`; any identifier, each identifier its own
//! board. Options ride on the identifier as a query string (`"0?clock=fast&amp_fault_at=1.5"`)
//! so parallel tests do not race on environment variables; the environment variables
//! `QUBE_EMU_HIL_CLOCK` (`fast` | `realtime`, default realtime) and `QUBE_EMU_HIL_AMP_FAULT`
//! (seconds of simulated time) set the defaults. Options:
//! - `clock=fast|realtime`: `fast` advances the plant by one period per `hil_task_read`
//!   without sleeping (simulated time); `realtime` blocks until the sample's wall-clock time.
//! - `amp_fault_at=<s>`: assert the amplifier-fault input from that simulated time on.
//! - `read_fail_at=<n>`: `hil_task_read` fails from the n-th sample on (a lost USB link).
//! - `end_stop_deg=<deg>`: mechanical end stops (default 137 deg), e.g. small to stall the motor.
//! - `watchdog=0`: the board does not support the watchdog (`hil_watchdog_*` return -94).
//!
//! **One open only, across processes.** Each open board holds a lock file
//! `$QUBE_EMU_HIL_LOCK_DIR` (default the temp dir) `/qube-emu-hil-<board>-<id>.lock` holding
//! the owner's PID, the amplifier enable and the last commanded AO0. A second open while the
//! owner's PID is alive fails with -1073 `QERR_BOARD_ALREADY_OPEN` (also inside one process).
//! When the owner died without closing (killed mid-run), the lock is stale: the next open
//! succeeds, records what the dead session last commanded ([`EmuStats::stale_ao0`]), and the
//! emulator records the new session's first AO0 write ([`EmuStats::first_ao0`]), which the HIL
//! backend's open sequence makes 0 V before anything is enabled.
//!
//! Error codes -1073, -108, -94 and -6 are Quanser's (see `QUBE_HARDWARE.md` 1.1.4); the
//! others below are the emulator's own choice, each with a message from
//! `msg_get_error_messageA`.

#![allow(clippy::missing_safety_doc)]

use qube_hw::emu::{EmuPlant, EmuPlantConfig};
use std::collections::HashMap;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

pub type TError = c_int;

pub const QERR_INVALID_ARGUMENT: TError = -1;
pub const QERR_NOT_SUPPORTED: TError = -6;
pub const QERR_INVALID_HANDLE: TError = -7;
pub const QERR_COMMUNICATION_FAILED: TError = -44;
pub const QERR_FUNCTION_NOT_SUPPORTED: TError = -94;
pub const QERR_BOARD_NOT_FOUND: TError = -108;
pub const QERR_TASK_NOT_RUNNING: TError = -200;
pub const QERR_CHANNEL_INVALID: TError = -201;
pub const QERR_BOARD_ALREADY_OPEN: TError = -1073;
pub const QERR_WATCHDOG_EXPIRED: TError = -1091;
pub const QERR_LOCK_FILE: TError = -1200;

fn message(code: TError) -> &'static str {
    match code {
        QERR_INVALID_ARGUMENT => "An invalid argument was passed",
        QERR_NOT_SUPPORTED => "The operation is not supported",
        QERR_INVALID_HANDLE => "The card or task handle is invalid",
        QERR_COMMUNICATION_FAILED => "Communication with the board failed (emulated USB link loss)",
        QERR_FUNCTION_NOT_SUPPORTED => "The function is not supported by this board",
        QERR_BOARD_NOT_FOUND => "The board type is unknown or the board was not found",
        QERR_TASK_NOT_RUNNING => "The task has not been started",
        QERR_CHANNEL_INVALID => "A channel number is not valid for this board",
        QERR_BOARD_ALREADY_OPEN => "The board is already open by another process or handle",
        QERR_WATCHDOG_EXPIRED => "The watchdog has expired; call hil_watchdog_clear",
        QERR_LOCK_FILE => "The emulator could not create its lock file",
        _ => "Unknown error",
    }
}

#[derive(Debug, Clone, Copy)]
struct Options {
    fast: bool,
    amp_fault_at: Option<f64>,
    read_fail_at: Option<u64>,
    end_stop_deg: Option<f64>,
    watchdog: bool,
}

fn parse_options(ident: &str) -> Result<(String, Options), TError> {
    let mut o = Options {
        fast: std::env::var("QUBE_EMU_HIL_CLOCK")
            .map(|v| v.eq_ignore_ascii_case("fast"))
            .unwrap_or(false),
        amp_fault_at: std::env::var("QUBE_EMU_HIL_AMP_FAULT")
            .ok()
            .and_then(|v| v.parse().ok()),
        read_fail_at: None,
        end_stop_deg: Some(137.0),
        watchdog: true,
    };
    let (name, query) = match ident.split_once('?') {
        Some((n, q)) => (n.to_string(), q),
        None => (ident.to_string(), ""),
    };
    for kv in query.split('&').filter(|s| !s.is_empty()) {
        let (k, v) = kv.split_once('=').ok_or(QERR_INVALID_ARGUMENT)?;
        let num = || v.parse::<f64>().map_err(|_| QERR_INVALID_ARGUMENT);
        match k {
            "clock" => o.fast = v == "fast",
            "amp_fault_at" => o.amp_fault_at = Some(num()?),
            "read_fail_at" => o.read_fail_at = Some(v.parse().map_err(|_| QERR_INVALID_ARGUMENT)?),
            "end_stop_deg" => o.end_stop_deg = Some(num()?),
            "watchdog" => o.watchdog = v != "0",
            _ => return Err(QERR_INVALID_ARGUMENT),
        }
    }
    Ok((name, o))
}

/// What the emulator saw, for tests (`qube_emu_hil_stats`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmuStats {
    /// PID of a dead previous owner whose stale lock this open replaced, else 0.
    pub stale_pid: i32,
    /// AO0 the dead owner last commanded (NaN when there was no stale lock).
    pub stale_ao0: f64,
    /// Whether the dead owner had the amplifier enabled.
    pub stale_enabled: u8,
    /// The first AO0 written in this session (NaN until one is).
    pub first_ao0: f64,
    /// Whether that first AO0 write came before any DO0 = 1.
    pub first_ao0_before_enable: u8,
    pub ao_writes: u64,
    pub max_abs_applied_v: f64,
    pub samples: u64,
    pub sim_time: f64,
    pub enabled: u8,
    pub ao0: f64,
    pub overflows: i32,
}

struct Task {
    ai: Vec<u32>,
    enc: Vec<u32>,
    di: Vec<u32>,
    oth: Vec<u32>,
    buffer: u32,
    running: bool,
    rate: f64,
    start: Instant,
    consumed: u64,
    overflows: i32,
}

struct Watchdog {
    running: bool,
    timeout: f64,
    deadline: f64,
    expired: bool,
}

struct Card {
    board: String,
    plant: EmuPlant,
    opts: Options,
    ao0: f64,
    do0: bool,
    led: [f64; 3],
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
            // Expiration states: AO0 = 0 V, DO0 = low.
            self.wd.expired = true;
            self.ao0 = 0.0;
            self.plant.set_voltage(0.0);
            self.do0 = false;
            self.plant.set_enable(false);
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
}

fn card_of(r: &mut Option<Registry>, h: *mut c_void) -> Result<&mut Card, TError> {
    let id = h as usize;
    r.as_mut()
        .and_then(|r| r.cards.get_mut(&id))
        .ok_or(QERR_INVALID_HANDLE)
}

fn code(r: Result<TError, TError>) -> TError {
    r.unwrap_or_else(|e| e)
}

unsafe fn slice<'a, T>(p: *const T, n: u32) -> Result<&'a [T], TError> {
    if n == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(QERR_INVALID_ARGUMENT);
    }
    Ok(std::slice::from_raw_parts(p, n as usize))
}

unsafe fn slice_mut<'a, T>(p: *mut T, n: usize) -> Result<&'a mut [T], TError> {
    if n == 0 {
        return Ok(&mut []);
    }
    if p.is_null() {
        return Err(QERR_INVALID_ARGUMENT);
    }
    Ok(std::slice::from_raw_parts_mut(p, n))
}

#[no_mangle]
pub unsafe extern "C" fn hil_open(
    card_type: *const c_char,
    ident: *const c_char,
    card: *mut *mut c_void,
) -> TError {
    if card_type.is_null() || ident.is_null() || card.is_null() {
        return QERR_INVALID_ARGUMENT;
    }
    let board = CStr::from_ptr(card_type).to_string_lossy().into_owned();
    let ident = CStr::from_ptr(ident).to_string_lossy().into_owned();
    if board != "qube_servo2_usb" && board != "qube_servo3_usb" {
        return QERR_BOARD_NOT_FOUND;
    }
    let (name, opts) = match parse_options(&ident) {
        Ok(x) => x,
        Err(e) => return e,
    };
    let mut g = reg();
    let r = g.get_or_insert_with(Registry::default);
    let lock = lock_path(&board, &name);
    if r.cards.values().any(|c| c.lock == lock) {
        return QERR_BOARD_ALREADY_OPEN;
    }
    let mut stats = EmuStats {
        stale_pid: 0,
        stale_ao0: f64::NAN,
        stale_enabled: 0,
        first_ao0: f64::NAN,
        first_ao0_before_enable: 0,
        ao_writes: 0,
        max_abs_applied_v: 0.0,
        samples: 0,
        sim_time: 0.0,
        enabled: 0,
        ao0: 0.0,
        overflows: 0,
    };
    if let Some(li) = read_lock(&lock) {
        if li.pid != std::process::id() as i32 && pid_alive(li.pid) {
            return QERR_BOARD_ALREADY_OPEN;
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
        plant: EmuPlant::new(cfg),
        opts,
        ao0: 0.0,
        do0: false,
        led: [1.0, 0.0, 0.0],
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
        },
        t_open: Instant::now(),
    };
    c.write_lock();
    if !c.lock.exists() {
        return QERR_LOCK_FILE;
    }
    r.next += 1;
    let id = r.next;
    r.cards.insert(id, c);
    *card = id as *mut c_void;
    0
}

#[no_mangle]
pub unsafe extern "C" fn hil_close(card: *mut c_void) -> TError {
    let mut g = reg();
    let Some(r) = g.as_mut() else {
        return QERR_INVALID_HANDLE;
    };
    match r.cards.remove(&(card as usize)) {
        Some(mut c) => {
            c.ao0 = 0.0;
            c.do0 = false;
            let _ = std::fs::remove_file(&c.lock);
            0
        }
        None => QERR_INVALID_HANDLE,
    }
}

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

#[no_mangle]
pub unsafe extern "C" fn hil_is_valid(card: *mut c_void) -> u8 {
    card_of(&mut reg(), card).is_ok() as u8
}

#[no_mangle]
pub unsafe extern "C" fn hil_write_analog(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const f64,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let (ch, v) = (slice(ch, n)?, slice(v, n)?);
        c.check_watchdog();
        if c.wd.expired {
            return Err(QERR_WATCHDOG_EXPIRED);
        }
        for (&k, &x) in ch.iter().zip(v) {
            if k != 0 {
                return Err(QERR_CHANNEL_INVALID);
            }
            c.set_ao0(x);
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_write_digital(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const u8,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let (ch, v) = (slice(ch, n)?, slice(v, n)?);
        if c.wd.expired {
            return Err(QERR_WATCHDOG_EXPIRED);
        }
        for (&k, &x) in ch.iter().zip(v) {
            if k != 0 {
                return Err(QERR_CHANNEL_INVALID);
            }
            c.set_do0(x != 0);
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_write_other(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const f64,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let (ch, v) = (slice(ch, n)?, slice(v, n)?);
        for (&k, &x) in ch.iter().zip(v) {
            match k {
                11000..=11002 => c.led[(k - 11000) as usize] = x.clamp(0.0, 1.0),
                _ => return Err(QERR_CHANNEL_INVALID),
            }
        }
        Ok(0)
    })())
}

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
        return QERR_CHANNEL_INVALID;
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

#[no_mangle]
pub unsafe extern "C" fn hil_read_encoder(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut i32,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let ch = slice(ch, n)?;
        let out = slice_mut(out, n as usize)?;
        let s = c.plant.sample();
        for (o, &k) in out.iter_mut().zip(ch) {
            *o = match k {
                0 => s.enc0,
                1 => s.enc1,
                _ => return Err(QERR_CHANNEL_INVALID),
            };
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_read_digital(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut u8,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let ch = slice(ch, n)?;
        let out = slice_mut(out, n as usize)?;
        let s = c.plant.sample();
        for (o, &k) in out.iter_mut().zip(ch) {
            *o = match k {
                0 => s.amp_fault,
                1 => s.stall_detected,
                2 => s.stall_error,
                _ => return Err(QERR_CHANNEL_INVALID),
            } as u8;
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_read_analog(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut f64,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let ch = slice(ch, n)?;
        let out = slice_mut(out, n as usize)?;
        for (o, &k) in out.iter_mut().zip(ch) {
            if k != 0 {
                return Err(QERR_CHANNEL_INVALID);
            }
            *o = c.plant.sample().current_a;
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_read_other(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    out: *mut f64,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let ch = slice(ch, n)?;
        let out = slice_mut(out, n as usize)?;
        for (o, &k) in out.iter_mut().zip(ch) {
            *o = c.channel_value_other(k).ok_or(QERR_CHANNEL_INVALID)?;
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_set_encoder_counts(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    counts: *const i32,
) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        let (ch, v) = (slice(ch, n)?, slice(counts, n)?);
        for (&k, &x) in ch.iter().zip(v) {
            match k {
                0 => c.plant.preset_encoders(Some(x), None),
                1 => c.plant.preset_encoders(None, Some(x)),
                _ => return Err(QERR_CHANNEL_INVALID),
            }
        }
        Ok(0)
    })())
}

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
        let (i, o) = (slice(inp, nin)?, slice(out, nout)?);
        if i.iter().any(|&k| k > 2) || o.iter().any(|&k| k != 0) {
            return Err(QERR_CHANNEL_INVALID);
        }
        Ok(0)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_create_reader(
    card: *mut c_void,
    buffer: u32,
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
        if task.is_null() || buffer == 0 {
            return Err(QERR_INVALID_ARGUMENT);
        }
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        if c.task.is_some() {
            return Err(QERR_NOT_SUPPORTED);
        }
        let t = Task {
            ai: slice(ai, nai)?.to_vec(),
            enc: slice(enc, nenc)?.to_vec(),
            di: slice(di, ndi)?.to_vec(),
            oth: slice(oth, noth)?.to_vec(),
            buffer,
            running: false,
            rate: 0.0,
            start: Instant::now(),
            consumed: 0,
            overflows: 0,
        };
        if t.ai.iter().any(|&k| k != 0)
            || t.enc.iter().any(|&k| k > 1)
            || t.di.iter().any(|&k| k > 2)
        {
            return Err(QERR_CHANNEL_INVALID);
        }
        if t.oth.iter().any(|&k| c.channel_value_other(k).is_none()) {
            return Err(QERR_CHANNEL_INVALID);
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
    if (task as usize) & TASK_BIT == 0 {
        return Err(QERR_INVALID_HANDLE);
    }
    let mut g = reg();
    let c = card_of(&mut g, task_card(task))?;
    if c.task.is_none() {
        return Err(QERR_INVALID_HANDLE);
    }
    f(c)
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_set_buffer_overflow_mode(
    task: *mut c_void,
    mode: c_int,
) -> TError {
    code(with_task(task, |_| {
        if (0..=3).contains(&mode) {
            Ok(0)
        } else {
            Err(QERR_INVALID_ARGUMENT)
        }
    }))
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_start(
    task: *mut c_void,
    clock: c_int,
    freq: f64,
    _n: u32,
) -> TError {
    code(with_task(task, |c| {
        if clock != 0 {
            return Err(QERR_NOT_SUPPORTED);
        }
        if !(freq > 0.0 && freq <= 10_000.0) {
            return Err(QERR_INVALID_ARGUMENT);
        }
        let t = c.task.as_mut().ok_or(QERR_INVALID_HANDLE)?;
        t.rate = freq;
        t.start = Instant::now();
        t.consumed = 0;
        t.running = true;
        Ok(0)
    }))
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_stop(task: *mut c_void) -> TError {
    code(with_task(task, |c| {
        if let Some(t) = c.task.as_mut() {
            t.running = false;
        }
        Ok(0)
    }))
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_flush(task: *mut c_void) -> TError {
    code(with_task(task, |_| Ok(0)))
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_delete(task: *mut c_void) -> TError {
    code(with_task(task, |c| {
        c.task = None;
        Ok(0)
    }))
}

#[no_mangle]
pub unsafe extern "C" fn hil_task_get_buffer_overflows(task: *mut c_void) -> c_int {
    code(with_task(task, |c| {
        Ok(c.task.as_ref().map_or(0, |t| t.overflows))
    }))
}

/// Block until each sample's time (real-time clock) or not at all (fast clock), advance the
/// plant to it and copy the channels out, sample-major like the real library.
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
        for k in 0..num as usize {
            // Phase 1: when is the next sample due (lock released while sleeping)?
            let (due, fast) = with_task(task, |c| {
                let t = c.task.as_ref().ok_or(QERR_INVALID_HANDLE)?;
                if !t.running {
                    return Err(QERR_TASK_NOT_RUNNING);
                }
                if let Some(n) = c.opts.read_fail_at {
                    if t.consumed + 1 >= n {
                        return Err(QERR_COMMUNICATION_FAILED);
                    }
                }
                Ok((
                    t.start + Duration::from_secs_f64((t.consumed + 1) as f64 / t.rate),
                    c.opts.fast,
                ))
            })?;
            if !fast {
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
            }
            // Phase 2: produce the sample.
            with_task(task, |c| {
                let t = c.task.as_mut().ok_or(QERR_INVALID_HANDLE)?;
                let period = 1.0 / t.rate;
                let mut advance = period;
                if !fast {
                    // OVERWRITE mode: samples older than the buffer are lost and counted.
                    let behind = (Instant::now().saturating_duration_since(due).as_secs_f64()
                        * t.rate) as u64;
                    if behind > t.buffer as u64 {
                        let lost = behind - t.buffer as u64;
                        t.overflows = t.overflows.saturating_add(lost as i32);
                        t.consumed += lost;
                        advance += lost as f64 * period;
                    }
                }
                t.consumed += 1;
                let (nai, nenc, ndi, noth) = (t.ai.len(), t.enc.len(), t.di.len(), t.oth.len());
                let (ach, ech, dch, och) =
                    (t.ai.clone(), t.enc.clone(), t.di.clone(), t.oth.clone());
                c.plant.advance(advance);
                c.after_advance();
                c.stats.samples += 1;
                let s = c.plant.sample();
                let ai = slice_mut(ai.wrapping_add(k * nai), nai)?;
                for (o, _) in ai.iter_mut().zip(&ach) {
                    *o = s.current_a;
                }
                let enc = slice_mut(enc.wrapping_add(k * nenc), nenc)?;
                for (o, &ch) in enc.iter_mut().zip(&ech) {
                    *o = if ch == 0 { s.enc0 } else { s.enc1 };
                }
                let di = slice_mut(di.wrapping_add(k * ndi), ndi)?;
                for (o, &ch) in di.iter_mut().zip(&dch) {
                    *o = match ch {
                        0 => s.amp_fault,
                        1 => s.stall_detected,
                        _ => s.stall_error,
                    } as u8;
                }
                let oth = slice_mut(oth.wrapping_add(k * noth), noth)?;
                for (o, &ch) in oth.iter_mut().zip(&och) {
                    *o = c.channel_value_other(ch).unwrap_or(0.0);
                }
                Ok(())
            })?;
        }
        Ok(num as TError)
    })())
}

fn wd_card(card: *mut c_void, f: impl FnOnce(&mut Card) -> Result<TError, TError>) -> TError {
    code((|| {
        let mut g = reg();
        let c = card_of(&mut g, card)?;
        if !c.opts.watchdog {
            return Err(QERR_FUNCTION_NOT_SUPPORTED);
        }
        f(c)
    })())
}

#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_set_analog_expiration_state(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const f64,
) -> TError {
    let ok = slice(ch, n).and_then(|ch| {
        slice(v, n).map(|v| ch.iter().all(|&k| k == 0) && v.iter().all(|&x| x == 0.0))
    });
    // Like most boards, only the safe state (0 V) is accepted.
    wd_card(card, |_| match ok {
        Ok(true) => Ok(0),
        Ok(false) => Err(QERR_NOT_SUPPORTED),
        Err(e) => Err(e),
    })
}

#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_set_digital_expiration_state(
    card: *mut c_void,
    ch: *const u32,
    n: u32,
    v: *const c_int,
) -> TError {
    let ok = slice(ch, n).and_then(|ch| {
        slice(v, n).map(|v| ch.iter().all(|&k| k == 0) && v.iter().all(|&x| x == 0))
    });
    wd_card(card, |_| match ok {
        Ok(true) => Ok(0),
        Ok(false) => Err(QERR_NOT_SUPPORTED),
        Err(e) => Err(e),
    })
}

#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_start(card: *mut c_void, timeout: f64) -> TError {
    wd_card(card, |c| {
        if !(timeout > 0.0 && timeout.is_finite()) {
            return Err(QERR_INVALID_ARGUMENT);
        }
        c.wd = Watchdog {
            running: true,
            timeout,
            deadline: c.wd_now() + timeout,
            expired: false,
        };
        Ok(0)
    })
}

/// 1 when reloaded in time, 0 when it had already expired.
#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_reload(card: *mut c_void) -> TError {
    wd_card(card, |c| {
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

#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_stop(card: *mut c_void) -> TError {
    wd_card(card, |c| {
        c.wd.running = false;
        Ok(0)
    })
}

#[no_mangle]
pub unsafe extern "C" fn hil_watchdog_clear(card: *mut c_void) -> TError {
    wd_card(card, |c| {
        c.wd.expired = false;
        c.wd.running = false;
        Ok(0)
    })
}

#[no_mangle]
pub unsafe extern "C" fn msg_get_error_messageA(
    _locale: *const c_char,
    err: TError,
    buf: *mut c_char,
    len: usize,
) -> TError {
    if buf.is_null() || len == 0 {
        return QERR_INVALID_ARGUMENT;
    }
    let m = message(err).as_bytes();
    let n = m.len().min(len - 1);
    std::ptr::copy_nonoverlapping(m.as_ptr() as *const c_char, buf, n);
    *buf.add(n) = 0;
    0
}

// ---- test-only exports (not part of Quanser's API) ----

/// Copy what the emulator saw for this card into `out`.
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_stats(card: *mut c_void, out: *mut EmuStats) -> TError {
    code((|| {
        if out.is_null() {
            return Err(QERR_INVALID_ARGUMENT);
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
            _ => return Err(QERR_INVALID_ARGUMENT),
        }
        Ok(0)
    })())
}

/// Overwrite the true plant state `[theta, alpha, theta_dot, alpha_dot]` (model units).
#[no_mangle]
pub unsafe extern "C" fn qube_emu_hil_set_state(card: *mut c_void, x: *const f64) -> TError {
    code((|| {
        let x = slice(x, 4)?;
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
        let x = slice_mut(x, 4)?;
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
