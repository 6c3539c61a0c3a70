//! The loop. A tick is a short sequence of named phases, each a private method of
//! [`Engine`] with one job (the commands at the tick boundary first):
//!
//! | phase | method | job | timed as ([`Phase`]) |
//! |---|---|---|---|
//! | read | `Engine::read` (after the loop's device read) | the sample in model units, the hook, the test signals | `read` (the device read) |
//! | validate | `Engine::validate` | the measurement validation's verdict | `estimate` |
//! | estimate | `Engine::estimate` | predict over the periods since the last sample, correct with the accepted angles | `estimate` |
//! | decide | `Engine::decide` | the supervisor and its active controller | `decide` |
//! | guard | `Engine::guard` | the safety layer: trips, clamp, the voltage disturbance | none (bookkeeping) |
//! | write | `Engine::write`, then the loop's device write | the command, the LED, the held input | `write` (the device write) |
//! | prepare | [`Engine::after_write`] | the controllers' preparation of the next sample (the MPC's real-time iteration) | `prepare` |
//! | record | `Engine::record`, [`Engine::finish_tick`] | events, trace row, the tick's record | none (bookkeeping) |
//!
//! The loop also times the wake-up (`wake`). The preparation runs off the read-to-write path
//! but inside the tick: a deadline miss counts it, and is charged to the longest timed phase
//! ([`miss`]).
//!
//! Two clocks, one code path ([`run`]): [`Clock::RealTime`] runs the loop on a dedicated
//! thread with absolute deadlines every `Ts` (`clock_nanosleep(TIMER_ABSTIME)` to a margin
//! before the deadline, then a spin: [`clock::Waker`]; no sleeping when the device paces the
//! loop itself), pinned to its CPU ([`placement`]), SCHED_FIFO and mlockall when permitted;
//! [`Clock::Simulated`] runs the same loop as fast as possible. Control decisions never read
//! the wall clock in simulated time (the controller time budget is enforced in real time
//! only), so simulated runs are bit-identical.
//!
//! Every deadline miss is charged to a tick [`Phase`], logged and counted ([`miss`]); the
//! supervisor holds or falls back according to the phase. [`check`] is the machine check
//! (`qube rt-check`): the same thread set-up and wake-up path without a device.
//!
//! Nothing on the tick allocates, locks, prints or does file I/O: buffers (timing samples,
//! trace, transitions, faults) are preallocated for the run's length and telemetry goes
//! through the lock-free queue of [`crate::telemetry`].

pub mod check;
pub mod clock;
pub mod miss;
pub mod placement;

pub use crate::types::Phase;

use crate::control::ControlInput;
use crate::safety::Safety;
use crate::signal::{Disturbance, DisturbanceTarget, Signal, Sines};
use crate::supervisor::{Decision, Supervisor};
use crate::telemetry::{Record, Telemetry, TickRecord, TickTiming, ValidationRecord};
use crate::types::{alpha_up, Fault, Mode};
use crate::validate::{MeasurementValidator, SampleIn, ValidationStats, Verdict};
use nalgebra::Vector2;
use qube_mpc::estimators::Estimator;
use qube_plant::device::{DeviceError, Measurement, QubeIo, RawSample, SignMap};
use qube_plant::files::KeyError;
use qube_plant::State;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Which clock drives the loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ClockKind {
    /// As fast as possible; bit-identical results.
    #[default]
    Simulated,
    /// Absolute deadlines every `Ts` on a dedicated thread.
    Realtime,
}

/// Real-time options (`[realtime]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtOptions {
    /// SCHED_FIFO priority for the loop thread, 1..=99 (None: default scheduler).
    pub fifo_priority: Option<i32>,
    /// Lock the process's memory (no page faults on the tick).
    pub mlock: bool,
    /// The loop sleeps to this long before each deadline and spins the rest \[us\] (0: sleep
    /// to the deadline). The default is twice the measured p99 of the sleep's overshoot on
    /// the lab PC kind (`docs/benchmarks.md`); `qube rt-check` measures a machine's.
    pub spin_margin_us: f64,
    /// The loop thread's CPU: an index, `"auto"` (the highest CPU the process may use, when
    /// it may use two or more, and only with SCHED_FIFO granted) or `"none"` (not pinned).
    /// The other qube threads keep off it.
    pub cpu: placement::LoopCpu,
}

/// Default of [`RtOptions::spin_margin_us`] (see `docs/benchmarks.md`, "Wake-up").
pub const DEFAULT_SPIN_MARGIN_US: f64 = 100.0;

impl Default for RtOptions {
    fn default() -> Self {
        Self {
            fifo_priority: Some(80),
            mlock: true,
            spin_margin_us: DEFAULT_SPIN_MARGIN_US,
            cpu: placement::LoopCpu::Auto,
        }
    }
}

impl RtOptions {
    /// Check the values for a loop of period `ts` \[s\] (the CPU is checked against the
    /// machine when a real-time run starts: [`RtOptions::loop_cpu`]).
    pub fn validate(&self, ts: f64) -> Result<(), KeyError> {
        if let Some(p) = self.fifo_priority {
            if !(1..=99).contains(&p) {
                return Err(KeyError::new(
                    "fifo_priority",
                    format!("must be in 1..=99, got {}", p),
                ));
            }
        }
        let half = 0.5 * ts * 1e6;
        let m = self.spin_margin_us;
        if !(m.is_finite() && m >= 0.0 && m <= half) {
            return Err(KeyError::new(
                "spin_margin_us",
                format!("must be in [0, {half}] us (half the period), got {m}"),
            ));
        }
        Ok(())
    }

    /// The loop's CPU on this machine (None: unpinned); an index the process may not use is
    /// an error naming the key. The CPUs the process may use are the calling thread's plus
    /// the loop CPU already reserved (which the reservation took from the caller).
    pub fn loop_cpu(&self) -> Result<Option<usize>, placement::CpuError> {
        let mut allowed = placement::current_affinity().map_err(placement::CpuError::Affinity)?;
        if let Some(c) = placement::loop_cpu() {
            allowed = allowed.with(c);
        }
        self.cpu.resolve(&allowed)
    }

