//! The QUBE-Servo 2 (or 3) over USB through Quanser's HIL library, loaded at run time.
//!
//! Sequence (`QUBE_HARDWARE.md` 1.1.3, Quanser's own examples and its Python QUBE library
//! `pal/products/qube.py`; every constant and its source in `hw/README.md`):
//! - **open**: `hil_open(board, id)` -> QUBE-Servo 3 only: `hil_set_card_specific_options(
//!   "pwm_en=0")` (analog output 0 drives the motor, not the PWM output) -> AO0 = 0 V ->
//!   encoders 0 and 1 set to 0 -> LED red (Disabled) -> DO0 as output, DO0 = 0 -> probe the
//!   HIL watchdog (expiration states AO0 = 0 V and DO0 = low, or DO0 = tri-state where the board
//!   answers -602 `QERR_DIGITAL_EXPIRATION_STATE_NOT_TRISTATE`) -> reader task on AI0, ENC0-1,
//!   DI0-2, OTHER 14000, buffer overflow mode OVERWRITE for hardware and SYNCHRONIZE for the
//!   virtual QUBE of Quanser Interactive Labs (an `@tcpip://` identifier), started on
//!   `HARDWARE_CLOCK_0` at the scenario's rate, infinite samples. The amplifier is *not*
//!   enabled by `open`: the spec's safety rules (2.2) allow enabling only after 0 V is written
//!   and the fault inputs read clear, which [`crate::safety::SafeDevice`] checks before calling
//!   `set_enable(true)`.
//! - **each cycle**: `read()` blocks in `hil_task_read(task, 1, ...)` until the QUBE's clock
//!   delivers the next sample, so the task paces the loop ([`QubeIo::paces_loop`] is true).
//!   After a stall the task buffer holds old samples, which `hil_task_read` hands back at once
//!   (it blocks only while fewer than the requested samples are queued): the backend then reads
//!   every queued sample in one `hil_task_read(task, n, ...)` and returns the newest, counting
//!   the ones it read past ([`QubeIo::skipped_samples`]). The overflow count is checked and the
//!   HIL watchdog reloaded; `write()` is one `hil_write_analog` (plus `hil_write_other` for the
//!   LED when it changes).
//! - **close, on every exit path**: AO0 = 0 -> LED red -> DO0 = 0 -> task stop -> task delete
//!   -> `hil_close`. [`Drop`] runs it, so an error return, a panic (unwinding; never build with
//!   `panic = "abort"`) or the runtime leaving its loop on its SIGINT/SIGTERM flag all close the
//!   board. Only `kill -9` skips it; then the HIL watchdog (where supported) stops the motor.

pub mod ffi;

use ffi::{buffer_mode, digital_state, qerr, HilLib, TBufferOverflowMode, TCard, TError, TTask};
use qube_plant::device::{DeviceError, QubeIo, RawSample};
use qube_plant::files::KeyError;
use serde::{Deserialize, Serialize};
use std::ffi::CString;
use std::time::{Duration, Instant};

/// Board types the backend accepts (Quanser's `card_type` strings).
pub const BOARDS: [&str; 2] = [QUBE_SERVO2, QUBE_SERVO3];
/// The QUBE-Servo 2 over USB.
pub const QUBE_SERVO2: &str = "qube_servo2_usb";
/// The QUBE-Servo 3 over USB.
pub const QUBE_SERVO3: &str = "qube_servo3_usb";
/// The card-specific options set on a QUBE-Servo 3 right after `hil_open`, as Quanser's Python
/// QUBE library does (`pal/products/qube.py`, the `boardSpecificOptions` default of its base
/// class): the PWM output stays off, so analog output 0 drives the motor. The QUBE-Servo 2 takes
/// no options.
pub const QS3_CARD_OPTIONS: &str = "pwm_en=0";

