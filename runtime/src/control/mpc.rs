//! The LTV-MPC of `qube_mpc::ltv` as a loop controller.
//!
//! - `engage` restarts the MPC at the current estimate; a trajectory reference starts its
//!   clock there (t = 0 of the trajectory = the engage time).
//! - `update` is the feedback phase only (estimate in, QP solve, first input out): the input
//!   leaves as soon as the QP is solved.
//! - `after_write` (the loop calls it right after the device write, inside the same tick) is
//!   the preparation phase for the next sample: shift, relinearise, rebuild the QP. It also
//!   ships the artefact of a failed tick, so the allocation that costs is off the input's
//!   path too. A loop that never calls `after_write` still works: the feedback prepares
//!   first when the preparation was skipped (`LtvMpc::feedback`), at the cost of latency.
//! - A set-point MPC follows `ControlInput::theta_ref` (the terminal DARE is recomputed when
//!   it changes; allocation-free).
//! - A tick that is not solved returns `Outcome::Failed(reason)` so the supervisor falls back
//!   in the same tick, and its QP is captured as a [`QpArtefact`] and sent (non-blocking,
//!   bounded; dropped and counted when full) to an [`ArtefactReceiver`] for the logger to write
//!   as an MCAP attachment. Capturing allocates, on failed ticks only.
//! - Statistics for the run summary ([`Controller::stats`]): feedback and preparation times,
//!   QP solve times and iterations of solved ticks (fixed histograms, filled without
//!   allocating), and the outcome counts by fallback reason.

use super::stats::{ControllerStats, Histogram, OutcomeCounts, TickInfo};
use super::{ControlInput, Controller, Outcome, Plan, Tuning, PLAN_POINTS};
use qube_mpc::ltv::{
    ArtefactError, BudgetedSolver, FallbackReason, LtvMpc, QpArtefact, Reference, TickOutcome,
};
use qube_plant::State;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::time::Instant;

/// A failed tick's artefact with the loop's tick index and time (the artefact's own `t` is
/// the MPC's clock, which restarts at every engage).
#[derive(Debug, Clone)]
pub struct LoopArtefact {
    /// The loop's tick index.
    pub k: u64,
    /// The loop's time of the tick \[s\].
    pub t: f64,
    /// The QP as the MPC saw it (reproducible offline: `qube mpc replay`).
    pub artefact: QpArtefact,
}

/// Where the failed ticks' artefacts arrive (the logger side).
pub type ArtefactReceiver = Receiver<LoopArtefact>;

/// Capacity of the artefact queue: a burst of failures beyond it is counted, not stored.
pub const ARTEFACT_QUEUE: usize = 64;

/// Time histograms: 1 us bins up to 20 ms (ten ticks; 80 kB each); longer samples land in the
/// last bin (their percentile reads 20000, the maximum stays exact).
const TIME_BINS: usize = 20_000;
/// Iteration histogram: one bin per iteration up to 1000.
const ITER_BINS: usize = 1000;
/// Tracking-error histograms in 0.01 deg bins up to 180 deg.
const TRACK_SCALE: f64 = 100.0;
const TRACK_BINS: usize = 18_000;

/// The MPC's per-tick statistics.
#[derive(Debug, Clone)]
pub struct MpcStats {
    /// `update` (feedback) wall time \[us\].
    pub feedback_us: Histogram,
    /// `after_write` preparation wall time \[us\].
    pub preparation_us: Histogram,
    /// QP solve wall time of solved ticks \[us\].
    pub solve_us: Histogram,
    /// QP iterations of solved ticks.
    pub iterations: Histogram,
    /// |theta - theta_ref|, |alpha - alpha_ref| of the estimate [0.01 deg].
    pub track_theta: Histogram,
    /// |alpha - alpha_ref| of the estimate [0.01 deg].
    pub track_alpha: Histogram,
    /// Solved ticks and fallbacks by reason.
    pub counts: OutcomeCounts,
}

impl MpcStats {
    fn new() -> Self {
        Self {
            feedback_us: Histogram::new(TIME_BINS),
            preparation_us: Histogram::new(TIME_BINS),
            solve_us: Histogram::new(TIME_BINS),
            iterations: Histogram::new(ITER_BINS),
            track_theta: Histogram::new(TRACK_BINS),
            track_alpha: Histogram::new(TRACK_BINS),
            counts: OutcomeCounts::default(),
        }
    }
}