    /// The waker for these options.
    pub fn waker(&self) -> clock::Waker {
        clock::Waker::new((self.spin_margin_us * 1e3).round() as i64)
    }
}

/// The loop's clock with its options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Clock {
    /// As fast as possible, deterministic (bit-identical runs): tests, campaigns.
    Simulated,
    /// Absolute deadlines on a dedicated thread, with the real-time set-up given.
    RealTime(RtOptions),
}

/// One row of the in-memory trace (preallocated): what tests and the summary look at.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct TraceRow {
    /// Time of the tick \[s\].
    pub t: f64,
    /// The true state when the device has one (simulator), else the estimate.
    pub x: [f64; 4],
    /// The estimate the controller used.
    pub est: [f64; 4],
    /// The arm reference \[rad\].
    pub theta_ref: f64,
    /// The voltage the controller asked for \[V\].
    pub v_requested: f64,
    /// The voltage the safety layer let through \[V\].
    pub v_applied: f64,
    /// The supervisor's mode.
    pub mode: Mode,
}

/// Everything the loop needs besides the device. Built by [`crate::scenario`] or by hand.
pub struct Engine {
    /// Sample time `Ts` \[s\] (the QUBE's 2 ms).
    pub ts: f64,
    /// Encoder counts and voltage signs between the device's raw and the model's conventions.
    pub signmap: SignMap,
    /// Runs every tick (filtered derivative or EKF): valid at any pendulum angle.
    pub estimator: Box<dyn Estimator>,
    /// Optional upright observer (Luenberger / Kalman): reset from `estimator` on every
    /// hand-over, used while upright.
    pub balance_estimator: Option<Box<dyn Estimator>>,
    /// The mode machine and its controllers.
    pub supervisor: Supervisor,
    /// The safety layer: voltage clamp, arm trip, fault latch.
    pub safety: Safety,
    /// The arm reference `theta_ref(t)` \[rad\].
    pub reference: Signal,
    /// Constant-frequency sines added to `reference`, one per segment (a closed-loop
    /// frequency sweep in one run); nothing is added after the last segment.
    pub reference_sines: Option<Sines>,
    /// Disturbances added to the measured arm angle or the applied voltage.
    pub disturbances: Vec<Disturbance>,
    /// The telemetry sink (MCAP log and live server), fed by a lock-free queue.
    pub telemetry: Telemetry,
    /// LED colours by mode are written on mode changes.
    pub leds: bool,
    /// Optional hook on the model-unit measurement before the estimator and the safety layer
    /// see it (fault injection by `qube-campaign`, e.g. a NaN sample). None in normal runs.
    pub measurement_hook: Option<Box<dyn MeasurementHook>>,
    /// The measurement validation in front of the estimators (see [`crate::validate`]).
    pub validator: MeasurementValidator,
    /// Optional changes applied at the start of each tick (live steering, [`crate::live`]).
    /// None in normal runs.
    pub command_hook: Option<Box<dyn CommandHook>>,
    /// Ticks between two plan records (the 3D scene's rate); 0: none. Only sent when the
    /// telemetry has a consumer.
    pub scene_every: u32,
    /// Time each phase of the tick (read, estimate, control, write, post-write) for the
    /// tick records. Off, only each tick's total is measured (`tick_ns`): the clock reads
    /// cost a fifth of a simulated energy swing-up tick, and a campaign run without a log
    /// keeps nothing but the totals. On by default.
    pub phase_timing: bool,
    state: EngineState,
    pending: Option<TickRecord>,
}

struct EngineState {
    u_prev: f64,
    last_raw: Option<RawSample>,
    last_mode: Mode,
    motor_stopped: bool,
    trace: Vec<TraceRow>,
    tick_ns: Vec<u32>,
    post_ns: Vec<u32>,
    wake_ns: Vec<i64>,
    faults: Vec<(f64, Fault)>,
    /// Rejection episodes: (start, ticks, cause, latched), preallocated.
    episodes: Vec<Episode>,
    /// The estimate the controller used on the previous tick.
    x_prev: State,
    deadline_misses: u64,
    misses: miss::MissLog,
    skipped_samples: u64,
    /// Samples the device skipped before this tick's (set by [`Engine::note_skipped`]).
    skipped_pending: u32,
    read_errors: u64,
    write_errors: u64,
    transitions_seen: usize,
    ticks: u64,
    /// A command asked the loop to stop (the motor gets 0 V on that tick).
    stop_requested: bool,
}

impl EngineState {
    /// Nothing run yet; the per-tick buffers preallocated for `capacity_ticks` ticks.
    fn new(capacity_ticks: usize) -> Self {
        Self {
            u_prev: 0.0,
            last_raw: None,
            last_mode: Mode::Idle,
            motor_stopped: false,
            trace: Vec::with_capacity(capacity_ticks),
            tick_ns: Vec::with_capacity(capacity_ticks),
            post_ns: Vec::with_capacity(capacity_ticks),
            wake_ns: Vec::with_capacity(capacity_ticks),
            faults: Vec::with_capacity(MAX_FAULTS),
            episodes: Vec::with_capacity(MAX_EPISODES),
            x_prev: State::zeros(),
            deadline_misses: 0,
            misses: miss::MissLog::default(),
            skipped_samples: 0,
            skipped_pending: 0,
            read_errors: 0,
            write_errors: 0,
            transitions_seen: 0,
            ticks: 0,
            stop_requested: false,
        }
    }
}

/// A part [`EngineBuilder::build`] cannot do without, or a value it refuses.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// A required part was not given (its builder method's name).
    #[error("engine: no {0} given")]
    Missing(&'static str),
    /// The sample time is not a positive finite number of seconds.
    #[error("engine: sample time must be > 0 s and finite, got {0}")]
    SampleTime(f64),
}