/// HIL backend settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HilConfig {
    /// Board type: `qube_servo2_usb` or `qube_servo3_usb`.
    pub board: String,
    /// Board identifier: `"0"` = first device. `<id>@<uri>` reaches a board through a HIL
    /// proxy, e.g. the virtual QUBE of Quanser Interactive Labs at
    /// `0@tcpip://localhost:18921?nagle='off'` (18920/18921: QS2 DC motor / pendulum,
    /// 18922/18923: QS3).
    pub identifier: String,
    /// The board is a simulated (virtual) QUBE: its reader task runs in the SYNCHRONIZE buffer
    /// mode, which hardware cards do not support. Default (unset): true for an `@tcpip://`
    /// identifier, as Quanser's library chooses; set `false` for a real QUBE behind a HIL proxy.
    pub virtual_plant: Option<bool>,
    /// After a stall, read every queued sample and act on the newest (OVERWRITE mode only).
    /// Off only for the emulated library's simulated clock, where nothing queues.
    pub catch_up: bool,
    /// Explicit library path, tried before `$QUANSER_HIL_LIB` and the default locations.
    pub library: Option<String>,
    /// Task buffer size in samples (default: one second's worth, like PAL).
    pub samples_in_buffer: Option<u32>,
    /// HIL watchdog timeout \[s\], used when the board supports the watchdog.
    pub watchdog_timeout_s: f64,
    /// More missed samples (OVERWRITE-mode overflows) than this makes `read` fail.
    pub max_overflows: u32,
}

impl Default for HilConfig {
    fn default() -> Self {
        Self {
            board: BOARDS[0].into(),
            identifier: "0".into(),
            virtual_plant: None,
            catch_up: true,
            library: None,
            samples_in_buffer: None,
            watchdog_timeout_s: 0.05,
            max_overflows: 10,
        }
    }
}

impl HilConfig {
    /// Check the settings (known board, ranges; the message names the key).
    pub fn validate(&self) -> Result<(), KeyError> {
        if !BOARDS.contains(&self.board.as_str()) {
            return Err(KeyError::new(
                "hil.board",
                format!("must be one of {BOARDS:?}, got `{}`", self.board),
            ));
        }
        if self.identifier.is_empty() || self.identifier.contains('\0') {
            return Err(KeyError::new(
                "hil.identifier",
                "must be a non-empty string",
            ));
        }
        if !(self.watchdog_timeout_s > 0.0 && self.watchdog_timeout_s <= 1.0) {
            return Err(KeyError::new(
                "hil.watchdog_timeout_s",
                format!(
                    "must be in (0, 1] s, got {}",
                    qube_plant::limits::short(self.watchdog_timeout_s)
                ),
            ));
        }
        if self.samples_in_buffer == Some(0) {
            return Err(KeyError::new("hil.samples_in_buffer", "must be > 0"));
        }
        Ok(())
    }

    /// Whether the board is a virtual QUBE (see [`HilConfig::virtual_plant`]).
    pub fn is_virtual(&self) -> bool {
        self.virtual_plant
            .unwrap_or_else(|| self.identifier.contains("@tcpip://"))
    }

    /// The reader task's buffer overflow mode: SYNCHRONIZE for a virtual QUBE, OVERWRITE for
    /// hardware (Quanser's `pal/products/qube.py`).
    pub fn overflow_mode(&self) -> TBufferOverflowMode {
        if self.is_virtual() {
            buffer_mode::SYNCHRONIZE
        } else {
            buffer_mode::OVERWRITE_ON_OVERFLOW
        }
    }

    /// The card-specific options set after `hil_open` (QUBE-Servo 3: [`QS3_CARD_OPTIONS`]).
    pub fn card_options(&self) -> Option<&'static str> {
        (self.board == QUBE_SERVO3).then_some(QS3_CARD_OPTIONS)
    }
}

/// The state DO0 (the amplifier enable) is given when the HIL watchdog expires.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DigitalExpiration {
    /// `DIGITAL_STATE_LOW`: the amplifier is disabled.
    Low,
    /// `DIGITAL_STATE_TRISTATE`: boards that answer -602 accept only this; AO0 = 0 V is then
    /// what stops the motor.
    Tristate,
}

/// What the start-up probe found out about the board's watchdog.
#[derive(Debug, Clone, PartialEq)]
pub enum WatchdogStatus {
    /// Supported with these expiration states (AO0 = 0 V and DO0 as given): started on
    /// enable, reloaded every cycle, stopped on disable.
    Supported(DigitalExpiration),
    /// The board refused (negative return); the host watchdog is the only one.
    Unsupported(String),
}

impl std::fmt::Display for WatchdogStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WatchdogStatus::Supported(d) => write!(
                f,
                "HIL watchdog armed on enable, expiration states AO0 = 0 V, DO0 = {}",
                match d {
                    DigitalExpiration::Low => "low",
                    DigitalExpiration::Tristate => "tri-state",
                }
            ),
            WatchdogStatus::Unsupported(why) => {
                write!(f, "HIL watchdog unsupported ({why}); host watchdog only")
            }
        }
    }
}