/// The LTV-MPC behind the loop's controller trait.
pub struct MpcController<S: BudgetedSolver + Send> {
    mpc: LtvMpc<S>,
    name: &'static str,
    tx: SyncSender<LoopArtefact>,
    stats: MpcStats,
    theta_ref: f64,
    /// The last feedback failed and its artefact is not shipped yet.
    artefact_pending: bool,
    /// Loop tick and time of the last feedback.
    last_k: u64,
    last_t: f64,
    last_info: Option<TickInfo>,
    /// `[theta, alpha]` error from a trajectory reference on the last tick (None: a set
    /// point, or not run yet).
    tracking_error: Option<[f64; 2]>,
}

/// The supervisor's reason string for each fallback.
pub fn reason_str(r: FallbackReason) -> &'static str {
    match r {
        FallbackReason::Timeout => "mpc: QP timeout",
        FallbackReason::Infeasible => "mpc: QP infeasible",
        FallbackReason::NumericalError => "mpc: QP numerical error",
        FallbackReason::NaN => "mpc: NaN estimate or solution",
        FallbackReason::OutsideCatchSet => "mpc: outside catch set",
    }
}

impl<S: BudgetedSolver + Send> MpcController<S> {
    /// Wrap `mpc`; `name` for the logs (e.g. "mpc-swingup", "mpc-balance").
    pub fn new(name: &'static str, mpc: LtvMpc<S>) -> (Self, ArtefactReceiver) {
        let (tx, rx) = sync_channel(ARTEFACT_QUEUE);
        let theta_ref = match mpc.reference() {
            Reference::SetPoint { theta, .. } => *theta,
            Reference::Trajectory(_) => f64::NAN,
        };
        (
            Self {
                mpc,
                name,
                tx,
                stats: MpcStats::new(),
                theta_ref,
                artefact_pending: false,
                last_k: 0,
                last_t: 0.0,
                last_info: None,
                tracking_error: None,
            },
            rx,
        )
    }

    /// The LTV-MPC.
    pub fn mpc(&self) -> &LtvMpc<S> {
        &self.mpc
    }
    /// The LTV-MPC, mutable (retuning between ticks).
    pub fn mpc_mut(&mut self) -> &mut LtvMpc<S> {
        &mut self.mpc
    }
    /// Solved ticks and fallbacks by reason so far.
    pub fn counts(&self) -> &OutcomeCounts {
        &self.stats.counts
    }
    /// The statistics so far.
    pub fn mpc_stats(&self) -> &MpcStats {
        &self.stats
    }

    /// Capture the failed tick's QP and hand it to the logger (allocates; failed ticks only).
    fn ship_artefact(&mut self) {
        if !self.artefact_pending {
            return;
        }
        self.artefact_pending = false;
        let a = LoopArtefact {
            k: self.last_k,
            t: self.last_t,
            artefact: self.mpc.capture_artefact(),
        };
        match self.tx.try_send(a) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.stats.counts.artefacts_dropped += 1
            }
        }
    }
}