/// Builds an [`Engine`] part by part: the sample time, the estimator, the supervisor, the
/// safety layer, the measurement validation and the run's length are required (a missing
/// one is an [`EngineError::Missing`]); the rest default to nothing added (no upright
/// observer, a zero reference, no sines, no disturbances, telemetry disabled, the device's
/// default sign map).
#[must_use]
#[derive(Default)]
pub struct EngineBuilder {
    ts: Option<f64>,
    signmap: SignMap,
    estimator: Option<Box<dyn Estimator>>,
    balance_estimator: Option<Box<dyn Estimator>>,
    supervisor: Option<Supervisor>,
    safety: Option<Safety>,
    validator: Option<MeasurementValidator>,
    reference: Signal,
    reference_sines: Option<Sines>,
    disturbances: Vec<Disturbance>,
    telemetry: Option<Telemetry>,
    capacity_ticks: Option<usize>,
}

impl EngineBuilder {
    /// Sample time `Ts` \[s\] (required).
    pub fn sample_time(mut self, ts: f64) -> Self {
        self.ts = Some(ts);
        self
    }

    /// Encoder counts and voltage signs of the device (default: [`SignMap::default`]).
    pub fn sign_map(mut self, signmap: SignMap) -> Self {
        self.signmap = signmap;
        self
    }

    /// The estimator that runs every tick (required).
    pub fn estimator(mut self, e: Box<dyn Estimator>) -> Self {
        self.estimator = Some(e);
        self
    }

    /// The upright observer, reset from the estimator on every hand-over (default: none).
    pub fn balance_estimator(mut self, e: Option<Box<dyn Estimator>>) -> Self {
        self.balance_estimator = e;
        self
    }

    /// The mode machine and its controllers (required).
    pub fn supervisor(mut self, s: Supervisor) -> Self {
        self.supervisor = Some(s);
        self
    }

    /// The safety layer (required).
    pub fn safety(mut self, s: Safety) -> Self {
        self.safety = Some(s);
        self
    }

    /// The measurement validation (required).
    pub fn validator(mut self, v: MeasurementValidator) -> Self {
        self.validator = Some(v);
        self
    }

    /// The arm reference (default: 0).
    pub fn reference(mut self, r: Signal) -> Self {
        self.reference = r;
        self
    }

    /// Sines added to the reference (default: none).
    pub fn reference_sines(mut self, s: Option<Sines>) -> Self {
        self.reference_sines = s;
        self
    }

    /// Disturbances on the arm angle or the voltage (default: none).
    pub fn disturbances(mut self, d: Vec<Disturbance>) -> Self {
        self.disturbances = d;
        self
    }

    /// The telemetry sink (default: [`Telemetry::disabled`]).
    pub fn telemetry(mut self, t: Telemetry) -> Self {
        self.telemetry = Some(t);
        self
    }

    /// Preallocation of the trace and timing buffers: the run's length in ticks
    /// (required; ticks beyond it run but are not kept).
    pub fn capacity_ticks(mut self, n: usize) -> Self {
        self.capacity_ticks = Some(n);
        self
    }

    /// The engine, with LEDs on, no hooks, phase timing on and the 3D scene at
    /// [`SCENE_HZ`].
    pub fn build(self) -> Result<Engine, EngineError> {
        let ts = self.ts.ok_or(EngineError::Missing("sample_time"))?;
        if !(ts > 0.0 && ts.is_finite()) {
            return Err(EngineError::SampleTime(ts));
        }
        let capacity_ticks = self
            .capacity_ticks
            .ok_or(EngineError::Missing("capacity_ticks"))?;
        Ok(Engine {
            ts,
            signmap: self.signmap,
            estimator: self.estimator.ok_or(EngineError::Missing("estimator"))?,
            balance_estimator: self.balance_estimator,
            supervisor: self.supervisor.ok_or(EngineError::Missing("supervisor"))?,
            safety: self.safety.ok_or(EngineError::Missing("safety"))?,
            reference: self.reference,
            reference_sines: self.reference_sines,
            disturbances: self.disturbances,
            telemetry: self.telemetry.unwrap_or_else(Telemetry::disabled),
            leds: true,
            measurement_hook: None,
            validator: self.validator.ok_or(EngineError::Missing("validator"))?,
            command_hook: None,
            scene_every: (1.0 / (SCENE_HZ * ts)).round().max(1.0) as u32,
            phase_timing: true,
            state: EngineState::new(capacity_ticks),
            pending: None,
        })
    }
}

/// Changes applied at a tick boundary, before the tick's estimate and control (the live
/// server's commands, [`crate::live`]). Runs on the tick: must not allocate, lock or block.
pub trait CommandHook: Send {
    /// Apply the changes for tick `k` at time `t` \[s\].
    fn before_tick(&mut self, engine: &mut Engine, k: u64, t: f64);
}

/// The 3D scene's default rate \[Hz\] (the plots get every tick).
pub const SCENE_HZ: f64 = 30.0;

/// Alters the measurement of tick `k` in place (fault injection). Runs on the tick: must not
/// allocate, lock or print.
pub trait MeasurementHook: Send {
    /// Alter tick `k`'s measurement in place.
    fn apply(&mut self, k: u64, meas: &mut qube_plant::device::Measurement);
}

/// Capacity of the fault record.
pub const MAX_FAULTS: usize = 64;

/// Capacity of the rejection-episode record; later episodes are counted in the validation
/// statistics only.
pub const MAX_EPISODES: usize = 256;

/// A run of ticks on which the measurement validation rejected an angle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Episode {
    /// Time of the first rejected tick \[s\].
    pub t: f64,
    /// Index of the first rejected tick.
    pub k: u64,
    /// Rejected ticks in a row (the longer of the two angles').
    pub ticks: u32,
    /// The first rejection's cause.
    pub cause: crate::validate::Rejection,
    /// Still running at the end of the run (neither ridden through nor latched).
    pub open: bool,
    /// It outlasted the ride-through window and latched its fault.
    pub latched: bool,
}

/// What the engine asks the loop to do with the device after a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOut {
    /// Raw volts to write (device sign).
    pub v_raw: f64,
    /// LED colour to set with this write (on mode changes).
    pub led: Option<[f32; 3]>,
    /// Stop the motor instead of writing (fault latched).
    pub stop_motor: bool,
}

