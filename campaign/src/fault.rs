//! Fault injection as wrappers around the pieces of a run, so the runtime's own code paths
//! (safety layer, supervisor fallback) are what handles the faults:
//!
//! - [`SensorFaults`] is a [`ReadHook`] in front of any [`QubeIo`] ([`FaultyDevice`]): sensor dropout (the last sample is repeated with
//!   its old hardware timestamp, as a device that has not produced a new sample) and stuck
//!   encoder (one count freezes while the timestamps advance: invisible to the stale guard);
//! - [`VoltagePulse`] is a simulator [`Disturbance`]: volts added at the amplifier input;
//! - [`NanMeasurement`] is an engine [`MeasurementHook`]: the pendulum angle reads NaN;
//! - [`TimeoutInjector`] wraps a [`Controller`]: the solver misses its budget
//!   (`Outcome::OverBudget`) or, for the stabiliser, fails (`Outcome::Failed`);
//! - [`TimeoutSolver`] wraps the MPC's QP solver: chosen solves report the solver's time limit
//!   (`QpStatus::TimeLimit`), so the MPC's own typed `Timeout` path (fallback reason, QP
//!   artefact) is what the loop sees, in simulated time too.
//!
//! Each wrapper counts the ticks on which it actually altered something ("fired"), through a
//! shared atomic so the count survives the wrapper being boxed inside the supervisor.

use qube_plant::device::{DeviceError, Measurement, QubeIo, RawSample, ReadFilter, ReadHook};
use qube_plant::sim::Disturbance;
use qube_plant::State;
use qube_runtime::control::{ControlInput, Controller, Outcome};
use qube_runtime::rt::MeasurementHook;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Ticks on which a fault altered the run (shared with the wrapper).
pub type FireCount = Arc<AtomicU64>;

/// Sensor faults injected into the reads of a device (a [`ReadHook`]; [`FaultyDevice`] is a
/// device read through it). Read number `k` (0-based) is tick `k`.
#[derive(Default)]
pub struct SensorFaults {
    k: u64,
    last: Option<RawSample>,
    /// `[k0, k1)` of a dropout.
    dropout: Option<(u64, u64, FireCount)>,
    /// `[k0, k1)`, encoder (0 arm, 1 pendulum), frozen count.
    stuck: Option<(u64, u64, u8, Option<i32>, FireCount)>,
}

/// A device with injected sensor faults.
pub type FaultyDevice<D> = ReadFilter<D, SensorFaults>;

impl SensorFaults {
    /// No fault (add them with the `with_*` methods).
    pub fn new() -> Self {
        Self::default()
    }

    /// Repeat the last sample for `ticks` reads from read `k0` on.
    pub fn with_dropout(mut self, k0: u64, ticks: u64, fired: FireCount) -> Self {
        self.dropout = Some((k0, k0 + ticks, fired));
        self
    }

    /// Freeze encoder `which` (0 arm, 1 pendulum) for `ticks` reads from read `k0` on.
    pub fn with_stuck(mut self, k0: u64, ticks: u64, which: u8, fired: FireCount) -> Self {
        self.stuck = Some((k0, k0 + ticks, which, None, fired));
        self
    }
}

impl ReadHook for SensorFaults {
    fn read<D: QubeIo>(&mut self, inner: &mut D) -> Result<RawSample, DeviceError> {
        let k = self.k;
        self.k += 1;
        // The physics always advances; only what the loop sees changes.
        let mut s = inner.read()?;
        if let Some((k0, k1, which, frozen, fired)) = self.stuck.as_mut() {
            if k >= *k0 && k < *k1 {
                let enc = if *which == 0 {
                    &mut s.enc0
                } else {
                    &mut s.enc1
                };
                let f = *frozen.get_or_insert(*enc);
                if *enc != f {
                    fired.fetch_add(1, Ordering::Relaxed);
                }
                // The tachometer (a separate sensor) keeps working when the arm encoder sticks.
                *enc = f;
            }
        }
        if let Some((k0, k1, fired)) = &self.dropout {
            if k >= *k0 && k < *k1 {
                if let Some(l) = self.last {
                    fired.fetch_add(1, Ordering::Relaxed);
                    return Ok(l);
                }
            }
        }
        self.last = Some(s);
        Ok(s)
    }
}

/// A rectangular voltage pulse on `[t0, t1)` at the amplifier input.
pub struct VoltagePulse {
    /// Start of the pulse \[s\].
    pub t0: f64,
    /// End of the pulse \[s\].
    pub t1: f64,
    /// Voltage added \[V\] (signed).
    pub volts: f64,
    /// Ticks on which the pulse altered the input.
    pub fired: FireCount,
    seen: bool,
}

impl VoltagePulse {
    /// A pulse of `volts` \[V\] on `[t0, t1)` \[s\].
    pub fn new(t0: f64, t1: f64, volts: f64, fired: FireCount) -> Self {
        Self {
            t0,
            t1,
            volts,
            fired,
            seen: false,
        }
    }
}

