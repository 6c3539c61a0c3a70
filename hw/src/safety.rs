//! The driver's safety state machine (`QUBE_HARDWARE.md` section 2), device-side and below
//! every controller: [`SafeDevice`] wraps any [`QubeIo`] and is a [`QubeIo`] itself, so the
//! runtime can use it transparently.
//!
//! | State | Amplifier | Command | LED |
//! |---|---|---|---|
//! | Disabled | off | 0 | red |
//! | Calibrating | off | 0 | white |
//! | Armed | on | 0 (or what the caller writes) | amber |
//! | SwingUp | on | clamped | blue |
//! | Balance | on | clamped | green |
//! | Fault (latched) | off | 0 | red blinking at `blink_hz` (in software, on each write) |
//!
//! Rules, each with a test in `hw/tests/hw/safety.rs`:
//! - enable ([`SafeDevice::arm`]) only from Disabled, after 0 V is written and a fresh sample
//!   shows all fault inputs clear;
//! - every command is clamped to `+-vsat` (default 10 V, never above 15 V, validated);
//! - a NaN or infinite command writes 0 V and latches Fault;
//! - `|theta| > theta_trip_deg` (default 120 deg from the calibrated centre) writes 0 V and
//!   latches Fault;
//! - stall detected: the command is cut to 0 V while it is asserted and a warning is counted;
//!   stall error or amplifier fault: Fault;
//! - a read or write error from the device: Fault;
//! - encoder/tachometer disagreement: while the amplifier is on and the device reports a
//!   tachometer, the arm angle integrated from the tachometer is compared with the encoder's
//!   (a leaky accumulator of the per-tick difference, time constant `tach_check_tau_s`); more
//!   than `tach_check_deg` apart latches Fault. A frozen or slipping arm encoder otherwise
//!   defeats the travel trip (the campaign `stuck_arm_encoder` shows it), since the trip reads
//!   the very encoder that froze. The tachometer of the QUBE-Servo 2 is derived from the same
//!   encoder's pulses, so this catches a stale or wrong *count* (driver, zeroing, overflow,
//!   transport), not a dead encoder disc, which stops both;
//! - host watchdog: a thread calls the device's `safe_stop` when no write arrived for
//!   `watchdog_ticks` periods (default 5 x 2 ms) while the amplifier is on, and Fault latches;
//! - start-up: [`SafeDevice::calibrate`] zeroes the encoders only when both moved less than
//!   `stable_counts` over `stable_window_s` (the SPI ID is checked by the SPI backend on open
//!   and on every frame);
//! - Fault latches until an explicit [`SafeDevice::reset`].
//!
//! The host watchdog needs to reach the device from another thread, so the device sits behind
//! a `std::sync::Mutex`. The loop takes it once per call; uncontended, that is one atomic
//! compare-and-swap (no syscall, no allocation), and it is contended only when the watchdog
//! actually fires.

use qube_plant::device::{DeviceError, EncoderTachCheck, QubeIo, RawSample, SignMap};
use qube_plant::files::KeyError;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Hard ceiling of the voltage limit: the amplifier's maximum.
pub const V_CEILING: f64 = 15.0;

/// Safety settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Command clamp \[V\] (model and raw volts alike), in (0, 15]: TOML `vsat`, the key of
    /// the host's `[safety]` too. `v_limit`, this table's name for it before one schema,
    /// is still read (deprecated).
    #[serde(alias = "v_limit")]
    pub vsat: f64,
    /// Arm-travel trip \[deg\] from the calibrated centre, in (0, 180].
    pub theta_trip_deg: f64,
    /// Control period \[s\] (the watchdog and the blink count in periods).
    pub period_s: f64,
    /// Host watchdog: periods without a write before `safe_stop`.
    pub watchdog_ticks: u32,
    /// Run the host watchdog thread.
    pub host_watchdog: bool,
    /// Encoders must change by fewer counts than this over `stable_window_s` before zeroing.
    pub stable_counts: i32,
    /// Stability window \[s\].
    pub stable_window_s: f64,
    /// Fault LED blink rate \[Hz\].
    pub blink_hz: f64,
    /// Encoder/tachometer disagreement that latches Fault \[deg\]; 0 turns the check off.
    /// The default leaves room for the tachometer's own filter lag (about
    /// `omega * lag`, ~11 deg at 20 rad/s with 10 ms) while a frozen encoder under an arm
    /// moving at 5 rad/s trips within about 0.11 s.
    pub tach_check_deg: f64,
    /// Time constant of the disagreement accumulator's leak \[s\]: it forgets slow tachometer
    /// scale and bias errors. A frozen encoder settles at `omega * tau`, so with the defaults
    /// any sustained arm speed above ~1 rad/s trips.
    pub tach_check_tau_s: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            vsat: 10.0,
            theta_trip_deg: 120.0,
            period_s: 0.002,
            watchdog_ticks: 5,
            host_watchdog: true,
            stable_counts: 2,
            stable_window_s: 0.5,
            blink_hz: 2.0,
            tach_check_deg: 30.0,
            tach_check_tau_s: 0.5,
        }
    }
}