/// The read phase's output: the tick's sample in model units and its test signals.
struct Reading {
    t: f64,
    k: u64,
    /// The device read succeeded (else `sample` is the last good one).
    read_ok: bool,
    /// This tick's raw sample (None: the read failed).
    raw: Option<RawSample>,
    /// The sample used: this tick's, or the last good one after a failed read.
    sample: RawSample,
    /// `sample` in model units, after the measurement hook.
    meas: Measurement,
    /// The arm angle the estimators see: measured plus the `theta` disturbance \[rad\].
    theta_c: f64,
    /// The `theta` disturbance \[rad\] and the voltage disturbance \[V\] of this tick.
    d_theta: f64,
    d_volt: f64,
    /// The arm reference and its rate.
    theta_ref: f64,
    theta_ref_dot: f64,
}

/// The estimate phase's output.
struct Estimate {
    /// The estimate the controllers use (the upright observer's while upright).
    x: State,
    /// The always-running estimator's.
    x_main: State,
    /// The estimated input disturbance \[V\].
    u_dist: f64,
    /// The angles the controllers and the safety layer read: measured if accepted, else
    /// estimated (`theta_trip` without the test signal).
    theta_used: f64,
    alpha_used: f64,
    theta_trip: f64,
}

/// The guard phase's output.
struct Guarded {
    /// The voltage the controller asked for \[V\].
    v_req: f64,
    /// The voltage to write (model sign) \[V\].
    v_written: f64,
    /// The safety layer stops the motor.
    stop_motor: bool,
}

/// Nanoseconds from `a` to `b`, saturated to `u32`.
#[inline]
fn ns(a: Instant, b: Instant) -> u32 {
    b.saturating_duration_since(a)
        .as_nanos()
        .min(u32::MAX as u128) as u32
}

/// LED colours of `QUBE_HARDWARE.md` section 2.
pub fn led_for(mode: Mode) -> [f32; 3] {
    match mode {
        Mode::Idle | Mode::Fall => [1.0, 0.5, 0.0],
        Mode::SwingUp => [0.0, 0.0, 1.0],
        Mode::Catch | Mode::Balance | Mode::Track => [0.0, 1.0, 0.0],
        Mode::Fault => [1.0, 0.0, 0.0],
    }
}

impl Engine {
    /// The builder: the required parts, then any others (see [`EngineBuilder`]).
    pub fn builder() -> EngineBuilder {
        EngineBuilder::default()
    }

    /// The trace of the run so far.
    pub fn trace(&self) -> &[TraceRow] {
        &self.state.trace
    }

    /// Per-tick compute time (wake-up to end of write) \[ns\].
    pub fn tick_ns(&self) -> &[u32] {
        &self.state.tick_ns
    }

    /// Per-tick time of the post-write phase ([`Engine::after_write`]) \[ns\].
    pub fn post_write_ns(&self) -> &[u32] {
        &self.state.post_ns
    }

    /// Per-tick wake-up latency \[ns\] (real time only).
    pub fn wake_ns(&self) -> &[i64] {
        &self.state.wake_ns
    }

    /// The latched faults with their times \[s\].
    pub fn faults(&self) -> &[(f64, Fault)] {
        &self.state.faults
    }

    /// Samples the device read past after stalls (see [`Engine::note_skipped`]).
    pub fn skipped_samples(&self) -> u64 {
        self.state.skipped_samples
    }

    /// The device read past `n` queued samples to deliver the coming tick's (after a stall):
    /// the estimators and the validation account for the `1 + n` periods since the previous
    /// sample, and `n` goes into the tick's record (`/timing` `skipped`) and the run's total.
    /// Call after the read, before [`Engine::tick`].
    pub fn note_skipped(&mut self, n: u32) {
        self.state.skipped_samples += n as u64;
        self.state.skipped_pending = self.state.skipped_pending.saturating_add(n);
    }

    /// The measurement validation's counts so far.
    pub fn validation(&self) -> &ValidationStats {
        self.validator.stats()
    }

    /// The runs of rejected samples so far (at most [`MAX_EPISODES`]).
    pub fn rejection_episodes(&self) -> &[Episode] {
        &self.state.episodes
    }

    /// Ticks that ended after their deadline.
    pub fn deadline_misses(&self) -> u64 {
        self.state.deadline_misses
    }

    /// The deadline misses per phase and the worst one.
    pub fn misses(&self) -> &miss::MissLog {
        &self.state.misses
    }

    /// Touch the preallocated per-tick buffers (trace, timing) so that their pages are
    /// present before the first tick: without `mlockall` the first write to each page would
    /// fault on the tick. Not for the tick.
    pub fn prefault_buffers(&mut self) {
        let s = &mut self.state;
        clock::prefault_spare(&mut s.trace);
        clock::prefault_spare(&mut s.tick_ns);
        clock::prefault_spare(&mut s.post_ns);
        clock::prefault_spare(&mut s.wake_ns);
    }

    /// Ticks run.
    pub fn ticks(&self) -> u64 {
        self.state.ticks
    }

    /// Ticks whose device read failed.
    pub fn read_errors(&self) -> u64 {
        self.state.read_errors
    }

    /// Ticks whose device write failed.
    pub fn write_errors(&self) -> u64 {
        self.state.write_errors
    }

    /// Book-keeping of a verdict: the rejection episodes, and the `/validation` record of a
    /// tick that rejected an angle or ended a ride-through.
    fn note_verdict(&mut self, t: f64, k: u64, v: &Verdict) {
        let run = v.run[0].max(v.run[1]);
        let eps = &mut self.state.episodes;
        if v.rejected() {
            let cause = v.cause[0]
                .or(v.cause[1])
                .expect("a rejected angle has a cause");
            if let Some(e) = eps.last_mut().filter(|e| e.open) {
                e.ticks = e.ticks.max(run);
                e.latched |= v.latch.is_some();
            } else if eps.len() < eps.capacity() {
                eps.push(Episode {
                    t,
                    k,
                    ticks: run,
                    cause,
                    open: true,
                    latched: v.latch.is_some(),
                });
            }
        } else if let Some(e) = eps.last_mut().filter(|e| e.open) {
            e.open = false;
        }
        if v.rejected() || v.ridden_through.is_some() {
            self.telemetry.push(Record::Validation(ValidationRecord {
                t,
                k,
                valid: v.valid,
                cause: v.cause,
                run: v.run,
                ridden_through: v.ridden_through,
                residual: v.residual,
                bound: v.bound,
                latched: v.latch,
            }));
        }
    }