impl<S: BudgetedSolver + Send> Controller for MpcController<S> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn engage(&mut self, x: &State, _t: f64) {
        // An artefact of the previous engagement still describes the QP it failed on.
        self.ship_artefact();
        // A non-finite estimate cannot start the MPC; the first update then reports NaN.
        let _ = self.mpc.reset(0.0, x);
    }

    fn update(&mut self, input: &ControlInput) -> Outcome {
        // Without an `after_write` since the last failure, the QP is still the failed one.
        self.ship_artefact();
        let t0 = Instant::now();
        self.last_k = input.k;
        self.last_t = input.t;
        if self.theta_ref.is_finite()
            && input.theta_ref.is_finite()
            && input.theta_ref != self.theta_ref
        {
            let r =
                Reference::set_point(self.mpc.model(), input.theta_ref).expect("finite theta_ref");
            if self.mpc.set_reference(r).is_ok() {
                self.theta_ref = input.theta_ref;
            }
        }
        // the reference of this sample (the MPC's clock before the feedback moves it)
        let (xr, _) = self.mpc.reference().sample(self.mpc.time());
        self.tracking_error = matches!(self.mpc.reference(), Reference::Trajectory(_)).then(|| {
            [
                input.x[0] - xr[0],
                qube_plant::angle::wrap_pi(input.x[1] - xr[1] - self.mpc.alpha_offset()),
            ]
        });
        let o = self.mpc.feedback(&input.x);
        if input.x.iter().all(|v| v.is_finite()) {
            let e_th = (input.x[0] - xr[0]).abs().to_degrees();
            let e_al = qube_plant::angle::wrap_pi(input.x[1] - xr[1])
                .abs()
                .to_degrees();
            self.stats.track_theta.add(e_th * TRACK_SCALE);
            self.stats.track_alpha.add(e_al * TRACK_SCALE);
        }
        let out = match o {
            TickOutcome::Solved {
                u,
                iterations,
                time,
            } => {
                self.stats.counts.solved += 1;
                self.stats.solve_us.add(time.as_secs_f64() * 1e6);
                self.stats.iterations.add(iterations as f64);
                self.last_info = Some(TickInfo {
                    outcome: "solved",
                    iterations: iterations.min(u32::MAX as usize) as u32,
                    solve_ns: time.as_nanos().min(u32::MAX as u128) as u32,
                });
                Outcome::Command(u)
            }
            TickOutcome::Fallback { reason } => {
                let outcome = count_fallback(&mut self.stats.counts, reason);
                // the solver's report when a QP was solved (timeouts, solver failures)
                let qp = matches!(
                    reason,
                    FallbackReason::Timeout
                        | FallbackReason::Infeasible
                        | FallbackReason::NumericalError
                );
                let (iterations, solve_ns) = match self.mpc.last_info() {
                    Some(i) if qp => (
                        i.iterations.min(u32::MAX as usize) as u32,
                        i.solve_time.as_nanos().min(u32::MAX as u128) as u32,
                    ),
                    _ => (0, 0),
                };
                self.last_info = Some(TickInfo {
                    outcome,
                    iterations,
                    solve_ns,
                });
                self.artefact_pending = true;
                Outcome::Failed(reason_str(reason))
            }
        };
        self.stats.feedback_us.add(t0.elapsed().as_secs_f64() * 1e6);
        out
    }

    fn tracking_error(&self) -> Option<[f64; 2]> {
        self.tracking_error
    }

    fn after_write(&mut self) {
        self.ship_artefact();
        let t0 = Instant::now();
        self.mpc.prepare();
        self.stats
            .preparation_us
            .add(t0.elapsed().as_secs_f64() * 1e6);
    }

    fn tick_info(&self) -> Option<TickInfo> {
        self.last_info
    }

    /// The nominal after the preparation (the prediction from the next sample on, which the
    /// next feedback corrects) and the reference on its branch, resampled to the plan's points.
    fn plan(&self, out: &mut Plan) -> bool {
        let xs = self.mpc.nominal_states();
        let n = xs.len().saturating_sub(1);
        if n == 0 {
            return false;
        }
        let t0 = self.mpc.time();
        let off = self.mpc.alpha_offset();
        for i in 0..PLAN_POINTS {
            let k = Plan::stage_of(i, n);
            let (xr, _) = self.mpc.reference().sample(self.mpc.stage_time(k));
            out.predicted[i] = [xs[k][0] as f32, xs[k][1] as f32];
            out.reference[i] = [xr[0] as f32, (xr[1] + off) as f32];
        }
        out.n = PLAN_POINTS as u8;
        out.dt = ((self.mpc.stage_time(n) - t0) / (PLAN_POINTS - 1) as f64) as f32;
        true
    }

    fn tune(&mut self, t: Tuning) -> Result<(), &'static str> {
        match t {
            Tuning::MpcWeights { q, r } => {
                let s = *self.mpc.settings();
                self.mpc
                    .set_weights(q.unwrap_or(s.q), r.unwrap_or(s.r))
                    .map_err(|e| match e {
                        qube_mpc::ltv::LtvError::Settings(_) => {
                            "invalid MPC weights (q finite and >= 0, r finite and > 0)"
                        }
                        _ => "no terminal cost for these weights (the DARE failed)",
                    })
            }
        }
    }

    fn stats(&self) -> Option<ControllerStats> {
        let s = &self.stats;
        Some(ControllerStats {
            name: self.name,
            feedback_us: s.feedback_us.distribution(),
            preparation_us: Some(s.preparation_us.distribution()),
            qp_solve_us: Some(s.solve_us.distribution()),
            qp_iterations: Some(s.iterations.distribution_int()),
            outcomes: Some(s.counts),
            tracking_theta_deg: Some(s.track_theta.distribution().scaled(1.0 / TRACK_SCALE)),
            tracking_alpha_deg: Some(s.track_alpha.distribution().scaled(1.0 / TRACK_SCALE)),
        })
    }
}

