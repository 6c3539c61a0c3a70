//! Measurement validation in front of every estimator: each tick's two encoder angles are
//! checked before the estimators see them, and a rejected angle is predicted on the model
//! instead ([`qube_mpc::estimators::Estimator::correct`] without that channel) for a ride-through
//! window; only a rejection that outlasts the window latches a fault.
//!
//! Why: one bad sample (a NaN from the transport, a repeated stale frame, a glitch of a
//! counter, a count that sticks for a few milliseconds) used to latch a fault and stop the
//! motor, so the pendulum fell although the next sample was fine. A real unit produces such
//! samples; the loop must ride through them and stop only for a fault that persists.
//!
//! The tests, per angle (0 arm, 1 pendulum), in order:
//!
//! 1. **Stale** (both angles): the read failed or the device's hardware timestamp did not
//!    advance (a repeated frame).
//! 2. **Non-finite**: NaN or infinite.
//! 3. **Implausible jump**: the angle moved further from its extrapolation (the last accepted
//!    value moved on at its measured rate) than any input can move it in the time since:
//!    `jump_counts` counts for quantisation and noise, plus the rate's quantisation (one count
//!    over the interval it was measured on) times the elapsed time, plus `1/2 A t^2` with `A`
//!    the model's largest acceleration of that angle at the current rates under any voltage
//!    within the hardware limit (+-15 V), times `accel_margin`.
//! 4. **Frozen count**: while an angle's count holds (the same value as the last accepted),
//!    its motion since the last change is predicted from the model's equation of motion for
//!    that angle, driven by the other, measured angle (pendulum: `jpp a'' = -h cos(a) t'' -
//!    mp lp g sin(a) + ...`, twice integrated with the count held; arm: its momentum
//!    `J t' + h cos(a) a'` changes only by the motor and cable torques, less what static
//!    friction can hold). A prediction beyond `frozen_counts` (plus the rate and model
//!    uncertainty of the prediction, which grow with the hold) says the count is frozen
//!    while the model predicts motion. The running estimators cannot see this themselves:
//!    they correct with the held count, which pulls their own prediction onto it (and the
//!    filtered derivative has no model).
//! 5. **Frozen count, curvature** (same hold): the pendulum's own equation of motion,
//!    `jpp a'' + h cos(a) t'' = -mp lp g sin(a) - Bp a' + jpp sin(a) cos(a) t'^2`, has no
//!    motor, friction or delay in it, so it must hold between the two measured angles
//!    whatever the controller does. Integrated twice over the hold with one count held, the
//!    other angle's measured motion minus the doubly integrated gravity must be a straight
//!    line in time (its slope is the unknown rates at the change): `e(t) = r t` up to the
//!    count's cell. Three points of the hold (its start, middle and now) eliminate `r`, so
//!    the test needs no rate at all, and its evidence grows with the curvature of the other
//!    angle's motion, i.e. with the input the controller applies. This is what catches a
//!    pendulum count frozen while balancing: the estimate then believes a still pendulum and
//!    the stabiliser drives the arm ever harder to correct a false alpha error, a motion the
//!    coupled model says must have moved the pendulum; test 4 cannot see it because the
//!    arm's rate at the change is only known to a count per period, which it must allow for
//!    over the whole hold. The allowance is `frozen_counts / 2` counts of quantisation and
//!    noise on each sample of both angles, the model terms' relative uncertainty
//!    `frozen_curve_tol` (of the combination, not of each term: the error of a scaled
//!    coefficient is that fraction of the scaled curvature), and the gravity of an angle
//!    anywhere within its count's cell. Once this test has fired, the rest of the hold is
//!    rejected: the evidence against the held value does not go away while it holds.
//!
//! A device that caught up after a loop stall hands over a sample several periods newer
//! ([`qube_plant::device::QubeIo::skipped_samples`]): the tests and the estimators use the
//! true elapsed periods, so the larger step is not a jump.
//!
//! The validator only reads fixed-size state: nothing allocates on the tick.

use crate::types::Fault;
use qube_plant::device::RawSample;
use qube_plant::files::KeyError;
use qube_plant::sim::DEVICE_CLIP_V;
use qube_plant::{Model, Params, State};
use serde::{Deserialize, Serialize};

/// Why an angle was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rejection {
    /// No fresh sample: the read failed or the hardware timestamp did not advance.
    Stale,
    /// NaN or infinite.
    NonFinite,
    /// A jump no bounded input can cause in the time since the last accepted sample.
    Implausible,
    /// The count holds while the model predicts motion.
    Frozen,
}

impl Rejection {
    /// Every cause, in the order of the summary's table.
    pub const ALL: [Rejection; 4] = [
        Rejection::Stale,
        Rejection::NonFinite,
        Rejection::Implausible,
        Rejection::Frozen,
    ];