    /// Stop the run as a signal does, from a tick's command: this tick commands 0 V and the
    /// loop ends at the next tick boundary.
    pub fn request_stop(&mut self) {
        self.state.stop_requested = true;
    }

    /// A command asked the loop to stop.
    pub fn stop_requested(&self) -> bool {
        self.state.stop_requested
    }

    fn note_fault(&mut self, t: f64, k: u64, f: Fault) {
        if self.state.faults.len() < self.state.faults.capacity() {
            self.state.faults.push((t, f));
        }
        self.telemetry.push(Record::Fault { t, k, fault: f });
        self.supervisor.enter_fault(t, k, f);
    }

    /// One tick without the device: the sample (or read error) goes in, the command comes
    /// out. `read_ns` and `wake_ns` are measured by the caller. Used by [`run`] and the
    /// benches.
    ///
    /// The tick is a sequence of named phases, each a method below: the live commands at the
    /// tick boundary, then `Engine::read`, `Engine::validate`, `Engine::estimate`,
    /// `Engine::decide`, `Engine::guard`, `Engine::write` (the command the loop
    /// writes) and `Engine::record`; the loop writes, [`Engine::after_write`] is the
    /// `prepare` phase and [`Engine::finish_tick`] completes the record. The timed phases
    /// are those of [`Phase`]: `estimate` covers validate and estimate, `decide` the
    /// supervisor and its controller; guard and record are bookkeeping, counted in none.
    pub fn tick(
        &mut self,
        k: u64,
        raw: Result<RawSample, DeviceError>,
        true_state: Option<[f64; 4]>,
        tick_start: Instant,
        read_ns: u32,
        wake_ns: i64,
    ) -> TickOut {
        let t = k as f64 * self.ts;
        self.apply_commands(k, t);
        let r = self.read(k, t, raw);
        let t_est0 = self.stamp(tick_start);
        let (verdict, periods) = self.validate(&r);
        let mode_before = self.supervisor.mode();
        let e = self.estimate(&r, &verdict, periods, mode_before.is_upright());
        let t_ctl0 = self.stamp(tick_start);
        let decision = self.decide(&r, &e);
        let t_saf0 = self.stamp(tick_start);
        let g = self.guard(&r, &e, verdict.latch, decision);
        self.hand_over(mode_before, &e.x_main);
        let mode = self.supervisor.mode();
        let out = self.write(k, mode, &g);
        let timing = TickTiming {
            wake_ns,
            read_ns,
            estimate_ns: ns(t_est0, t_ctl0),
            control_ns: ns(t_ctl0, t_saf0),
            write_ns: 0,
            post_write_ns: 0,
            total_ns: 0,
            deadline_miss: false,
            skipped: periods - 1,
        };
        self.record(&r, &e, &g, decision, mode, true_state, tick_start, timing);
        out
    }

    /// The clock for a phase boundary: now, or `tick_start` when the phases are not timed
    /// ([`Engine::phase_timing`]).
    #[inline]
    fn stamp(&self, tick_start: Instant) -> Instant {
        if self.phase_timing {
            Instant::now()
        } else {
            tick_start
        }
    }

    /// Commands at the tick boundary: the command hook (live steering) alters the engine
    /// before anything of this tick is computed.
    #[inline]
    fn apply_commands(&mut self, k: u64, t: f64) {
        if let Some(mut h) = self.command_hook.take() {
            h.before_tick(self, k, t);
            self.command_hook = Some(h);
        }
    }

    /// Read: the device's sample (the last good one after a failed read) in model units, the
    /// measurement hook applied, and the tick's test signals (disturbances, reference).
    #[inline]
    fn read(&mut self, k: u64, t: f64, raw: Result<RawSample, DeviceError>) -> Reading {
        let read_ok = raw.is_ok();
        let raw = raw.ok();
        match raw {
            Some(r) => self.state.last_raw = Some(r),
            None => self.state.read_errors += 1,
        }
        let sample = self.state.last_raw.unwrap_or_default();
        let mut meas = self.signmap.to_model(&sample);
        if let Some(h) = self.measurement_hook.as_mut() {
            h.apply(k, &mut meas);
        }
        let mut d_theta = 0.0;
        let mut d_volt = 0.0;
        for d in &self.disturbances {
            match d.target {
                DisturbanceTarget::Theta => d_theta += d.signal.value(t),
                DisturbanceTarget::Voltage => d_volt += d.signal.value(t),
            }
        }
        let (mut theta_ref, mut theta_ref_dot) = self.reference.eval(t);
        if let Some((v, d)) = self.reference_sines.as_ref().and_then(|s| s.eval(t)) {
            theta_ref += v;
            theta_ref_dot += d;
        }
        Reading {
            t,
            k,
            read_ok,
            raw,
            sample,
            theta_c: meas.theta + d_theta,
            meas,
            d_theta,
            d_volt,
            theta_ref,
            theta_ref_dot,
        }
    }

    /// Validate: the measurement validation's verdict on the encoder angles (not on the test
    /// signal added to the arm angle: a step of a `theta` disturbance is no sensor fault),
    /// and its bookkeeping. Also returns the sample periods since the previous tick (1, more
    /// after the device skipped samples).
    #[inline]
    fn validate(&mut self, r: &Reading) -> (Verdict, u32) {
        let periods = 1 + std::mem::take(&mut self.state.skipped_pending);
        let verdict = self.validator.check(&SampleIn {
            periods,
            raw: r.raw.as_ref(),
            y: [r.meas.theta, r.meas.alpha],
            x_prev: self.state.x_prev,
            u_prev: self.state.u_prev,
        });
        self.note_verdict(r.t, r.k, &verdict);
        (verdict, periods)
    }