const AO: [u32; 1] = [0];
const AI: [u32; 1] = [0];
const DO: [u32; 1] = [0];
const ENC: [u32; 2] = [0, 1];
const DI: [u32; 3] = [0, 1, 2];
const TACH: [u32; 1] = [14000];
const LED: [u32; 3] = [11000, 11001, 11002];

/// A QUBE over Quanser's HIL library.
pub struct HilBackend {
    lib: HilLib,
    card: TCard,
    task: TTask,
    rate_hz: f64,
    max_overflows: u32,
    watchdog: WatchdogStatus,
    watchdog_timeout: f64,
    watchdog_running: bool,
    watchdog_expired: bool,
    enabled: bool,
    overflows: u32,
    samples: u64,
    overflow_mode: TBufferOverflowMode,
    card_options: Option<&'static str>,
    catch_up: Option<CatchUp>,
    skipped: u64,
    led: [f64; 3],
    name: String,
}

/// After a stall, `hil_task_read` returns queued samples without blocking. The HIL API has no
/// "samples available" call, but it documents that a read of `n` samples returns as soon as `n`
/// are in the buffer and never blocks longer than `n` periods. So the backend keeps the last
/// moment a read blocked (a sample had just been produced: the anchor), counts the samples the
/// task's clock has produced since, subtracts those read and those lost
/// (`hil_task_get_buffer_overflows`), and reads the rest in one call. The anchor is the moment
/// the read returned, never before the sample was produced, so the count rounds down: at worst
/// one old sample stays queued and is read past on the next tick. The first anchor is the
/// return of `hil_task_start`; a read re-anchors when nothing was queued and it blocked for a
/// quarter to five quarters of a period.
struct CatchUp {
    period: Duration,
    /// Time of the last read that blocked, samples read and overflows seen by then.
    anchor: Option<(Instant, u64, u32)>,
    ai: Vec<f64>,
    enc: Vec<i32>,
    di: Vec<u8>,
    oth: Vec<f64>,
}

// SAFETY: the card and task handles are plain handles into the HIL library, which has no
// thread affinity; a `HilBackend` is used from one thread at a time (`&mut self`, and
// `SafeDevice` serialises its watchdog thread behind a mutex).
unsafe impl Send for HilBackend {}