    /// The cause's name in logs and the summary.
    pub fn as_str(self) -> &'static str {
        match self {
            Rejection::Stale => "stale",
            Rejection::NonFinite => "non_finite",
            Rejection::Implausible => "implausible",
            Rejection::Frozen => "frozen",
        }
    }

    /// The fault latched when this rejection outlasts the ride-through window.
    pub fn fault(self) -> Fault {
        match self {
            Rejection::Stale => Fault::StaleMeasurement,
            Rejection::NonFinite => Fault::NonFiniteMeasurement,
            Rejection::Implausible => Fault::ImplausibleMeasurement,
            Rejection::Frozen => Fault::EncoderFrozen,
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// The validation's thresholds (`[safety.validation]`); the ride-through window is
/// `[safety] ride_through_ticks`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValidationConfig {
    /// Quantisation and noise allowance of the jump test \[counts\].
    pub jump_counts: f64,
    /// Factor on the model's acceleration bound in the jump test (parameter spread,
    /// unmodelled friction and disturbances).
    pub accel_margin: f64,
    /// A held count is frozen when the model predicts it moved further than this \[counts\]
    /// (plus the uncertainty terms below); 0 turns the frozen-count test off.
    pub frozen_counts: f64,
    /// Rate uncertainty of the prediction of a held count, beyond the rate's quantisation
    /// [rad/s]: the allowance grows by this times the hold's length.
    pub frozen_rate_tol: f64,
    /// Relative uncertainty of the model's terms in that prediction (parameter spread, the
    /// sub-count offset of the held angle, input delay), < 1: the allowance is this fraction
    /// of the summed size of the terms, so only a prediction whose terms agree is trusted.
    /// 0.7 keeps a balanced pendulum (whose arm motion and gravity nearly cancel) from ever
    /// tripping the test on the shipped +-10 % campaigns.
    pub frozen_model_tol: f64,
    /// Factor on the design's static friction torque `tau_s` that may hold the arm still
    /// against the motor torque in the arm's frozen-count test.
    pub friction_margin: f64,
    /// Relative uncertainty of the model's coefficients in the curvature test of a held count
    /// (the coupling `h / jpp` and gravity `mp lp g / jpp`, < 1). Both move by about 3 % on
    /// the shipped +-10 % spread (`mp` and `Jp` enter numerator and denominator); 0.25 leaves
    /// room for a unit further off.
    pub frozen_curve_tol: f64,
}

impl Default for ValidationConfig {
    fn default() -> Self {
        Self {
            jump_counts: 4.0,
            accel_margin: 2.0,
            frozen_counts: 3.0,
            frozen_rate_tol: 0.5,
            frozen_model_tol: 0.7,
            friction_margin: 3.0,
            frozen_curve_tol: 0.25,
        }
    }
}

impl ValidationConfig {
    /// Check the values (finite, positive bounds; the message names the key).
    pub fn validate(&self) -> Result<(), KeyError> {
        let pos = [
            ("jump_counts", self.jump_counts),
            ("accel_margin", self.accel_margin),
        ];
        for (k, v) in pos {
            if !(v > 0.0 && v.is_finite()) {
                return Err(KeyError::new(
                    format!("validation.{k}"),
                    format!("must be > 0, got {v}"),
                ));
            }
        }
        let nonneg = [
            ("frozen_counts", self.frozen_counts),
            ("frozen_rate_tol", self.frozen_rate_tol),
            ("frozen_model_tol", self.frozen_model_tol),
            ("friction_margin", self.friction_margin),
            ("frozen_curve_tol", self.frozen_curve_tol),
        ];
        for (k, v) in nonneg {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(KeyError::new(
                    format!("validation.{k}"),
                    format!("must be >= 0, got {v}"),
                ));
            }
        }
        for (k, v) in [
            ("frozen_model_tol", self.frozen_model_tol),
            ("frozen_curve_tol", self.frozen_curve_tol),
        ] {
            if v >= 1.0 {
                // The allowance would cover every prediction: the test could never fire.
                return Err(KeyError::new(
                    format!("validation.{k}"),
                    format!("must be < 1, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// One tick's sample as the validation sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleIn<'a> {
    /// Sample periods since the previous tick's sample (1; more after the device skipped
    /// samples to catch up after a stall).
    pub periods: u32,
    /// The raw sample (None: the read failed).
    pub raw: Option<&'a RawSample>,
    /// The encoder angles `[theta, alpha]` in model units (before any test signal is added).
    pub y: [f64; 2],
    /// The estimate the controller used on the previous tick.
    pub x_prev: State,
    /// The voltage applied over the period(s) before this sample \[V\].
    pub u_prev: f64,
}

/// What the validation decided for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// Per angle: use it for the measurement update.
    pub valid: [bool; 2],
    /// Per angle: why it was rejected.
    pub cause: [Option<Rejection>; 2],
    /// Per angle: consecutive rejected ticks, this one included (0: accepted).
    pub run: [u32; 2],
    /// A rejection outlasted the ride-through window: latch this fault.
    pub latch: Option<Fault>,
    /// This tick ended a ride-through: every angle is valid again after this many rejected
    /// ticks (the longest run).
    pub ridden_through: Option<u32>,
    /// Per angle: the tested deviation and its bound \[rad\] (NaN where no test ran).
    pub residual: [f64; 2],
    /// The bound each deviation was tested against \[rad\] (NaN: no test ran).
    pub bound: [f64; 2],
}

impl Verdict {
    /// Some angle was rejected on this tick.
    pub fn rejected(&self) -> bool {
        !(self.valid[0] && self.valid[1])
    }
}

/// Counts over the run, for the summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct ValidationStats {
    /// Ticks with at least one angle rejected.
    pub rejected_samples: u64,
    /// Rejected angle-ticks by cause (`stale`, `non_finite`, `implausible`, `frozen`).
    pub rejected_by_cause: [u64; 4],
    /// Ride-throughs: rejections that ended with valid samples inside the window.
    pub ridden_through: u64,
    /// The longest ride-through \[ticks\].
    pub longest_ride_through: u32,
}

impl ValidationStats {
    /// `(cause, count)` for the causes that occurred.
    pub fn by_cause(&self) -> impl Iterator<Item = (Rejection, u64)> + '_ {
        Rejection::ALL
            .into_iter()
            .map(|r| (r, self.rejected_by_cause[r.index()]))
            .filter(|(_, n)| *n > 0)
    }
}

/// The prediction of a held count since its last change (see the module docs, test 4).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Hold {
    active: bool,
    /// The other angle and the rates at the last change.
    other0: f64,
    rate0: f64,
    other_rate0: f64,
    /// Pendulum: the doubly integrated gravity/centripetal terms (value, rate).
    d: f64,
    d_rate: f64,
    /// Arm: momentum at the change, drive impulse since, predicted displacement, and the
    /// integrated size of the momentum terms (for the model uncertainty).
    p0: f64,
    impulse: f64,
    disp: f64,
    size: f64,
    /// The prediction's last value and size of its terms [rad].
    pred: f64,
    terms: f64,
    /// The curvature test (module docs, test 5): started, the last period of the hold recorded, the
    /// other angle at the change and on the last tested tick, the coupling part of `e` on
    /// that tick, the doubly integrated model acceleration (value, rate), the largest
    /// squared arm rate seen, and whether the test has fired on this hold.
    c_started: bool,
    c_n: u64,
    c_other0: f64,
    c_other: f64,
    c_lhs: f64,
    c_d: f64,
    c_d_rate: f64,
    c_w2: f64,
    c_fired: bool,
}

/// The curvature test's answer on one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Curvature {
    /// (residual, allowance) [rad]; NaN before the hold has a middle point.
    test: (f64, f64),
    /// The test has fired on this hold (now or earlier).
    fired: bool,
}

/// Per-angle state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Track {
    primed: bool,
    /// A second sample was accepted after priming: the rate is measured (until then the jump
    /// and hold tests have no rate to extrapolate with, e.g. after a reset while swinging).
    rate_known: bool,
    /// Last accepted value, the period it was accepted in, its rate for the extrapolation and
    /// the interval that rate was measured on [s].
    y: f64,
    p_seen: u64,
    rate: f64,
    rate_dt: f64,
    /// The last change of value: its period, and the rate / interval measured at it.
    p_change: u64,
    change_rate: f64,
    change_dt: f64,
    run: u32,
    cause: Option<Rejection>,
    hold: Hold,
}