    /// Estimate: predict over the `periods` since the last sample, correct with the angles
    /// the validation accepted; the upright observer runs (and is used) while `upright`.
    /// What the controllers and the safety layer read for a rejected angle is the estimate.
    #[inline]
    fn estimate(&mut self, r: &Reading, v: &Verdict, periods: u32, upright: bool) -> Estimate {
        for _ in 0..periods {
            self.estimator.predict(self.state.u_prev);
            if let Some(b) = self.balance_estimator.as_mut().filter(|_| upright) {
                b.predict(self.state.u_prev);
            }
        }
        let y = Vector2::new(r.theta_c, r.meas.alpha);
        let x_main = *self.estimator.correct(&y, v.valid);
        let (x, u_dist) = match self.balance_estimator.as_mut() {
            Some(b) if upright => (*b.correct(&y, v.valid), b.input_disturbance()),
            _ => (x_main, self.estimator.input_disturbance()),
        };
        Estimate {
            x,
            x_main,
            u_dist,
            theta_used: if v.valid[0] { r.theta_c } else { x[0] },
            alpha_used: if v.valid[1] { r.meas.alpha } else { x[1] },
            theta_trip: if v.valid[0] {
                r.meas.theta
            } else {
                x[0] - r.d_theta
            },
        }
    }

    /// Decide: the supervisor and its active controller on the estimate (none once a fault
    /// is latched or a stop was asked for).
    #[inline]
    fn decide(&mut self, r: &Reading, e: &Estimate) -> Option<Decision> {
        self.state.x_prev = e.x;
        if self.safety.fault().is_some() || self.state.stop_requested {
            return None;
        }
        Some(self.supervisor.step(&ControlInput {
            t: r.t,
            k: r.k,
            x: e.x,
            theta_meas: e.theta_used,
            alpha_meas: e.alpha_used,
            theta_ref: r.theta_ref,
            theta_ref_dot: r.theta_ref_dot,
            u_prev: self.state.u_prev,
            vsat: self.safety.config().vsat,
            u_dist: e.u_dist,
        }))
    }

    /// Guard: the safety layer. Trips the faults of this tick, the root cause first (a
    /// rejection beyond the ride-through window, then a non-finite estimate, which also makes
    /// the stabiliser fail, then the controller's), clamps the request and adds the voltage
    /// disturbance to what is written.
    #[inline]
    fn guard(
        &mut self,
        r: &Reading,
        e: &Estimate,
        latch: Option<Fault>,
        decision: Option<Decision>,
    ) -> Guarded {
        if let Some(f) = latch {
            self.safety.trip(f);
        }
        if !e.x.iter().all(|v| v.is_finite()) {
            self.safety.trip(Fault::NonFiniteMeasurement);
        }
        if let Some(f) = decision.and_then(|d| d.fault) {
            self.safety.trip(f);
        }
        let v_req = decision.map_or(0.0, |d| d.v);
        self.safety
            .observe_tach(r.meas.theta, r.meas.theta_dot_tach);
        let out = self
            .safety
            .apply(v_req, e.theta_trip, e.alpha_used, r.raw.as_ref());
        if let Some(f) = self.safety.fault() {
            if self.supervisor.mode() != Mode::Fault {
                self.note_fault(r.t, r.k, f);
            }
        }
        let vsat = self.safety.config().vsat;
        let v_written = if out.stop_motor || self.state.stop_requested {
            0.0
        } else {
            (out.v + r.d_volt).clamp(-vsat, vsat)
        };
        Guarded {
            v_req,
            v_written,
            stop_motor: out.stop_motor,
        }
    }

    /// Hand-over: restart the upright observer from the always-running estimate `x_main`
    /// when the mode turned upright on this tick (it was `mode_before`).
    #[inline]
    fn hand_over(&mut self, mode_before: Mode, x_main: &State) {
        if self.supervisor.mode().is_upright() && !mode_before.is_upright() {
            if let Some(b) = self.balance_estimator.as_mut() {
                b.reset(x_main);
            }
        }
    }

    /// Write: what the loop is to do with the device (the volts in device sign, the LED
    /// colour on a mode change, a motor stop once when a fault latches), and the input held
    /// for the next tick's prediction.
    #[inline]
    fn write(&mut self, k: u64, mode: Mode, g: &Guarded) -> TickOut {
        let led = if self.leds && (mode != self.state.last_mode || k == 0) {
            Some(led_for(mode))
        } else {
            None
        };
        self.state.last_mode = mode;
        self.state.u_prev = g.v_written;
        let stop_motor = g.stop_motor && !self.state.motor_stopped;
        if g.stop_motor {
            self.state.motor_stopped = true;
        } else if self.safety.fault().is_none() {
            self.state.motor_stopped = false;
        }
        TickOut {
            v_raw: self.signmap.volts_to_raw(g.v_written),
            led,
            stop_motor,
        }
    }