impl HilBackend {
    /// Load the library, open the board and start the hardware-clocked reader task at `rate_hz`.
    pub fn open(cfg: &HilConfig, rate_hz: f64) -> Result<Self, DeviceError> {
        cfg.validate()
            .map_err(|e| DeviceError::Open(e.to_string()))?;
        if !(rate_hz > 0.0 && rate_hz <= 10_000.0) {
            return Err(DeviceError::Open(format!(
                "rate must be in (0, 10000] Hz, got {rate_hz}"
            )));
        }
        let lib =
            HilLib::load(cfg.library.as_deref()).map_err(|e| DeviceError::Open(e.to_string()))?;
        let board =
            CString::new(cfg.board.as_str()).map_err(|e| DeviceError::Open(e.to_string()))?;
        let ident =
            CString::new(cfg.identifier.as_str()).map_err(|e| DeviceError::Open(e.to_string()))?;
        let mut card: TCard = std::ptr::null_mut();
        // SAFETY: valid C strings and an out-pointer.
        let r = unsafe { (lib.fns.open)(board.as_ptr(), ident.as_ptr(), &mut card) };
        if r < 0 {
            let hint = match r {
                qerr::BOARD_ALREADY_OPEN => {
                    ": another process has this board open (only one may); close it, or power-cycle the QUBE \
                     after a crash"
                }
                qerr::BOARD_NOT_FOUND => ": is the QUBE plugged in and powered, and the identifier right?",
                _ => "",
            };
            return Err(DeviceError::Open(format!(
                "hil_open(\"{}\", \"{}\") via {}: {}{hint}",
                cfg.board,
                cfg.identifier,
                lib.path().display(),
                lib.error_text(r)
            )));
        }
        let mut b = Self {
            lib,
            card,
            task: std::ptr::null_mut(),
            rate_hz,
            max_overflows: cfg.max_overflows,
            watchdog: WatchdogStatus::Unsupported("not probed".into()),
            watchdog_timeout: cfg.watchdog_timeout_s,
            watchdog_running: false,
            watchdog_expired: false,
            enabled: false,
            overflows: 0,
            samples: 0,
            overflow_mode: cfg.overflow_mode(),
            card_options: cfg.card_options(),
            catch_up: None,
            skipped: 0,
            led: [1.0, 0.0, 0.0],
            name: format!("hil:{}", cfg.board),
        };
        // From here on, an early return drops `b`, which runs the close sequence.
        if let Some(o) = b.card_options {
            let opts = CString::new(o).map_err(|e| DeviceError::Open(e.to_string()))?;
            // SAFETY: a valid C string and its length (`options_size` may be the exact length).
            let r =
                unsafe { (b.lib.fns.set_card_specific_options)(b.card, opts.as_ptr(), o.len()) };
            b.ck(r, &format!("hil_set_card_specific_options(\"{o}\")"))?;
        }
        b.ck(b.ao(0.0), "hil_write_analog(AO0 = 0)")?;
        b.ck(
            unsafe { (b.lib.fns.set_encoder_counts)(b.card, ENC.as_ptr(), 2, [0i32; 2].as_ptr()) },
            "hil_set_encoder_counts",
        )?;
        let r = b.write_led([1.0, 0.0, 0.0]);
        b.ck(r, "hil_write_other(LED)")?;
        let r = unsafe {
            (b.lib.fns.set_digital_directions)(b.card, std::ptr::null(), 0, DO.as_ptr(), 1)
        };
        if r < 0 && r != qerr::NOT_SUPPORTED && r != qerr::FUNCTION_NOT_SUPPORTED {
            b.ck(r, "hil_set_digital_directions")?;
        }
        b.ck(b.do0(false), "hil_write_digital(DO0 = 0)")?;
        b.watchdog = b.probe_watchdog();
        // Start-up only (not the hot path): the operator should know which watchdog is active
        // and what it does on expiry.
        eprintln!("qube-hw: {}: {}", cfg.board, b.watchdog);
        let n_buf = cfg
            .samples_in_buffer
            .unwrap_or((rate_hz.ceil() as u32).max(1));
        let mut task: TTask = std::ptr::null_mut();
        let r = unsafe {
            (b.lib.fns.task_create_reader)(
                b.card,
                n_buf,
                AI.as_ptr(),
                1,
                ENC.as_ptr(),
                2,
                DI.as_ptr(),
                3,
                TACH.as_ptr(),
                1,
                &mut task,
            )
        };
        b.ck(r, "hil_task_create_reader")?;
        b.task = task;
        let mode_name = match b.overflow_mode {
            buffer_mode::SYNCHRONIZE => "SYNCHRONIZE (virtual QUBE)",
            _ => "OVERWRITE",
        };
        b.ck(
            unsafe { (b.lib.fns.task_set_buffer_overflow_mode)(b.task, b.overflow_mode) },
            &format!("hil_task_set_buffer_overflow_mode({mode_name})"),
        )?;
        if cfg.catch_up && b.overflow_mode == buffer_mode::OVERWRITE_ON_OVERFLOW {
            // Preallocated here: the tick never allocates.
            let n = n_buf as usize;
            b.catch_up = Some(CatchUp {
                period: Duration::from_secs_f64(1.0 / rate_hz),
                anchor: None,
                ai: vec![0.0; n * AI.len()],
                enc: vec![0; n * ENC.len()],
                di: vec![0; n * DI.len()],
                oth: vec![0.0; n * TACH.len()],
            });
        }
        b.ck(
            unsafe {
                (b.lib.fns.task_start)(b.task, ffi::HARDWARE_CLOCK_0, rate_hz, ffi::INFINITE)
            },
            "hil_task_start",
        )?;
        if let Some(c) = b.catch_up.as_mut() {
            // The first anchor: the task's clock started no later than now.
            c.anchor = Some((Instant::now(), 0, 0));
        }
        Ok(b)
    }

    fn ck(&self, r: TError, what: &str) -> Result<(), DeviceError> {
        if r < 0 {
            Err(DeviceError::Open(format!(
                "{what}: {}",
                self.lib.error_text(r)
            )))
        } else {
            Ok(())
        }
    }

    fn ao(&self, v: f64) -> TError {
        unsafe { (self.lib.fns.write_analog)(self.card, AO.as_ptr(), 1, [v].as_ptr()) }
    }