/// The validation of one run (see the module docs). Built once; [`Self::check`] runs every
/// tick and does not allocate.
#[derive(Debug, Clone)]
pub struct MeasurementValidator {
    cfg: ValidationConfig,
    ride_through: u32,
    model: Model,
    ts: f64,
    /// One encoder count [rad].
    q: f64,
    /// Static friction torque the arm's hold may absorb [N m].
    tau_hold: f64,
    period: u64,
    last_t_hw: Option<f64>,
    track: [Track; 2],
    /// Per angle, [`CURVE_TICKS`] periods of the current hold for the curvature test: the
    /// coupling part of `e` and the doubly integrated model acceleration (allocated once).
    curve: Box<[[f64; 2]]>,
    /// Per angle, whether the frozen-count tests (4 and 5) apply: not with a link held
    /// ([`Self::with_link_held`]), where a count that holds is the experiment.
    frozen_tests: [bool; 2],
    stats: ValidationStats,
}

/// Periods of a hold the curvature test records: its middle point is taken from this record,
/// so holds up to twice this long are tested at their middle, longer ones at this point.
const CURVE_TICKS: usize = 1024;

/// A measurement validation that cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ValidatorError {
    /// A `[safety.validation]` value out of range.
    #[error(transparent)]
    Config(#[from] KeyError),
    /// The loop's sample time is not positive.
    #[error("sample time must be > 0, got {0}")]
    SampleTime(f64),
    /// The encoders' resolution is not positive.
    #[error("encoder resolution must be > 0 rad/count, got {0}")]
    Resolution(f64),
}

impl MeasurementValidator {
    /// For a loop of period `ts` on the design parameters `p` with encoders of `rad_per_count`;
    /// `ride_through_ticks` rejected ticks in a row are ridden through, one more latches.
    pub fn new(
        cfg: ValidationConfig,
        ride_through_ticks: u32,
        p: &Params,
        ts: f64,
        rad_per_count: f64,
    ) -> Result<Self, ValidatorError> {
        cfg.validate()?;
        if !(ts > 0.0 && ts.is_finite()) {
            return Err(ValidatorError::SampleTime(ts));
        }
        if !(rad_per_count > 0.0 && rad_per_count.is_finite()) {
            return Err(ValidatorError::Resolution(rad_per_count));
        }
        Ok(Self {
            cfg,
            ride_through: ride_through_ticks,
            model: Model::new(p),
            ts,
            q: rad_per_count,
            tau_hold: p.tau_s.max(0.0) * cfg.friction_margin,
            period: 0,
            last_t_hw: None,
            track: [Track::default(); 2],
            curve: vec![[0.0; 2]; 2 * CURVE_TICKS].into_boxed_slice(),
            frozen_tests: [true; 2],
            stats: ValidationStats::default(),
        })
    }

    /// The rig of an identification experiment with one link immobilised
    /// ([`qube_plant::sim::Hold`]): the frozen-count tests judge a held count by the free
    /// rig's equations of motion, which a held link does not follow (its count holds because
    /// it is held; with the pendulum held to the arm, the pendulum's own equation is not the
    /// arm's). So with a link held they are off for both angles; the stale, non-finite and
    /// implausible-jump tests stay.
    pub fn with_link_held(mut self, hold: qube_plant::sim::Hold) -> Self {
        self.frozen_tests = [hold == qube_plant::sim::Hold::None; 2];
        self
    }

    /// The settings.
    pub fn config(&self) -> &ValidationConfig {
        &self.cfg
    }

    /// The counts so far.
    pub fn stats(&self) -> &ValidationStats {
        &self.stats
    }

    /// The ride-through window \[ticks\].
    pub fn ride_through_ticks(&self) -> u32 {
        self.ride_through
    }

    /// Forget the history (after an explicit reset of a latched fault).
    pub fn reset(&mut self) {
        self.last_t_hw = None;
        self.track = [Track::default(); 2];
    }