    /// Record: the supervisor's transitions and re-plan events to the log, the tick's total
    /// time so far, the trace row, and the tick's record (sent by [`Engine::finish_tick`]
    /// once the write and the preparation are timed).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn record(
        &mut self,
        r: &Reading,
        e: &Estimate,
        g: &Guarded,
        decision: Option<Decision>,
        mode: Mode,
        true_state: Option<[f64; 4]>,
        tick_start: Instant,
        mut timing: TickTiming,
    ) {
        let trs = self.supervisor.transitions();
        let n_tr = trs.len();
        for tr in &trs[self.state.transitions_seen..n_tr] {
            self.telemetry.push(Record::Transition(*tr));
        }
        self.state.transitions_seen = n_tr;
        while let Some(ev) = self.supervisor.take_replan_event() {
            self.telemetry.push(Record::Replan(ev));
        }
        timing.total_ns = ns(tick_start, self.stamp(tick_start));
        let x = e.x;
        let est = [x[0], x[1], x[2], x[3]];
        if self.state.trace.len() < self.state.trace.capacity() {
            self.state.trace.push(TraceRow {
                t: r.t,
                x: true_state.unwrap_or(est),
                est,
                theta_ref: r.theta_ref,
                v_requested: g.v_req,
                v_applied: g.v_written,
                mode,
            });
        }
        self.pending = Some(TickRecord {
            k: r.k,
            t: r.t,
            true_state,
            enc0: r.sample.enc0,
            enc1: r.sample.enc1,
            read_ok: r.read_ok,
            theta: r.meas.theta,
            alpha: r.meas.alpha,
            est,
            theta_ref: r.theta_ref,
            v_requested: g.v_req,
            v_applied: g.v_written,
            mode,
            controller: decision.map_or("none", |d| d.controller),
            timing,
            solver: decision.and_then(|d| d.info),
        });
    }

    /// Right after the write, inside the tick: the controllers' post-write phase (the MPC
    /// prepares the next sample). Returns its duration \[ns\], which goes into the tick's
    /// record (`post_write_ns`) when [`Engine::finish_tick`] follows.
    pub fn after_write(&mut self) -> u32 {
        if !self.phase_timing {
            self.supervisor.after_write();
            return 0;
        }
        let t0 = Instant::now();
        self.supervisor.after_write();
        let ns = t0.elapsed().as_nanos().min(u32::MAX as u128) as u32;
        if let Some(r) = self.pending.as_mut() {
            r.timing.post_write_ns = ns;
        }
        ns
    }

    /// After the write (and [`Engine::after_write`]): complete the tick's timing and send its
    /// record.
    pub fn finish_tick(
        &mut self,
        write_ok: bool,
        write_ns: u32,
        total_ns: u32,
        deadline_miss: bool,
    ) {
        self.safety.observe_write(write_ok);
        if !write_ok {
            self.state.write_errors += 1;
        }
        if deadline_miss {
            self.state.deadline_misses += 1;
        }
        if let Some(mut r) = self.pending.take() {
            r.timing.write_ns = write_ns;
            r.timing.total_ns = total_ns;
            r.timing.deadline_miss = deadline_miss;
            if deadline_miss {
                self.note_miss(r.k, r.t, r.timing);
            }
            if self.state.tick_ns.len() < self.state.tick_ns.capacity() {
                self.state.tick_ns.push(total_ns);
                self.state.post_ns.push(r.timing.post_write_ns);
                self.state.wake_ns.push(r.timing.wake_ns);
            }
            self.telemetry.push(Record::Tick(r));
            if self.scene_every > 0
                && r.k % self.scene_every as u64 == 0
                && self.telemetry.is_active()
            {
                let mut plan = crate::control::Plan::default();
                self.supervisor.plan(&mut plan);
                self.telemetry.push(Record::Plan {
                    t: r.t,
                    k: r.k,
                    plan,
                });
            }
        }
        self.state.ticks += 1;
    }

    /// A deadline miss: charge it to a phase, log it, let the supervisor respond
    /// ([`miss`]).
    fn note_miss(&mut self, k: u64, t: f64, timing: TickTiming) {
        let ts_ns = (self.ts * 1e9).round() as i64;
        let e = miss::MissEvent::new(k, t, timing, ts_ns);
        self.state.misses.note(e);
        self.telemetry.push(Record::Miss(e));
        self.supervisor.deadline_missed(e.phase);
    }

    /// Time of the last tick \[s\].
    pub fn last_t(&self) -> f64 {
        self.state.trace.last().map_or(0.0, |r| r.t)
    }
}

/// Why the loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// All ticks ran.
    Completed,
    /// The stop flag was raised (SIGINT/SIGTERM or the caller), or a command asked to stop.
    Stopped,
}

/// What the loop reports besides the engine's buffers.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopReport {
    /// Why the loop ended.
    pub end: EndReason,
    /// Ticks run.
    pub ticks: u64,
    /// What the real-time set-up could not do, one line each.
    pub rt_notes: Vec<String>,
    /// The SCHED_FIFO priority granted (`None`: the default scheduler).
    pub fifo: Option<i32>,
    /// Memory was locked (`mlockall`).
    pub mlocked: bool,
    /// The CPU the loop thread was pinned to (real time).
    pub cpu: Option<usize>,
    /// The spin margin of the wake-up \[us\] (real time, when the loop sleeps).
    pub spin_margin_us: Option<f64>,
    /// Page faults (minor, major) of the loop thread from the first tick to the last.
    pub page_faults: (u64, u64),
}

/// Run `n_ticks` ticks of `engine` against `dev` on `clock`. Stops early (motor off) when
/// `stop` is raised. The device is enabled at the start and always `safe_stop`ped at the end.
pub fn run<D: QubeIo>(
    dev: &mut D,
    engine: &mut Engine,
    n_ticks: u64,
    clock: Clock,
    stop: &AtomicBool,
) -> Result<LoopReport, DeviceError> {
    match clock {
        Clock::Simulated => run_loop(dev, engine, n_ticks, None, stop, Default::default()),
        Clock::RealTime(opts) => {
            engine.prefault_buffers();
            on_loop_thread(&opts, |setup| {
                run_loop(dev, engine, n_ticks, Some(opts.waker()), stop, setup)
            })
            .map_err(|e| DeviceError::Open(e.to_string()))?
        }
    }
}

/// The loop thread could not be run.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The operating system refused a new thread.
    #[error("cannot spawn the RT thread: {0}")]
    Spawn(#[source] std::io::Error),
    /// The loop thread panicked.
    #[error("the RT thread panicked")]
    Panicked,
}