    fn do0(&self, on: bool) -> TError {
        unsafe { (self.lib.fns.write_digital)(self.card, DO.as_ptr(), 1, [on as u8].as_ptr()) }
    }

    fn write_led(&mut self, rgb: [f64; 3]) -> TError {
        self.led = rgb;
        unsafe { (self.lib.fns.write_other)(self.card, LED.as_ptr(), 3, rgb.as_ptr()) }
    }

    /// Set the expiration states (AO0 = 0 V; DO0 = low, or tri-state where the board answers
    /// -602 `QERR_DIGITAL_EXPIRATION_STATE_NOT_TRISTATE`: `hil.h` says some boards may only
    /// tri-state their digital outputs on expiry), then start and stop the watchdog.
    fn probe_watchdog(&mut self) -> WatchdogStatus {
        let f = &self.lib.fns;
        // SAFETY (all calls): channel and value arrays of the given lengths.
        let r = unsafe {
            (f.watchdog_set_analog_expiration_state)(self.card, AO.as_ptr(), 1, [0.0].as_ptr())
        };
        if r < 0 {
            return WatchdogStatus::Unsupported(format!(
                "hil_watchdog_set_analog_expiration_state(AO0 = 0 V): {}",
                self.lib.error_text(r)
            ));
        }
        let set_do = |state| unsafe {
            (f.watchdog_set_digital_expiration_state)(self.card, DO.as_ptr(), 1, [state].as_ptr())
        };
        let mut digital = DigitalExpiration::Low;
        let mut r = set_do(digital_state::LOW);
        if r == qerr::DIGITAL_EXPIRATION_STATE_NOT_TRISTATE {
            digital = DigitalExpiration::Tristate;
            r = set_do(digital_state::TRISTATE);
        }
        if r < 0 {
            return WatchdogStatus::Unsupported(format!(
                "hil_watchdog_set_digital_expiration_state(DO0 = {}): {}",
                match digital {
                    DigitalExpiration::Low => "low",
                    DigitalExpiration::Tristate => "tri-state, after -602 for low",
                },
                self.lib.error_text(r)
            ));
        }
        let r = unsafe { (f.watchdog_start)(self.card, self.watchdog_timeout) };
        if r < 0 {
            return WatchdogStatus::Unsupported(format!(
                "hil_watchdog_start: {}",
                self.lib.error_text(r)
            ));
        }
        unsafe { (f.watchdog_stop)(self.card) };
        WatchdogStatus::Supported(digital)
    }

    /// The watchdog probe's result.
    pub fn watchdog(&self) -> &WatchdogStatus {
        &self.watchdog
    }

    /// Samples missed so far (OVERWRITE-mode overflows).
    pub fn overflows(&self) -> u32 {
        self.overflows
    }

    /// The reader task's buffer overflow mode (`ffi::buffer_mode`).
    pub fn overflow_mode(&self) -> TBufferOverflowMode {
        self.overflow_mode
    }