impl SafetyConfig {
    /// Check every field; the error names the key.
    pub fn validate(&self) -> Result<(), KeyError> {
        if !(self.vsat > 0.0 && self.vsat <= V_CEILING) {
            return Err(KeyError::new(
                "safety.vsat",
                format!(
                    "must be in (0, {V_CEILING}] V, got {}",
                    qube_plant::limits::short(self.vsat)
                ),
            ));
        }
        if !(self.theta_trip_deg > 0.0 && self.theta_trip_deg <= 180.0) {
            return Err(KeyError::new(
                "safety.theta_trip_deg",
                format!(
                    "must be in (0, 180], got {}",
                    qube_plant::limits::short(self.theta_trip_deg)
                ),
            ));
        }
        if !(self.period_s > 0.0 && self.period_s <= 0.1) {
            return Err(KeyError::new(
                "safety.period_s",
                format!(
                    "must be in (0, 0.1] s, got {}",
                    qube_plant::limits::short(self.period_s)
                ),
            ));
        }
        if self.watchdog_ticks == 0 {
            return Err(KeyError::new("safety.watchdog_ticks", "must be >= 1"));
        }
        if self.stable_counts < 1 {
            return Err(KeyError::new(
                "safety.stable_counts",
                format!("must be >= 1, got {}", self.stable_counts),
            ));
        }
        if !(self.stable_window_s >= self.period_s && self.stable_window_s <= 10.0) {
            return Err(KeyError::new(
                "safety.stable_window_s",
                format!(
                    "must be in [period_s, 10] s, got {}",
                    qube_plant::limits::short(self.stable_window_s)
                ),
            ));
        }
        if !(self.blink_hz > 0.0 && self.blink_hz.is_finite()) {
            return Err(KeyError::new(
                "safety.blink_hz",
                format!(
                    "must be > 0, got {}",
                    qube_plant::limits::short(self.blink_hz)
                ),
            ));
        }
        if !(self.tach_check_deg >= 0.0 && self.tach_check_deg <= 180.0) {
            return Err(KeyError::new(
                "safety.tach_check_deg",
                format!(
                    "must be in [0, 180] (0 = off), got {}",
                    qube_plant::limits::short(self.tach_check_deg)
                ),
            ));
        }
        if !(self.tach_check_tau_s >= self.period_s && self.tach_check_tau_s <= 60.0) {
            return Err(KeyError::new(
                "safety.tach_check_tau_s",
                format!(
                    "must be in [period_s, 60] s, got {}",
                    qube_plant::limits::short(self.tach_check_tau_s)
                ),
            ));
        }
        Ok(())
    }
}

/// The driver states of the spec.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SafeState {
    /// Amplifier off, 0 V; the only state [`SafeDevice::arm`] starts from (red LED).
    Disabled,
    /// Amplifier off, zeroing the encoders on a still rig (white LED).
    Calibrating,
    /// Amplifier on, commands passed through clamped (amber LED).
    Armed,
    /// Amplifier on, swinging up (blue LED).
    SwingUp,
    /// Amplifier on, balancing (green LED).
    Balance,
    /// Latched: amplifier off, 0 V, red LED blinking; only a reset leaves it.
    Fault,
}

impl SafeState {
    /// Whether the amplifier is on in this state.
    pub fn enabled(self) -> bool {
        matches!(
            self,
            SafeState::Armed | SafeState::SwingUp | SafeState::Balance
        )
    }

    /// The LED colour (Fault: the "on" phase of the blink).
    pub fn led(self) -> [f32; 3] {
        match self {
            SafeState::Disabled | SafeState::Fault => [1.0, 0.0, 0.0],
            SafeState::Calibrating => [1.0, 1.0, 1.0],
            SafeState::Armed => [1.0, 0.5, 0.0],
            SafeState::SwingUp => [0.0, 0.0, 1.0],
            SafeState::Balance => [0.0, 1.0, 0.0],
        }
    }
}