    /// The largest acceleration of each angle [rad/s^2] the model allows at the rates of `x`
    /// under any voltage within the hardware limit, times `accel_margin`.
    fn accel_bound(&self, y: [f64; 2], x: &State) -> [f64; 2] {
        let s = State::new(y[0], y[1], x[2], x[3]);
        let mut a = [0.0f64; 2];
        for v in [-DEVICE_CLIP_V, DEVICE_CLIP_V] {
            let acc = self.model.accel_with_torque(&s, v, 0.0);
            a[0] = a[0].max(acc[0].abs());
            a[1] = a[1].max(acc[1].abs());
        }
        [a[0] * self.cfg.accel_margin, a[1] * self.cfg.accel_margin]
    }

    /// Check one tick's sample (see the module docs).
    pub fn check(&mut self, s: &SampleIn) -> Verdict {
        let periods = s.periods.max(1) as u64;
        self.period += periods;
        let fresh = self.observe_freshness(s.raw);
        let mut v = Verdict {
            valid: [true; 2],
            cause: [None; 2],
            run: [0; 2],
            latch: None,
            ridden_through: None,
            residual: [f64::NAN; 2],
            bound: [f64::NAN; 2],
        };
        let prev = self.track;
        let abound = if prev[0].primed && prev[1].primed {
            self.accel_bound([prev[0].y, prev[1].y], &s.x_prev)
        } else {
            [f64::INFINITY; 2]
        };
        let mut held = [false; 2];
        for j in 0..2 {
            let y = s.y[j];
            let t = prev[j];
            let cause = if !fresh {
                Some(Rejection::Stale)
            } else if !y.is_finite() {
                Some(Rejection::NonFinite)
            } else if !t.primed || !t.rate_known {
                None
            } else if y == t.y {
                // The count holds: is that consistent with the model?
                let (r, b) = self.hold_test(j, s, &prev, periods);
                held[j] = true;
                v.residual[j] = r;
                v.bound[j] = b;
                let on = self.cfg.frozen_counts > 0.0 && self.frozen_tests[j];
                (on && !(r.abs() <= b)).then_some(Rejection::Frozen)
            } else {
                let h = (self.period - t.p_seen) as f64 * self.ts;
                let pred = t.y + t.rate * h;
                let b = self.cfg.jump_counts * self.q
                    + self.q / t.rate_dt.max(self.ts) * h
                    + 0.5 * abound[j] * h * h;
                v.residual[j] = y - pred;
                v.bound[j] = b;
                (!((y - pred).abs() <= b)).then_some(Rejection::Implausible)
            };
            v.cause[j] = cause;
            v.valid[j] = cause.is_none();
        }
        // The curvature test of a held count reads the other angle of this tick: only once
        // that angle is accepted (a glitch of one encoder must not condemn the other's hold).
        if self.cfg.frozen_counts > 0.0 {
            for j in 0..2 {
                if !held[j] || !self.frozen_tests[j] {
                    continue;
                }
                let c = self.curvature_test(j, s, &prev, v.valid[1 - j]);
                if c.fired {
                    v.cause[j] = Some(Rejection::Frozen);
                    v.valid[j] = false;
                    (v.residual[j], v.bound[j]) = c.test;
                }
            }
        }
        // Book-keeping after both decisions (each test used the other angle's previous state).
        let mut latch = None;
        let mut ended = 0u32;
        for j in 0..2 {
            let y = s.y[j];
            let held = fresh && self.track[j].primed && y == self.track[j].y;
            let tr = &mut self.track[j];
            if let Some(c) = v.cause[j] {
                tr.run += 1;
                tr.cause = Some(c);
                self.stats.rejected_by_cause[c.index()] += 1;
                if c == Rejection::Frozen && tr.p_seen != tr.p_change {
                    // The held samples accepted since the change told nothing: extrapolate
                    // from the change again.
                    tr.p_seen = tr.p_change;
                    tr.rate = tr.change_rate;
                    tr.rate_dt = tr.change_dt;
                }
                if tr.run > self.ride_through && latch.is_none() {
                    latch = Some(c.fault());
                }
                v.run[j] = tr.run;
                continue;
            }
            ended = ended.max(tr.run);
            tr.run = 0;
            tr.cause = None;
            let p = self.period;
            if !tr.primed {
                *tr = Track {
                    primed: true,
                    y,
                    p_seen: p,
                    rate: 0.0,
                    rate_dt: self.ts,
                    p_change: p,
                    change_rate: 0.0,
                    change_dt: self.ts,
                    ..Track::default()
                };
            } else if held {
                // Still within the count's cell: no motion since the last sample.
                tr.rate_known = true;
                tr.p_seen = p;
                tr.rate = 0.0;
                tr.rate_dt = (p - tr.p_change) as f64 * self.ts;
            } else {
                let dt = (p - tr.p_change) as f64 * self.ts;
                let rate = (y - tr.y) / dt;
                tr.rate_known = true;
                tr.y = y;
                tr.p_seen = p;
                tr.rate = rate;
                tr.rate_dt = dt;
                tr.p_change = p;
                tr.change_rate = rate;
                tr.change_dt = dt;
                tr.hold = Hold::default();
            }
        }
        if v.rejected() {
            self.stats.rejected_samples += 1;
        } else if ended > 0 {
            v.ridden_through = Some(ended);
            self.stats.ridden_through += 1;
            self.stats.longest_ride_through = self.stats.longest_ride_through.max(ended);
        }
        v.latch = latch;
        v
    }

    /// Freshness of the sample: the read succeeded and its hardware timestamp advanced.
    fn observe_freshness(&mut self, raw: Option<&RawSample>) -> bool {
        let fresh = match raw {
            None => false,
            Some(r) => match (r.t_hw, self.last_t_hw) {
                (Some(t), Some(t0)) => t > t0,
                _ => true,
            },
        };
        if let Some(t) = raw.and_then(|r| r.t_hw) {
            self.last_t_hw = Some(t);
        }
        fresh
    }