    /// The card-specific options set after open (QUBE-Servo 3), if any.
    pub fn card_options(&self) -> Option<&'static str> {
        self.card_options
    }

    /// Whether the amplifier is enabled (DO0 = 1).
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Samples read so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Where the HIL library was loaded from.
    pub fn library_path(&self) -> &std::path::Path {
        self.lib.path()
    }

    /// After the one-sample read that took `took` and returned at `t1`: read past the samples
    /// queued behind it, or re-anchor when none are and it blocked (see [`CatchUp`]); the
    /// newest sample replaces the one in the buffers.
    #[allow(clippy::too_many_arguments)]
    fn catch_up_on(
        &mut self,
        c: &mut CatchUp,
        took: Duration,
        t1: Instant,
        ai: &mut [f64; 1],
        enc: &mut [i32; 2],
        di: &mut [u8; 3],
        oth: &mut [f64; 1],
    ) -> Result<(), DeviceError> {
        // Samples the task's clock has produced since the anchor, less those read and lost.
        let queued = c.anchor.map_or(0, |(ta, na, oa)| {
            let produced = na + (t1.duration_since(ta).as_secs_f64() * self.rate_hz) as u64;
            let lost = self.overflows.saturating_sub(oa) as u64;
            produced.saturating_sub(self.samples + lost)
        });
        let cap = (c.ai.len() / AI.len()) as u64;
        let queued = queued.min(cap);
        if queued == 0 {
            // Nothing queued. If the read blocked, the sample was produced just now: the new
            // anchor. Not after a read that took much longer than a period (the thread was
            // descheduled inside it, or the library was slow, so "now" is late): the previous
            // anchor stays, the clocks' drift over a run being far below a sample.
            if took >= c.period / 4 && took <= c.period * 5 / 4 {
                c.anchor = Some((t1, self.samples, self.overflows));
            }
            return Ok(());
        }
        // SAFETY: the scratch buffers hold `cap` >= queued samples of every channel.
        let r = unsafe {
            (self.lib.fns.task_read)(
                self.task,
                queued as u32,
                c.ai.as_mut_ptr(),
                c.enc.as_mut_ptr(),
                c.di.as_mut_ptr(),
                c.oth.as_mut_ptr(),
            )
        };
        if r < 0 {
            return Err(DeviceError::Read(
                self.err_text("hil_task_read (queued samples)", r),
            ));
        }
        let got = (r as usize).min(queued as usize);
        if got > 0 {
            // Samples are stored sample-major: the newest is the last group.
            let k = got - 1;
            ai.copy_from_slice(&c.ai[k * AI.len()..(k + 1) * AI.len()]);
            enc.copy_from_slice(&c.enc[k * ENC.len()..(k + 1) * ENC.len()]);
            di.copy_from_slice(&c.di[k * DI.len()..(k + 1) * DI.len()]);
            oth.copy_from_slice(&c.oth[k * TACH.len()..(k + 1) * TACH.len()]);
            self.samples += got as u64;
            self.skipped += got as u64;
        }
        self.check_overflows()
    }

    /// Update the overflow count; more than `max_overflows` fails the read.
    fn check_overflows(&mut self) -> Result<(), DeviceError> {
        let ov = unsafe { (self.lib.fns.task_get_buffer_overflows)(self.task) };
        if ov >= 0 {
            self.overflows = ov as u32;
            if self.overflows > self.max_overflows {
                return Err(DeviceError::Read(format!(
                    "{} samples missed (task buffer overflows > {}): the loop is too slow for {} Hz",
                    self.overflows, self.max_overflows, self.rate_hz
                )));
            }
        }
        Ok(())
    }

    fn err_text(&self, what: &str, r: TError) -> String {
        format!("{what}: {}", self.lib.error_text(r))
    }

    /// After an expiry the board blocks output access until `hil_watchdog_clear`.
    fn clear_expired_watchdog(&mut self) {
        if self.watchdog_expired {
            unsafe { (self.lib.fns.watchdog_clear)(self.card) };
            self.watchdog_expired = false;
        }
    }

    /// The close sequence; idempotent. Drop calls it.
    pub fn close(&mut self) {
        if self.card.is_null() {
            return;
        }
        self.safe_stop();
        let f = &self.lib.fns;
        unsafe {
            if !self.task.is_null() {
                (f.task_stop)(self.task);
                (f.task_delete)(self.task);
                self.task = std::ptr::null_mut();
            }
            (f.close)(self.card);
        }
        self.card = std::ptr::null_mut();
    }
}