/// Count one fallback for `reason` in `c`; the reason's name on the `/solver` channel.
fn count_fallback(c: &mut OutcomeCounts, reason: FallbackReason) -> &'static str {
    let (slot, name) = match reason {
        FallbackReason::Timeout => (&mut c.timeout, "timeout"),
        FallbackReason::Infeasible => (&mut c.infeasible, "infeasible"),
        FallbackReason::NumericalError => (&mut c.numerical, "numerical_error"),
        FallbackReason::NaN => (&mut c.nan, "nan"),
        FallbackReason::OutsideCatchSet => (&mut c.outside_catch_set, "outside_catch_set"),
    };
    *slot += 1;
    name
}

/// Name prefix of the MCAP attachments that hold failed-tick QP artefacts (the name is
/// `mpc-qp-artefact-<tick>.json`).
pub const ARTEFACT_ATTACHMENT_PREFIX: &str = "mpc-qp-artefact";
/// Media type of those attachments.
pub const ARTEFACT_MEDIA_TYPE: &str = "application/json";

/// A QP artefact attachment that cannot be written or read back.
#[derive(Debug, thiserror::Error)]
pub enum ArtefactIoError {
    /// The MCAP writer refused the attachment.
    #[error("cannot write the QP artefact attachment: {0}")]
    Write(#[source] mcap::McapError),
    /// The bytes are not a readable MCAP log.
    #[error(transparent)]
    Scan(#[from] qube_plant::log::ScanError),
    /// An attachment's bytes are not text.
    #[error("attachment `{name}` is not UTF-8")]
    NotUtf8 {
        /// The attachment's name.
        name: String,
    },
    /// An attachment's text is not an artefact.
    #[error("attachment `{name}`: {source}")]
    Artefact {
        /// The attachment's name.
        name: String,
        /// Why it is not one.
        #[source]
        source: ArtefactError,
    },
}

/// Write one artefact as an MCAP attachment (the logger thread calls this for everything that
/// arrives on the [`ArtefactReceiver`]). `tick` names it; `log_time_ns` is the tick's time.
pub fn write_artefact_attachment<W: std::io::Write + std::io::Seek>(
    writer: &mut mcap::Writer<W>,
    artefact: &QpArtefact,
    tick: u64,
    log_time_ns: u64,
) -> Result<(), ArtefactIoError> {
    let data = artefact.to_json().into_bytes();
    writer
        .attach(&mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: format!("{ARTEFACT_ATTACHMENT_PREFIX}-{tick}.json"),
            media_type: ARTEFACT_MEDIA_TYPE.to_string(),
            data: std::borrow::Cow::Owned(data),
        })
        .map_err(ArtefactIoError::Write)
}

/// Every QP artefact attached to an MCAP log, in file order, with its attachment name. Read by
/// the bounded log scan ([`qube_plant::log::read_attachments`]), so a log cut short by a crash
/// (no summary, no end magic) still yields the artefacts written before the cut, and a bogus
/// record length is damage rather than an allocation.
pub fn read_artefacts_from_mcap(
    bytes: &[u8],
) -> Result<Vec<(String, QpArtefact)>, ArtefactIoError> {
    let (atts, _end) = qube_plant::log::read_attachments(bytes, ARTEFACT_ATTACHMENT_PREFIX)?;
    parse_artefact_attachments(atts)
}

/// The artefacts in `(name, bytes)` attachments (from [`qube_plant::log::read_attachments`]).
pub fn parse_artefact_attachments(
    atts: Vec<(String, Vec<u8>)>,
) -> Result<Vec<(String, QpArtefact)>, ArtefactIoError> {
    atts.into_iter()
        .map(|(name, data)| {
            let Ok(text) = std::str::from_utf8(&data) else {
                return Err(ArtefactIoError::NotUtf8 { name });
            };
            match QpArtefact::from_json(text) {
                Ok(a) => Ok((name, a)),
                Err(source) => Err(ArtefactIoError::Artefact { name, source }),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;
    use qube_mpc::ltv::{LtvSettings, NativeWithRescue};
    use qube_plant::{Model, Params};
    use std::f64::consts::PI;

    fn input(x: State, theta_ref: f64) -> ControlInput {
        ControlInput {
            t: 0.0,
            k: 0,
            x,
            theta_meas: x[0],
            alpha_meas: x[1],
            theta_ref,
            theta_ref_dot: 0.0,
            u_prev: 0.0,
            vsat: 10.0,
            u_dist: 0.0,
        }
    }

    #[test]
    fn balances_falls_back_with_a_reason_and_ships_the_artefact() {
        let m = Model::new(&Params::default());
        let s = LtvSettings {
            realtime: false,
            ..Default::default()
        };
        let mpc = LtvMpc::new(
            m,
            s,
            Reference::set_point(&m, 0.0).unwrap(),
            NativeWithRescue::new(50),
        )
        .unwrap();
        let (mut c, rx) = MpcController::new("mpc-balance", mpc);
        let mut x = Vector4::new(0.0, PI + 0.05, 0.0, 0.0);
        c.engage(&x, 0.0);
        let (mut e_th, mut e_al) = (0.0f64, 0.0f64);
        for k in 0..1000 {
            let th_ref = if k < 300 { 0.0 } else { PI / 6.0 };
            e_th = e_th.max((x[0] - th_ref).abs().to_degrees());
            e_al = e_al.max((x[1] - PI).abs().to_degrees());
            match c.update(&input(x, th_ref)) {
                Outcome::Command(u) => {
                    x = qube_plant::integrate::step(&m, qube_plant::Method::Rk4, &x, u, 2e-3)
                }
                o => panic!("tick {k}: {o:?}"),
            }
            c.after_write();
        }
        assert!((x[0] - PI / 6.0).abs() < 0.02, "theta {x:?}");
        assert!((x[1] - PI).abs() < 0.02);
        assert_eq!(c.counts().solved, 1000);
        let st = c.stats().expect("the MPC reports statistics");
        assert_eq!(st.feedback_us.count, 1000);
        assert_eq!(st.preparation_us.unwrap().count, 1000);
        assert_eq!(st.qp_solve_us.unwrap().count, 1000);
        let it = st.qp_iterations.unwrap();
        assert!(
            it.p50 >= 1.0 && it.p50 <= it.p99 && it.p99 <= it.max,
            "{it:?}"
        );
        assert!(st.feedback_us.p50 <= st.feedback_us.p99);
        // tracking against the MPC's own set-point, as computed here from the states
        let ta = st.tracking_alpha_deg.unwrap();
        assert!(
            (ta.max - e_al).abs() < 1e-9 && e_al > 2.8,
            "{ta:?} vs {e_al}"
        );
        let tt = st.tracking_theta_deg.unwrap();
        assert!(
            (tt.max - e_th).abs() < 1e-9 && e_th > 29.0,
            "{tt:?} vs {e_th}"
        );
        assert!(tt.p50 < tt.p90 && tt.count == 1000, "{tt:?}");
        let bad = Vector4::new(0.0, f64::NAN, 0.0, 0.0);
        assert_eq!(
            c.update(&input(bad, PI / 6.0)),
            Outcome::Failed("mpc: NaN estimate or solution")
        );
        assert_eq!(c.counts().nan, 1);
        // shipped after the write, not on the input's path
        assert!(rx.try_recv().is_err());
        c.after_write();
        assert_eq!(c.stats().unwrap().outcomes.unwrap().fallbacks(), 1);
        let la = rx.try_recv().expect("artefact of the failed tick");
        assert_eq!(la.k, 0);
        let a = la.artefact;
        assert!(a.estimate().unwrap()[1].is_nan());
        assert!(rx.try_recv().is_err());

        // through an MCAP file and back
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::Writer::new(&mut buf).unwrap();
            write_artefact_attachment(&mut w, &a, 1001, 2_002_000_000).unwrap();
            write_artefact_attachment(&mut w, &a, 1002, 2_004_000_000).unwrap();
            w.finish().unwrap();
        }
        let back = read_artefacts_from_mcap(buf.get_ref()).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].0, "mpc-qp-artefact-1002.json");
        assert_eq!(back[0].1.qp, a.qp);
        assert!(read_artefacts_from_mcap(b"not mcap").is_err());
    }
}