    /// The curvature test of angle `j`'s held count (see the module docs, test 5): record
    /// this tick's point of the hold (when the other angle of this tick was accepted) and test
    /// it against the hold's start and middle. Runs after [`Self::hold_test`] has started the
    /// hold.
    fn curvature_test(
        &mut self,
        j: usize,
        s: &SampleIn,
        prev: &[Track; 2],
        other_ok: bool,
    ) -> Curvature {
        let m = self.model;
        let ts = self.ts;
        let q = self.q;
        let cfg = self.cfg;
        let o = prev[1 - j];
        let tr = &mut self.track[j];
        let n = self.period - tr.p_change;
        let held = tr.y;
        let h = &mut tr.hold;
        let rec = &mut self.curve[j * CURVE_TICKS..(j + 1) * CURVE_TICKS];
        if !h.c_started {
            // First tested tick of this hold: the record starts at the change.
            h.c_started = true;
            h.c_other0 = o.y;
            h.c_other = o.y;
            rec[0] = [0.0; 2];
        }
        let none = Curvature {
            test: (f64::NAN, f64::NAN),
            fired: h.c_fired,
        };
        if !other_ok {
            // Nothing to record; the next tested tick interpolates over this one.
            return none;
        }
        let other = s.y[1 - j];
        // The pendulum angle of the coupling and gravity: the held count, or the measured
        // pendulum under a held arm (whose rate is then ~0: no centripetal term).
        let alpha = if j == 1 { held } else { other };
        let (sa, ca) = alpha.sin_cos();
        let kc = m.h * ca / m.jpp;
        let w2 = if j == 1 {
            s.x_prev[2] * s.x_prev[2]
        } else {
            0.0
        };
        h.c_w2 = h.c_w2.max(w2);
        let acc = (-m.gp * sa + m.jpp * sa * ca * w2) / m.jpp;
        // The other angle's part of `e`: the coupled arm motion under a held pendulum, the
        // pendulum's own motion under a held arm; with the pendulum measured, its damping
        // `-Bp/jpp a'` integrates exactly to the change of angle.
        let lhs = if j == 1 {
            kc * (other - h.c_other0)
        } else {
            other - h.c_other0
        };
        let damp = if j == 1 {
            0.0
        } else {
            -m.bp / m.jpp * (other - h.c_other)
        };
        // Position before rate (Stoermer-Verlet): the second difference of `d` over three
        // samples is `acc` at the middle one times `ts^2`, as the samples' own second
        // difference is; the other order lags the acceleration by a period, an error of
        // `ts` times the rate's change that a fast swing would show as curvature.
        let gap = n.saturating_sub(h.c_n).max(1);
        for i in 1..=gap {
            let f = i as f64 / gap as f64;
            h.c_d += h.c_d_rate * ts;
            h.c_d_rate += acc * ts + damp / gap as f64;
            let k = (h.c_n + i) as usize;
            if k < CURVE_TICKS {
                rec[k] = [h.c_lhs + (lhs - h.c_lhs) * f, h.c_d];
            }
        }
        h.c_n = n;
        h.c_lhs = lhs;
        h.c_other = other;
        let mid = ((n / 2) as usize).min(CURVE_TICKS - 1);
        if mid == 0 {
            return none;
        }
        // e(0) = 0, e(t_m), e(t_n): `e_n - rho e_m` is free of the linear term.
        let (tn, tm) = (n as f64 * ts, mid as f64 * ts);
        let rho = tn / tm;
        let [lhs_m, d_m] = rec[mid];
        let lhs_c = lhs - rho * lhs_m;
        let d_c = h.c_d - rho * d_m;
        let resid = lhs_c - d_c;
        // Quantisation and noise: weights 1, rho, rho - 1 on the samples of both angles.
        let meas = cfg.frozen_counts * q * (1.0 + kc.abs()) * rho;
        let model = cfg.frozen_curve_tol * (if j == 1 { lhs_c.abs() } else { 0.0 } + d_c.abs());
        // Gravity and centripetal terms of an angle anywhere in its cell: an acceleration
        // error of at most `a_q`, which the combination weighs by `t_n (t_n - t_m) / 2`.
        let a_q = (m.gp / m.jpp + h.c_w2) * q;
        let band = meas + model + 0.5 * a_q * tn * (tn - tm);
        if !(resid.abs() <= band) {
            h.c_fired = true;
        }
        Curvature {
            test: (resid, band),
            fired: h.c_fired,
        }
    }