/// Why Fault latched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FaultCause {
    /// `theta_deg` is the signed arm angle (the message prints its magnitude after `|theta|`).
    #[error("arm travel: theta = {theta_deg:+.1} deg, |theta| > {limit_deg:.1} deg")]
    ArmTravel {
        /// Signed arm angle \[deg\].
        theta_deg: f64,
        /// The trip angle \[deg\].
        limit_deg: f64,
    },
    /// A NaN or infinite command.
    #[error("non-finite command {0}")]
    NonFiniteCommand(f64),
    /// The QUBE reported a stall error and disabled its amplifier.
    #[error("stall error (stalled above 5 V for ~3 s; the QUBE disabled its amplifier)")]
    StallError,
    /// The amplifier reported a fault.
    #[error("amplifier fault (over-temperature shutdown)")]
    AmpFault,
    /// No command reached the device within the watchdog's timeout \[ms\].
    #[error("host watchdog: no command for more than {0} ms")]
    Watchdog(f64),
    /// The device reported an error (read or write failed).
    #[error("device: {0}")]
    Device(String),
    #[error(
        "arm encoder and tachometer disagree by {disagreement_deg:.1} deg (limit {limit_deg:.1} deg): \
         the encoder may be frozen or miscounting"
    )]
    /// The arm encoder and the integrated tachometer disagree.
    EncoderTachMismatch {
        /// How far apart they are \[deg\].
        disagreement_deg: f64,
        /// The limit \[deg\].
        limit_deg: f64,
    },
}

/// What [`SafeDevice::calibrate`] saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// Spread (max - min) of the arm encoder over the window \[counts\].
    pub arm_spread: i32,
    /// Spread of the pendulum encoder \[counts\].
    pub pendulum_spread: i32,
    /// Samples in the calibration window.
    pub samples: usize,
}

struct Shared<D> {
    dev: Mutex<D>,
    t0: Instant,
    last_write_ns: AtomicU64,
    armed: AtomicBool,
    tripped: AtomicBool,
    stop: AtomicBool,
}

impl<D> Shared<D> {
    fn lock(&self) -> MutexGuard<'_, D> {
        self.dev.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn now_ns(&self) -> u64 {
        self.t0.elapsed().as_nanos() as u64
    }
}

/// A [`QubeIo`] device behind the safety state machine.
pub struct SafeDevice<D: QubeIo + 'static> {
    sh: Arc<Shared<D>>,
    cfg: SafetyConfig,
    sign: SignMap,
    state: SafeState,
    fault: Option<FaultCause>,
    stall_cut: bool,
    stall_warnings: u64,
    ticks: u64,
    last_applied: f64,
    last_sample: Option<RawSample>,
    skipped: u64,
    theta_trip: f64,
    tach: EncoderTachCheck,
    name: String,
    paces: bool,
    wd: Option<JoinHandle<()>>,
}