impl QubeIo for HilBackend {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        if self.card.is_null() {
            return Err(DeviceError::Read("board is closed".into()));
        }
        let mut ai = [0.0f64; 1];
        let mut enc = [0i32; 2];
        let mut di = [0u8; 3];
        let mut oth = [0.0f64; 1];
        let t0 = Instant::now();
        // SAFETY: buffers sized for one sample of the channels the task was created with.
        let r = unsafe {
            (self.lib.fns.task_read)(
                self.task,
                1,
                ai.as_mut_ptr(),
                enc.as_mut_ptr(),
                di.as_mut_ptr(),
                oth.as_mut_ptr(),
            )
        };
        let t1 = Instant::now();
        if r < 0 {
            return Err(DeviceError::Read(self.err_text("hil_task_read", r)));
        }
        if r == 0 {
            // hil.h: fewer samples than requested (here none) when the task has stopped.
            return Err(DeviceError::Read(
                "hil_task_read returned no sample: the reader task has stopped".into(),
            ));
        }
        self.samples += 1;
        self.check_overflows()?;
        if let Some(mut c) = self.catch_up.take() {
            let r = self.catch_up_on(
                &mut c,
                t1.duration_since(t0),
                t1,
                &mut ai,
                &mut enc,
                &mut di,
                &mut oth,
            );
            self.catch_up = Some(c);
            r?;
        }
        if self.watchdog_running {
            let r = unsafe { (self.lib.fns.watchdog_reload)(self.card) };
            if r == 0 {
                // The board applied its expiration states; access stays blocked until cleared.
                self.watchdog_running = false;
                self.watchdog_expired = true;
                self.enabled = false;
                return Err(DeviceError::Read(format!(
                    "HIL watchdog expired: the board has applied its expiration states ({})",
                    self.watchdog
                )));
            } else if r < 0 {
                return Err(DeviceError::Read(self.err_text("hil_watchdog_reload", r)));
            }
        }
        Ok(RawSample {
            enc0: enc[0],
            enc1: enc[1],
            tach0_cps: Some(oth[0]),
            current_a: ai[0],
            amp_fault: di[0] != 0,
            stall_detected: di[1] != 0,
            stall_error: di[2] != 0,
            // The sample's index on the task's clock: read plus lost.
            t_hw: Some((self.samples + self.overflows as u64) as f64 / self.rate_hz),
        })
    }

    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        if self.card.is_null() {
            return Err(DeviceError::Write("board is closed".into()));
        }
        if !v_raw.is_finite() {
            self.ao(0.0);
            return Err(DeviceError::Write(format!(
                "non-finite command {v_raw}; 0 V written"
            )));
        }
        let r = self.ao(v_raw.clamp(-15.0, 15.0));
        if r < 0 {
            return Err(DeviceError::Write(self.err_text("hil_write_analog", r)));
        }
        if let Some(l) = led {
            let rgb = l.map(|x| {
                if x.is_finite() {
                    x.clamp(0.0, 1.0) as f64
                } else {
                    0.0
                }
            });
            if rgb != self.led {
                let r = self.write_led(rgb);
                if r < 0 {
                    return Err(DeviceError::Write(self.err_text("hil_write_other(LED)", r)));
                }
            }
        }
        Ok(())
    }

    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        if self.card.is_null() {
            return Err(DeviceError::Write("board is closed".into()));
        }
        self.clear_expired_watchdog();
        // Disabling writes 0 V too; enabling writes 0 V first.
        let r = self.ao(0.0);
        if r < 0 {
            return Err(DeviceError::Write(
                self.err_text("hil_write_analog(AO0 = 0)", r),
            ));
        }
        let f = &self.lib.fns;
        if on && matches!(self.watchdog, WatchdogStatus::Supported(_)) && !self.watchdog_running {
            unsafe { (f.watchdog_clear)(self.card) };
            let r = unsafe { (f.watchdog_start)(self.card, self.watchdog_timeout) };
            if r < 0 {
                return Err(DeviceError::Write(self.err_text("hil_watchdog_start", r)));
            }
            self.watchdog_running = true;
        }
        let r = self.do0(on);
        if r < 0 {
            return Err(DeviceError::Write(
                self.err_text("hil_write_digital(DO0)", r),
            ));
        }
        if !on && self.watchdog_running {
            unsafe { (self.lib.fns.watchdog_stop)(self.card) };
            self.watchdog_running = false;
        }
        self.enabled = on;
        Ok(())
    }

    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        let ch: Vec<u32> = [(arm, 0u32), (pendulum, 1)]
            .iter()
            .filter(|c| c.0)
            .map(|c| c.1)
            .collect();
        if ch.is_empty() {
            return Ok(());
        }
        let zeros = [0i32; 2];
        let r = unsafe {
            (self.lib.fns.set_encoder_counts)(
                self.card,
                ch.as_ptr(),
                ch.len() as u32,
                zeros.as_ptr(),
            )
        };
        if r < 0 {
            return Err(DeviceError::Write(
                self.err_text("hil_set_encoder_counts", r),
            ));
        }
        Ok(())
    }

    fn safe_stop(&mut self) {
        if self.card.is_null() {
            return;
        }
        self.clear_expired_watchdog();
        // AO0 = 0 -> LED red -> DO0 = 0; errors ignored: this must never fail.
        self.ao(0.0);
        self.write_led([1.0, 0.0, 0.0]);
        self.do0(false);
        if self.watchdog_running {
            unsafe { (self.lib.fns.watchdog_stop)(self.card) };
            self.watchdog_running = false;
        }
        self.enabled = false;
    }

    fn paces_loop(&self) -> bool {
        true
    }

    fn skipped_samples(&self) -> u64 {
        self.skipped
    }

    fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for HilBackend {
    fn drop(&mut self) {
        self.close();
    }
}