    /// Advance the prediction of angle `j`'s held count by `periods` and return (predicted
    /// motion since the last change, allowance) [rad].
    fn hold_test(&mut self, j: usize, s: &SampleIn, prev: &[Track; 2], periods: u64) -> (f64, f64) {
        let m = self.model;
        let ts = self.ts;
        let t = prev[j];
        let o = prev[1 - j];
        // The other angle now: this tick's reading when usable, else its last accepted value.
        let other = if s.y[1 - j].is_finite() {
            s.y[1 - j]
        } else {
            o.y
        };
        let tau = (self.period - t.p_change) as f64 * ts;
        let h = &mut self.track[j].hold;
        if !h.active {
            *h = Hold {
                active: true,
                other0: o.y,
                rate0: t.change_rate,
                other_rate0: o.rate,
                ..Hold::default()
            };
            if j == 0 {
                let (sa, ca) = o.y.sin_cos();
                h.p0 = (m.jtot + m.jpp * sa * sa) * t.change_rate + m.h * ca * s.x_prev[3];
            }
        }
        let rate_q = self.q / t.change_dt.max(ts);
        if j == 1 {
            // Pendulum held at alpha_f, driven by the measured arm.
            let (sf, cf) = t.y.sin_cos();
            let acc =
                (-m.gp * sf + m.jpp * sf * cf * s.x_prev[2] * s.x_prev[2] - m.bp * h.rate0) / m.jpp;
            for _ in 0..periods {
                h.d_rate += acc * ts;
                h.d += h.d_rate * ts;
            }
            let k = m.h * cf / m.jpp;
            let own = h.rate0 * tau;
            let arm = -k * (other - h.other0 - h.other_rate0 * tau);
            h.pred = own + arm + h.d;
            h.terms = own.abs() + arm.abs() + h.d.abs();
            let band = self.cfg.frozen_counts * self.q
                + (rate_q + k.abs() * self.q / o.change_dt.max(ts) + self.cfg.frozen_rate_tol)
                    * tau
                + 0.5 * (m.gp / m.jpp) * self.q * tau * tau
                + self.cfg.frozen_model_tol * h.terms;
            (h.pred, band)
        } else {
            // Arm held at theta_f: its momentum J theta' + h cos(alpha) alpha' changes by the
            // motor and cable torques; static friction may absorb up to tau_hold.
            let (sa, ca) = other.sin_cos();
            let jt = m.jtot + m.jpp * sa * sa;
            let drive = m.kv * s.u_prev - m.ks * t.y;
            for _ in 0..periods {
                h.impulse += drive * ts;
                let coupling = m.h * ca * s.x_prev[3];
                let q_free = h.p0 + h.impulse - coupling;
                let held = self.tau_hold * tau;
                let excess = q_free.signum() * (q_free.abs() - held).max(0.0);
                h.disp += excess / jt * ts;
                h.size += (h.p0.abs() + h.impulse.abs() + coupling.abs()) / jt * ts;
            }
            h.pred = h.disp;
            h.terms = h.size;
            let band = self.cfg.frozen_counts * self.q
                + (rate_q + self.cfg.frozen_rate_tol) * tau
                + self.cfg.frozen_model_tol * h.terms;
            (h.pred, band)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TS: f64 = 0.002;

    fn q() -> f64 {
        std::f64::consts::TAU / 2048.0
    }

    fn validator() -> MeasurementValidator {
        MeasurementValidator::new(ValidationConfig::default(), 10, &Params::default(), TS, q())
            .unwrap()
    }

    /// The frozen-count test with a model tolerance of 0.3. At the default 0.7 (chosen so that
    /// no fault-free campaign run trips it) these two cases are not detected: the tolerance
    /// covers the pendulum's own-rate extrapolation up to about 7 rad/s and the driven arm.
    fn tight_validator() -> MeasurementValidator {
        let cfg = ValidationConfig {
            frozen_model_tol: 0.3,
            ..ValidationConfig::default()
        };
        MeasurementValidator::new(cfg, 10, &Params::default(), TS, q()).unwrap()
    }

    fn raw(k: u64) -> RawSample {
        RawSample {
            t_hw: Some(k as f64 * TS),
            ..RawSample::default()
        }
    }

    /// Quantise like the encoders (floor to a count).
    fn quant(x: f64) -> f64 {
        (x / q()).floor() * q()
    }

    fn sample<'a>(r: &'a RawSample, y: [f64; 2], x: State) -> SampleIn<'a> {
        SampleIn {
            periods: 1,
            raw: Some(r),
            y,
            x_prev: x,
            u_prev: 0.0,
        }
    }

    /// A physical trajectory for the tests: the arm prescribed as `(t, t', t'')` of time, the
    /// pendulum from `(a0, a0')` on the model's equation of motion driven by it. Each tick's
    /// true state.
    fn trajectory(a0: [f64; 2], arm: impl Fn(f64) -> [f64; 3], ticks: u64) -> Vec<State> {
        let m = Model::new(&Params::default());
        let mut a = a0;
        (0..ticks)
            .map(|k| {
                let t = k as f64 * TS;
                let th = arm(t);
                let x = State::new(th[0], a[0], th[1], a[1]);
                a = pendulum_step(&m, a, th[1], th[2], TS);
                x
            })
            .collect()
    }

    #[test]
    fn smooth_motion_is_accepted_and_glitches_are_rejected() {
        let mut v = validator();
        // The arm at up to 1.5 rad/s, the pendulum swinging over the top at up to 15 rad/s.
        let xs = trajectory(
            [1.0, 15.0],
            |t| {
                let s = (3.0 * t).sin_cos();
                [0.5 * s.0, 1.5 * s.1, -4.5 * s.0]
            },
            2000,
        );
        assert!(xs.iter().any(|x| x[3].abs() > 14.0));
        for (k, x) in xs.iter().enumerate() {
            let r = raw(k as u64);
            let mut yk = [quant(x[0]), quant(x[1])];
            if k == 700 {
                yk[1] += 200.0 * q();
            }
            if k == 1300 {
                yk[0] -= 40.0 * q();
            }
            let d = v.check(&sample(&r, yk, *x));
            match k {
                700 => assert_eq!(d.cause, [None, Some(Rejection::Implausible)], "{d:?}"),
                1300 => assert_eq!(d.cause, [Some(Rejection::Implausible), None], "{d:?}"),
                _ => assert!(!d.rejected(), "tick {k}: {d:?}"),
            }
            assert_eq!(d.latch, None);
            if k == 701 || k == 1301 {
                assert_eq!(d.ridden_through, Some(1));
            }
        }
        assert_eq!(v.stats().rejected_samples, 2);
        assert_eq!(v.stats().ridden_through, 2);
    }