impl<D: QubeIo + 'static> SafeDevice<D> {
    /// Wrap `dev`: validate the settings, write 0 V, disable the amplifier, LED red, and start
    /// the host watchdog thread (when configured).
    pub fn new(mut dev: D, cfg: SafetyConfig, sign: SignMap) -> Result<Self, DeviceError> {
        cfg.validate()
            .map_err(|e| DeviceError::Check(e.to_string()))?;
        sign.validate()
            .map_err(|e| DeviceError::Check(e.to_string()))?;
        dev.write(0.0, Some(SafeState::Disabled.led()))?;
        dev.set_enable(false)?;
        let name = format!("safe({})", dev.name());
        let paces = dev.paces_loop();
        let sh = Arc::new(Shared {
            dev: Mutex::new(dev),
            t0: Instant::now(),
            last_write_ns: AtomicU64::new(0),
            armed: AtomicBool::new(false),
            tripped: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let wd = if cfg.host_watchdog {
            let s = Arc::clone(&sh);
            let limit_ns = (cfg.watchdog_ticks as f64 * cfg.period_s * 1e9) as u64;
            let poll = Duration::from_secs_f64((cfg.period_s / 2.0).max(2e-4));
            Some(
                std::thread::Builder::new()
                    .name("qube-host-watchdog".into())
                    .spawn(move || {
                        while !s.stop.load(Ordering::Acquire) {
                            std::thread::sleep(poll);
                            if s.armed.load(Ordering::Acquire)
                                && s.now_ns()
                                    .saturating_sub(s.last_write_ns.load(Ordering::Acquire))
                                    > limit_ns
                            {
                                let mut d = s.lock();
                                // Re-check under the lock: the loop may have just written or disarmed.
                                if s.armed.load(Ordering::Acquire)
                                    && s.now_ns()
                                        .saturating_sub(s.last_write_ns.load(Ordering::Acquire))
                                        > limit_ns
                                {
                                    d.safe_stop();
                                    s.armed.store(false, Ordering::Release);
                                    s.tripped.store(true, Ordering::Release);
                                }
                            }
                        }
                    })
                    .map_err(|e| {
                        DeviceError::Open(format!("cannot start the host watchdog: {e}"))
                    })?,
            )
        } else {
            None
        };
        Ok(Self {
            sh,
            theta_trip: cfg.theta_trip_deg.to_radians(),
            tach: EncoderTachCheck::new(cfg.tach_check_deg, cfg.tach_check_tau_s, cfg.period_s),
            cfg,
            sign,
            state: SafeState::Disabled,
            fault: None,
            stall_cut: false,
            stall_warnings: 0,
            ticks: 0,
            last_applied: 0.0,
            last_sample: None,
            skipped: 0,
            name,
            paces,
            wd,
        })
    }

    /// The current state.
    pub fn state(&self) -> SafeState {
        self.state
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<&FaultCause> {
        self.fault.as_ref()
    }

    /// Rising edges of "stall detected" seen so far.
    pub fn stall_warnings(&self) -> u64 {
        self.stall_warnings
    }

    /// The raw voltage last sent to the device (after clamp and cuts).
    pub fn last_applied(&self) -> f64 {
        self.last_applied
    }

    /// The limits.
    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// The raw-to-model conventions.
    pub fn sign(&self) -> &SignMap {
        &self.sign
    }

    /// Run `f` on the wrapped device (tests; backend-specific queries such as HIL overflows).
    pub fn with_device<R>(&self, f: impl FnOnce(&mut D) -> R) -> R {
        f(&mut self.sh.lock())
    }

    fn check_watchdog(&mut self) {
        if self.sh.tripped.swap(false, Ordering::AcqRel) {
            let ms = self.cfg.watchdog_ticks as f64 * self.cfg.period_s * 1e3;
            self.state = SafeState::Fault;
            self.fault.get_or_insert(FaultCause::Watchdog(ms));
        }
    }

    /// Latch Fault: 0 V, amplifier off, LED red.
    fn trip(&mut self, d: &mut D, cause: FaultCause) {
        self.sh.armed.store(false, Ordering::Release);
        d.safe_stop();
        self.last_applied = 0.0;
        self.state = SafeState::Fault;
        if self.fault.is_none() {
            self.fault = Some(cause);
        }
    }

    fn not_in(&self, op: &str) -> DeviceError {
        match &self.fault {
            Some(f) if self.state == SafeState::Fault => {
                DeviceError::Check(format!("{op}: Fault latched ({f}); call reset()"))
            }
            _ => DeviceError::Check(format!("{op}: not allowed in state {:?}", self.state)),
        }
    }

    /// Start-up check and zeroing: LED white, read for `stable_window_s` (writing 0 V each
    /// tick; sleeping one period per tick when the device does not pace the loop), and zero
    /// both encoders only if each moved less than `stable_counts`. Allowed from Disabled.
    pub fn calibrate(&mut self) -> Result<Calibration, DeviceError> {
        self.check_watchdog();
        if self.state != SafeState::Disabled {
            return Err(self.not_in("calibrate"));
        }
        self.state = SafeState::Calibrating;
        let n = (self.cfg.stable_window_s / self.cfg.period_s)
            .ceil()
            .max(1.0) as usize;
        let (mut lo, mut hi) = ([i32::MAX; 2], [i32::MIN; 2]);
        let sh = Arc::clone(&self.sh);
        let mut d = sh.lock();
        let res = (|| {
            for _ in 0..n {
                let s = d.read()?;
                for (i, e) in [s.enc0, s.enc1].into_iter().enumerate() {
                    lo[i] = lo[i].min(e);
                    hi[i] = hi[i].max(e);
                }
                d.write(0.0, Some(SafeState::Calibrating.led()))?;
                if !self.paces {
                    std::thread::sleep(Duration::from_secs_f64(self.cfg.period_s));
                }
            }
            Ok::<_, DeviceError>(())
        })();
        self.state = SafeState::Disabled;
        if let Err(e) = res {
            self.trip(&mut d, FaultCause::Device(e.to_string()));
            return Err(e);
        }
        let cal = Calibration {
            arm_spread: hi[0] - lo[0],
            pendulum_spread: hi[1] - lo[1],
            samples: n,
        };
        d.write(0.0, Some(SafeState::Disabled.led()))?;
        if cal.arm_spread >= self.cfg.stable_counts || cal.pendulum_spread >= self.cfg.stable_counts
        {
            return Err(DeviceError::Check(format!(
                "encoders not still before zeroing: arm moved {} counts, pendulum {} counts over {} s (limit < {}); \
                 let the pendulum hang still and keep hands off the arm",
                cal.arm_spread, cal.pendulum_spread, self.cfg.stable_window_s, self.cfg.stable_counts
            )));
        }
        d.zero_encoders(true, true)?;
        Ok(cal)
    }

    /// Enable the amplifier: from Disabled only, after writing 0 V and reading a sample whose
    /// fault inputs are all clear. Enters Armed (LED amber) and arms the host watchdog.
    pub fn arm(&mut self) -> Result<(), DeviceError> {
        self.check_watchdog();
        if self.state != SafeState::Disabled {
            return Err(self.not_in("arm"));
        }
        let sh = Arc::clone(&self.sh);
        let mut d = sh.lock();
        d.write(0.0, Some(SafeState::Disabled.led()))?;
        let s = match d.read() {
            Ok(s) => s,
            Err(e) => {
                self.trip(&mut d, FaultCause::Device(e.to_string()));
                return Err(e);
            }
        };
        if let Some(cause) = Self::fault_inputs(&s) {
            let msg = format!("arm: fault input asserted ({cause})");
            self.trip(&mut d, cause);
            return Err(DeviceError::Check(msg));
        }
        if let Err(e) = d.set_enable(true) {
            self.trip(&mut d, FaultCause::Device(e.to_string()));
            return Err(e);
        }
        d.write(0.0, Some(SafeState::Armed.led()))?;
        self.state = SafeState::Armed;
        self.last_applied = 0.0;
        self.sh
            .last_write_ns
            .store(self.sh.now_ns(), Ordering::Release);
        self.sh.armed.store(true, Ordering::Release);
        Ok(())
    }

    /// Tell the driver which controller is active (Armed, SwingUp, Balance): it sets the LED.
    pub fn set_mode(&mut self, mode: SafeState) -> Result<(), DeviceError> {
        self.check_watchdog();
        if !mode.enabled() {
            return Err(DeviceError::Check(format!(
                "set_mode: {mode:?} is not an enabled mode (Armed, SwingUp, Balance)"
            )));
        }
        if !self.state.enabled() {
            return Err(self.not_in("set_mode"));
        }
        self.state = mode;
        Ok(())
    }

    /// 0 V, amplifier off, back to Disabled (a latched Fault stays).
    pub fn disarm(&mut self) -> Result<(), DeviceError> {
        self.check_watchdog();
        self.sh.armed.store(false, Ordering::Release);
        let sh = Arc::clone(&self.sh);
        let mut d = sh.lock();
        d.write(0.0, Some(SafeState::Disabled.led()))?;
        d.set_enable(false)?;
        self.last_applied = 0.0;
        if self.state != SafeState::Fault {
            self.state = SafeState::Disabled;
        }
        Ok(())
    }

    /// The explicit operator action that clears a latched Fault: the amplifier is disabled
    /// (which also clears a QUBE stall error) and the state returns to Disabled; `arm` then
    /// re-checks the fault inputs.
    pub fn reset(&mut self) -> Result<(), DeviceError> {
        self.check_watchdog();
        let sh = Arc::clone(&self.sh);
        let mut d = sh.lock();
        d.write(0.0, Some(SafeState::Disabled.led()))?;
        d.set_enable(false)?;
        self.fault = None;
        self.stall_cut = false;
        self.state = SafeState::Disabled;
        Ok(())
    }

    fn fault_inputs(s: &RawSample) -> Option<FaultCause> {
        if s.amp_fault {
            Some(FaultCause::AmpFault)
        } else if s.stall_error {
            Some(FaultCause::StallError)
        } else {
            None
        }
    }

    fn led_now(&self) -> [f32; 3] {
        if self.state == SafeState::Fault {
            let half = 0.5 / self.cfg.blink_hz;
            let t = self.ticks as f64 * self.cfg.period_s;
            if ((t / half) as u64) & 1 == 0 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 0.0, 0.0]
            }
        } else {
            self.state.led()
        }
    }

    /// The last sample read.
    pub fn last_sample(&self) -> Option<RawSample> {
        self.last_sample
    }
}