/// Run `f` on the loop thread (`qube-rt`): the CPU of `opts` reserved (the calling thread and
/// the threads it starts keep off it), the thread pinned to it, SCHED_FIFO and mlockall as
/// permitted (what was achieved, and why not, in the [`clock::RtSetup`] `f` gets). An
/// unavailable `[realtime] cpu` leaves the loop unpinned with a note (the runner refuses it
/// before it gets here). `Err`: the thread could not be started or panicked.
pub fn on_loop_thread<R: Send>(
    opts: &RtOptions,
    f: impl FnOnce(clock::RtSetup) -> R + Send,
) -> Result<R, RtError> {
    let (cpu, note) = match opts.loop_cpu() {
        Ok(c) => (c, None),
        Err(e) => (
            None,
            Some(format!("[realtime] {e}; the loop runs unpinned")),
        ),
    };
    let _reservation = placement::reserve_loop_cpu(cpu);
    let (prio, mlock, opts) = (opts.fifo_priority, opts.mlock, *opts);
    std::thread::scope(|s| {
        let h = std::thread::Builder::new()
            .name("qube-rt".into())
            .spawn_scoped(s, move || {
                let explicit = matches!(opts.cpu, placement::LoopCpu::Cpu(_));
                let mut setup = clock::setup_loop_thread(cpu, explicit, prio, mlock);
                setup.notes.extend(note);
                f(setup)
            })
            .map_err(RtError::Spawn)?;
        h.join().map_err(|_| RtError::Panicked)
    })
}

/// The tick ending at `end_ns` missed its deadline `deadline_ns` (period `ts_ns`): it ended
/// after the next one.
#[inline]
pub fn is_deadline_miss(end_ns: i64, deadline_ns: i64, ts_ns: i64) -> bool {
    end_ns > deadline_ns + ts_ns
}

fn run_loop<D: QubeIo>(
    dev: &mut D,
    engine: &mut Engine,
    n_ticks: u64,
    waker: Option<clock::Waker>,
    stop: &AtomicBool,
    setup: clock::RtSetup,
) -> Result<LoopReport, DeviceError> {
    let realtime = waker.is_some();
    let sleep = realtime && !dev.paces_loop();
    let ts_ns = (engine.ts * 1e9).round() as i64;
    if let Err(e) = dev
        .write(0.0, Some(led_for(Mode::Idle)))
        .and_then(|_| dev.set_enable(true))
    {
        dev.safe_stop();
        return Err(e);
    }
    let t0 = clock::now_ns() + ts_ns;
    let faults0 = clock::thread_page_faults();
    let mut skipped_seen = dev.skipped_samples();
    let mut end = EndReason::Completed;
    let mut k = 0u64;
    while k < n_ticks {
        if stop.load(Ordering::Relaxed) || engine.stop_requested() {
            end = EndReason::Stopped;
            break;
        }
        let deadline = t0 + k as i64 * ts_ns;
        let wake_ns = match waker {
            Some(w) if sleep => w.wait_until(deadline).latency_ns,
            _ => 0,
        };
        let tick_start = Instant::now();
        let phases = engine.phase_timing;
        let raw = dev.read();
        let read_ns = if phases {
            tick_start.elapsed().as_nanos().min(u32::MAX as u128) as u32
        } else {
            0
        };
        let ts = dev.true_state();
        let skipped = dev.skipped_samples();
        if skipped != skipped_seen {
            engine.note_skipped(skipped.saturating_sub(skipped_seen).min(u32::MAX as u64) as u32);
            skipped_seen = skipped;
        }
        let out = engine.tick(k, raw, ts, tick_start, read_ns, wake_ns);
        let tw = if phases { Instant::now() } else { tick_start };
        let write_ok = if out.stop_motor {
            dev.safe_stop();
            true
        } else if engine.safety.fault().is_some() {
            // Motor already stopped; nothing to write.
            true
        } else {
            dev.write(out.v_raw, out.led).is_ok()
        };
        let write_ns = if phases {
            tw.elapsed().as_nanos().min(u32::MAX as u128) as u32
        } else {
            0
        };
        let total_ns = tick_start.elapsed().as_nanos().min(u32::MAX as u128) as u32;
        engine.after_write();
        // A late tick holds (`miss`): its write went out late, the device held the previous
        // command meanwhile, and the host watchdog counts failed writes, not stalls.
        let miss = sleep && is_deadline_miss(clock::now_ns(), deadline, ts_ns);
        engine.finish_tick(write_ok, write_ns, total_ns, miss);
        k += 1;
    }
    let faults1 = clock::thread_page_faults();
    dev.safe_stop();
    let t_end = engine.last_t();
    engine.telemetry.close(t_end);
    Ok(LoopReport {
        end,
        ticks: k,
        rt_notes: setup.notes,
        fifo: setup.fifo,
        mlocked: setup.mlocked,
        cpu: setup.cpu,
        spin_margin_us: waker.filter(|_| sleep).map(|w| w.margin_ns() as f64 * 1e-3),
        page_faults: (faults1.0 - faults0.0, faults1.1 - faults0.1),
    })
}

/// Percentile of a sample (nearest rank), on a sorted copy. Not for the tick.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    // p * n / 100, not (p / 100) * n: 99.9 / 100 is not exact and would round the rank up.
    let r = (p * sorted.len() as f64 / 100.0).ceil() as usize;
    sorted[r.clamp(1, sorted.len()) - 1]
}

/// The distance of the pendulum from upright \[deg\], wrapped.
pub fn alpha_err_deg(alpha: f64) -> f64 {
    alpha_up(alpha).abs().to_degrees()
}

/// Ensure `State` stays the fixed-size type the loop assumes.
const _: fn() = || {
    let _: State = State::zeros();
};

#[cfg(test)]
mod tests {
    use super::*;

    /// The builder names the first missing part and refuses a bad sample time.
    #[test]
    fn builder_requires_its_parts() {
        let err = |b: EngineBuilder| b.build().err().expect("an incomplete engine");
        assert_eq!(err(Engine::builder()), EngineError::Missing("sample_time"));
        assert_eq!(
            err(Engine::builder().sample_time(0.0)),
            EngineError::SampleTime(0.0)
        );
        assert!(matches!(
            err(Engine::builder().sample_time(f64::NAN)),
            EngineError::SampleTime(_)
        ));
        assert_eq!(
            err(Engine::builder().sample_time(0.002)),
            EngineError::Missing("capacity_ticks")
        );
        let e = err(Engine::builder().sample_time(0.002).capacity_ticks(10));
        assert_eq!(e, EngineError::Missing("estimator"));
        assert_eq!(e.to_string(), "engine: no estimator given");
    }
}