    #[test]
    fn stale_and_non_finite_samples_ride_through_then_latch() {
        let mut v = validator();
        let x = State::zeros();
        let y = [0.0, 0.0];
        let r0 = raw(0);
        assert!(!v.check(&sample(&r0, y, x)).rejected());
        // Ten stale ticks (the timestamp repeats) are ridden through ...
        for i in 1..=10 {
            let d = v.check(&sample(&r0, y, x));
            assert_eq!(d.cause, [Some(Rejection::Stale); 2]);
            assert_eq!((d.run, d.latch), ([i; 2], None));
        }
        let r = raw(11);
        assert_eq!(v.check(&sample(&r, y, x)).ridden_through, Some(10));
        // ... a failed read is stale too, and the eleventh rejected tick latches.
        for i in 1..=11 {
            let yn = [0.0, f64::NAN];
            let r = raw(11 + i);
            let d = if i % 2 == 0 {
                v.check(&SampleIn {
                    raw: None,
                    ..sample(&r, yn, x)
                })
            } else {
                v.check(&sample(&r, yn, x))
            };
            assert!(!d.valid[1]);
            // The fault latches once, on the first tick beyond the window.
            let want = (i == 11).then_some(Fault::NonFiniteMeasurement);
            if i <= 10 {
                assert_eq!(d.latch, None, "tick {i}");
            } else {
                assert_eq!(d.latch, want);
            }
        }
    }

    #[test]
    fn skipped_periods_widen_the_jump_bound() {
        // The pendulum swinging through the bottom at 10 rad/s under a still arm: a sample 6
        // periods later is ~60 mrad further, which is an implausible jump for one period but
        // not for six.
        let mut a = validator();
        let mut b = validator();
        let xs = trajectory([-0.5, 10.0], |_| [0.0; 3], 57);
        let y = |k: usize| [0.0, quant(xs[k][1])];
        for k in 0..50 {
            let r = raw(k as u64);
            a.check(&sample(&r, y(k), xs[k]));
            b.check(&sample(&r, y(k), xs[k]));
        }
        let r = raw(56);
        let one = a.check(&sample(&r, y(56), xs[49]));
        let six = b.check(&SampleIn {
            periods: 7,
            ..sample(&r, y(56), xs[49])
        });
        assert_eq!(one.cause[1], Some(Rejection::Implausible), "{one:?}");
        assert!(!six.rejected(), "{six:?}");
    }

    #[test]
    fn a_pendulum_count_frozen_while_swinging_is_caught_and_a_still_one_is_not() {
        // Swinging freely under a still arm (+-1.2 rad): the count freezes while the pendulum
        // passes the bottom at about 12.6 rad/s, as in a swing-up.
        let mut v = tight_validator();
        let xs = trajectory([-1.2, 0.0], |_| [0.0; 3], 500);
        let k_f = (250..500)
            .find(|&k| xs[k - 1][1] < 0.0 && xs[k][1] >= 0.0)
            .unwrap();
        assert!(xs[k_f][3] > 12.0, "{}", xs[k_f]);
        let mut first = None;
        for (k, x) in xs.iter().enumerate() {
            let a = xs[k.min(k_f)][1];
            let r = raw(k as u64);
            let d = v.check(&sample(&r, [0.0, quant(a)], *x));
            if k < k_f {
                assert!(!d.rejected(), "tick {k}: {d:?}");
            } else if d.cause[1] == Some(Rejection::Frozen) && first.is_none() {
                first = Some(k);
            }
        }
        let k = first.expect("frozen count not detected");
        assert!(k <= k_f + 10, "detected at tick {k} (frozen at {k_f})");
        // Hanging still with the arm still, the count holds for seconds: never frozen.
        let mut v = validator();
        for k in 0..3000u64 {
            let r = raw(k);
            let d = v.check(&sample(&r, [quant(0.01), quant(0.002)], State::zeros()));
            assert!(!d.rejected(), "tick {k}: {d:?}");
        }
    }

    #[test]
    fn an_arm_count_frozen_under_drive_is_caught_and_one_held_by_friction_is_not() {
        let p = Params::default();
        // 2 V on a still arm exceeds static friction (0.19 V) many times over.
        let mut v = tight_validator();
        let mut first = None;
        for k in 0..200u64 {
            let r = raw(k);
            let d = v.check(&SampleIn {
                u_prev: 2.0,
                ..sample(&r, [quant(0.1), 0.0], State::zeros())
            });
            if d.cause[0] == Some(Rejection::Frozen) && first.is_none() {
                first = Some(k);
            }
        }
        // Free, the arm would move 3 counts in about 10 ms.
        let k = first.expect("frozen arm count not detected");
        // Slow (tick 175 measured, 0.35 s): the static-friction allowance (`friction_margin`
        // times `tau_s`, growing with the hold) absorbs most of the drive's impulse at first.
        assert!(k < 200, "detected at tick {k}");
        // Below the friction the arm may stay: 0.15 V never trips.
        let mut v = validator();
        let small = 0.8 * p.tau_s / (p.Km / p.Rm);
        for k in 0..2000u64 {
            let r = raw(k);
            let d = v.check(&SampleIn {
                u_prev: small,
                ..sample(&r, [quant(0.1), 0.0], State::zeros())
            });
            assert!(!d.rejected(), "tick {k}: {d:?}");
        }
    }