impl<D: QubeIo + 'static> QubeIo for SafeDevice<D> {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        self.check_watchdog();
        let sh = Arc::clone(&self.sh);
        let mut d = sh.lock();
        let s = match d.read() {
            Ok(s) => s,
            Err(e) => {
                self.trip(&mut d, FaultCause::Device(e.to_string()));
                return Err(e);
            }
        };
        self.ticks += 1;
        self.last_sample = Some(s);
        // Cached here, under the lock the read already holds.
        self.skipped = d.skipped_samples();
        if self.state == SafeState::Fault || self.state == SafeState::Calibrating {
            return Ok(s);
        }
        if let Some(cause) = Self::fault_inputs(&s) {
            self.trip(&mut d, cause);
            return Ok(s);
        }
        let m = self.sign.to_model(&s);
        let theta = m.theta;
        if let Some(omega) = m.theta_dot_tach.filter(|_| self.state.enabled()) {
            if let Some(e) = self.tach.update(theta, omega) {
                let cause = FaultCause::EncoderTachMismatch {
                    disagreement_deg: e.to_degrees(),
                    limit_deg: self.cfg.tach_check_deg,
                };
                self.trip(&mut d, cause);
                return Ok(s);
            }
        } else {
            self.tach.reset();
        }
        if theta.abs() > self.theta_trip {
            let cause = FaultCause::ArmTravel {
                theta_deg: theta.to_degrees(),
                limit_deg: self.cfg.theta_trip_deg,
            };
            self.trip(&mut d, cause);
            return Ok(s);
        }
        if s.stall_detected && !self.stall_cut {
            self.stall_warnings += 1;
        }
        self.stall_cut = s.stall_detected;
        Ok(s)
    }

    /// Clamp and send a command. Outside the enabled states the command is replaced by 0 V;
    /// the LED always shows the state. A non-finite command latches Fault and returns an error.
    fn write(&mut self, v_raw: f64, _led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        self.check_watchdog();
        let sh = Arc::clone(&self.sh);
        let mut d = sh.lock();
        if !v_raw.is_finite() && self.state != SafeState::Fault {
            self.trip(&mut d, FaultCause::NonFiniteCommand(v_raw));
            let _ = d.write(0.0, Some(self.led_now()));
            return Err(DeviceError::Write(format!(
                "non-finite command {v_raw}: 0 V written, Fault latched"
            )));
        }
        let v = if self.state.enabled() && !self.stall_cut {
            v_raw.clamp(-self.cfg.vsat, self.cfg.vsat)
        } else {
            0.0
        };
        let led = self.led_now();
        match d.write(v, Some(led)) {
            Ok(()) => {
                self.last_applied = v;
                self.sh
                    .last_write_ns
                    .store(self.sh.now_ns(), Ordering::Release);
                Ok(())
            }
            Err(e) => {
                self.trip(&mut d, FaultCause::Device(e.to_string()));
                Err(e)
            }
        }
    }

    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        if on {
            self.arm()
        } else {
            self.disarm()
        }
    }

    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        if self.state.enabled() {
            return Err(DeviceError::Check(
                "zero_encoders: disarm first (the amplifier is on)".into(),
            ));
        }
        self.sh.lock().zero_encoders(arm, pendulum)
    }

    fn safe_stop(&mut self) {
        self.sh.armed.store(false, Ordering::Release);
        self.sh.lock().safe_stop();
        self.last_applied = 0.0;
        self.check_watchdog();
        if self.state != SafeState::Fault {
            self.state = SafeState::Disabled;
        }
    }

    fn paces_loop(&self) -> bool {
        self.paces
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn true_state(&self) -> Option<[f64; 4]> {
        self.sh.lock().true_state()
    }

    fn skipped_samples(&self) -> u64 {
        self.skipped
    }
}

impl<D: QubeIo + 'static> Drop for SafeDevice<D> {
    fn drop(&mut self) {
        self.sh.stop.store(true, Ordering::Release);
        self.sh.armed.store(false, Ordering::Release);
        if let Some(h) = self.wd.take() {
            let _ = h.join();
        }
        self.sh.lock().safe_stop();
    }
}