impl Disturbance for VoltagePulse {
    fn voltage(&mut self, t: f64, _x: &State) -> f64 {
        if t >= self.t0 && t < self.t1 {
            if !self.seen {
                self.seen = true;
                self.fired.fetch_add(1, Ordering::Relaxed);
            }
            self.volts
        } else {
            0.0
        }
    }
}

/// The pendulum angle reads NaN on ticks `[k0, k1)`.
pub struct NanMeasurement {
    /// First tick with a NaN.
    pub k0: u64,
    /// First tick after the NaNs.
    pub k1: u64,
    /// Ticks on which it altered the measurement.
    pub fired: FireCount,
}

impl MeasurementHook for NanMeasurement {
    fn apply(&mut self, k: u64, meas: &mut Measurement) {
        if k >= self.k0 && k < self.k1 {
            meas.alpha = f64::NAN;
            self.fired.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// A controller whose solver "times out" on ticks `[k0, k1)` while it is active: it returns
/// its command as `OverBudget` (a late answer: the supervisor falls back to the stabiliser),
/// or `Failed` when `fail` (for the stabiliser, whose failure latches a fault).
pub struct TimeoutInjector {
    /// The controller that times out.
    pub inner: Box<dyn Controller>,
    /// First tick of the timeout.
    pub k0: u64,
    /// First tick after it.
    pub k1: u64,
    /// Report `Failed` instead of `OverBudget`.
    pub fail: bool,
    /// Ticks on which it altered the controller's answer.
    pub fired: FireCount,
}

impl Controller for TimeoutInjector {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn engage(&mut self, x: &State, t: f64) {
        self.inner.engage(x, t)
    }
    fn after_write(&mut self) {
        self.inner.after_write()
    }
    fn stats(&self) -> Option<qube_runtime::control::ControllerStats> {
        self.inner.stats()
    }
    fn tick_info(&self) -> Option<qube_runtime::control::TickInfo> {
        self.inner.tick_info()
    }
    fn update(&mut self, input: &ControlInput) -> Outcome {
        let out = self.inner.update(input);
        if input.k >= self.k0 && input.k < self.k1 {
            if let Outcome::Command(u) = out {
                self.fired.fetch_add(1, Ordering::Relaxed);
                return if self.fail {
                    Outcome::Failed("injected solver timeout")
                } else {
                    Outcome::OverBudget(u)
                };
            }
        }
        out
    }
}

/// A QP solver whose solves number `[n0, n1)` (0-based, counted from construction) come back
/// as stopped by the time limit: the solve itself runs (same cost), only its status becomes
/// `QpStatus::TimeLimit`, which the LTV-MPC reports as `FallbackReason::Timeout`.
pub struct TimeoutSolver<S> {
    /// The real solver.
    pub inner: S,
    /// First solve reported as timed out (0-based).
    pub n0: u64,
    /// First solve after the timeouts.
    pub n1: u64,
    /// Solves whose status was altered.
    pub fired: FireCount,
    n: u64,
}

impl<S> TimeoutSolver<S> {
    /// `inner` with solves `[n0, n1)` reported as timed out.
    pub fn new(inner: S, n0: u64, n1: u64, fired: FireCount) -> Self {
        Self {
            inner,
            n0,
            n1,
            fired,
            n: 0,
        }
    }

    /// Solves so far.
    pub fn solves(&self) -> u64 {
        self.n
    }
}

impl<S: qube_ocp::qp::QpSolver<4, 1>> qube_ocp::qp::QpSolver<4, 1> for TimeoutSolver<S> {
    fn solve(
        &mut self,
        qp: &qube_ocp::qp::OcpQp<4, 1>,
        warm: Option<&qube_ocp::qp::OcpSolution<4, 1>>,
        sol: &mut qube_ocp::qp::OcpSolution<4, 1>,
    ) -> qube_ocp::qp::QpInfo {
        let mut info = self.inner.solve(qp, warm, sol);
        if self.n >= self.n0 && self.n < self.n1 {
            info.status = qube_ocp::qp::QpStatus::TimeLimit;
            self.fired.fetch_add(1, Ordering::Relaxed);
        }
        self.n += 1;
        info
    }
    fn prepare(
        &mut self,
        qp: &qube_ocp::qp::OcpQp<4, 1>,
        warm: Option<&qube_ocp::qp::OcpSolution<4, 1>>,
    ) {
        self.inner.prepare(qp, warm)
    }
    fn name(&self) -> &'static str {
        self.inner.name()
    }
}

impl<S: qube_mpc::ltv::BudgetedSolver> qube_mpc::ltv::BudgetedSolver for TimeoutSolver<S> {
    fn set_time_limit(&mut self, limit: Option<std::time::Duration>) {
        self.inner.set_time_limit(limit)
    }
}