    /// The pendulum's equation of motion driven by a prescribed arm: `(a, a')` after `dt` from
    /// `(a, a')` with the arm's `(t', t'')` (RK4 in 10 substeps, `t'` and `t''` held).
    fn pendulum_step(m: &Model, a: [f64; 2], w: f64, acc_arm: f64, dt: f64) -> [f64; 2] {
        let f = |x: [f64; 2]| {
            let (s, c) = x[0].sin_cos();
            let add = (-m.bp * x[1] - m.gp * s + m.jpp * s * c * w * w - m.h * c * acc_arm) / m.jpp;
            [x[1], add]
        };
        let h = dt / 10.0;
        let mut x = a;
        for _ in 0..10 {
            let k1 = f(x);
            let k2 = f([x[0] + 0.5 * h * k1[0], x[1] + 0.5 * h * k1[1]]);
            let k3 = f([x[0] + 0.5 * h * k2[0], x[1] + 0.5 * h * k2[1]]);
            let k4 = f([x[0] + h * k3[0], x[1] + h * k3[1]]);
            for i in 0..2 {
                x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        x
    }

    /// The curvature test (module docs, test 5) against the closed form of a pendulum held
    /// still near upright: `h cos(a) t'' = -mp lp g sin(a) + jpp sin(a) cos(a) t'^2`, the
    /// only arm motion under which the pendulum stays in its count. That arm motion is
    /// accepted for 1.5 s; the same count held while the arm accelerates at 5 or 20 rad/s^2
    /// (a stabiliser correcting a false alpha error) is frozen within 0.2 s, and only by
    /// the curvature test (the default rate and model tolerances cover it for test 4).
    #[test]
    fn a_pendulum_count_held_while_the_arm_accelerates_is_frozen_unless_gravity_explains_it() {
        let p = Params::default();
        let m = Model::new(&p);
        // 1.5 counts past upright, in the middle of the count's cell.
        let a = std::f64::consts::PI + 1.5 * q();
        let af = quant(a);
        assert!(af < a && a < af + q());
        let (sa, ca) = a.sin_cos();
        // The consistent arm: no rejection.
        let mut v = validator();
        let (mut th, mut w) = (0.0f64, 0.0f64);
        for k in 0..750u64 {
            let r = raw(k);
            let d = v.check(&sample(&r, [quant(th), af], State::new(th, a, w, 0.0)));
            assert!(!d.rejected(), "tick {k}: {d:?}");
            let acc = (-m.gp * sa + m.jpp * sa * ca * w * w) / (m.h * ca);
            th += w * TS + 0.5 * acc * TS * TS;
            w += acc * TS;
        }
        assert!(th.abs() > 0.3, "the arm moved {th} rad");
        // The arm accelerating with the pendulum count frozen.
        for acc in [5.0, 20.0] {
            let mut v = validator();
            let mut first = None;
            let (mut th, mut w) = (0.0f64, 0.0f64);
            for k in 0..200u64 {
                let r = raw(k);
                let d = v.check(&sample(&r, [quant(th), af], State::new(th, af, w, 0.0)));
                if d.cause[1] == Some(Rejection::Frozen) && first.is_none() {
                    first = Some(k);
                }
                if first.is_some() {
                    // The rest of the hold stays rejected, and latches after the window.
                    assert_eq!(d.cause[1], Some(Rejection::Frozen), "tick {k}");
                }
                if k == first.map_or(u64::MAX, |f| f + 10) {
                    assert_eq!(d.latch, Some(Fault::EncoderFrozen));
                }
                assert!(d.valid[0]);
                th += w * TS + 0.5 * acc * TS * TS;
                w += acc * TS;
            }
            let k = first.expect("frozen count not detected");
            assert!(k <= 100, "{acc} rad/s^2: detected at tick {k}");
        }
        // The pendulum held to the arm (an identification experiment, `hold = "pendulum"`):
        // the same held count under the same arm motion is the experiment, not a fault.
        let mut v = validator().with_link_held(qube_plant::sim::Hold::Pendulum);
        let (mut th, mut w) = (0.0f64, 0.0f64);
        for k in 0..200u64 {
            let r = raw(k);
            let d = v.check(&sample(&r, [quant(th), af], State::new(th, af, w, 0.0)));
            assert!(!d.rejected(), "held pendulum, tick {k}: {d:?}");
            th += w * TS + 0.5 * 20.0 * TS * TS;
            w += 20.0 * TS;
        }
    }

    /// The same test for a held arm count, read through the measured pendulum: a pendulum
    /// swinging freely under an arm held still is accepted for 3 s; an arm count frozen
    /// while the arm accelerates at 5 rad/s^2 is caught from the pendulum's response alone
    /// (no drive: test 4's motor model sees nothing).
    #[test]
    fn an_arm_count_frozen_while_the_pendulum_responds_is_caught() {
        let m = Model::new(&Params::default());
        let mut v = validator();
        let mut x = [0.8f64, 0.0];
        for k in 0..1500u64 {
            let r = raw(k);
            let d = v.check(&sample(
                &r,
                [quant(0.1), quant(x[0])],
                State::new(0.1, x[0], 0.0, x[1]),
            ));
            assert!(!d.rejected(), "tick {k}: {d:?}");
            x = pendulum_step(&m, x, 0.0, 0.0, TS);
        }
        let mut v = validator();
        let mut first = None;
        let (mut th, mut w, acc) = (0.1f64, 0.0f64, 5.0);
        let mut x = [0.0f64, 0.0];
        for k in 0..300u64 {
            let r = raw(k);
            let y = [quant(if k < 20 { th } else { 0.1 }), quant(x[0])];
            let d = v.check(&sample(&r, y, State::new(0.1, x[0], 0.0, x[1])));
            if k < 20 {
                assert!(!d.rejected(), "tick {k}: {d:?}");
            } else if d.cause[0] == Some(Rejection::Frozen) && first.is_none() {
                first = Some(k);
            }
            let a = if k < 20 { 0.0 } else { acc };
            x = pendulum_step(&m, x, w, a, TS);
            th += w * TS + 0.5 * a * TS * TS;
            w += a * TS;
        }
        let k = first.expect("frozen arm count not detected");
        assert!(k <= 150, "detected at tick {k}");
    }

    #[test]
    fn settings_are_validated() {
        let bad = ValidationConfig {
            jump_counts: 0.0,
            ..ValidationConfig::default()
        };
        let e = MeasurementValidator::new(bad, 10, &Params::default(), TS, q()).unwrap_err();
        assert!(
            matches!(&e, ValidatorError::Config(k) if k.key == "validation.jump_counts"),
            "{e}"
        );
        let bad = ValidationConfig {
            frozen_rate_tol: f64::NAN,
            ..ValidationConfig::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().key,
            "validation.frozen_rate_tol"
        );
        let bad = ValidationConfig {
            frozen_curve_tol: 1.0,
            ..ValidationConfig::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().key,
            "validation.frozen_curve_tol"
        );
    }
}
