//! The LTV-MPC of `qube_mpc::ltv` as a loop controller.
//!
//! - `engage` restarts the MPC at the current estimate; a trajectory reference starts its
//!   clock there (t = 0 of the trajectory = the engage time).
//! - `update` is the feedback phase (estimate in, QP solve, first input out) followed by the
//!   preparation phase of the next tick. The [`Controller`] trait has no hook after the input
//!   is written, so the preparation still sits inside `update`; a `post_write` hook in the
//!   loop would take it off the input's critical path (`LtvMpc::prepare` is ready for that).
//! - A set-point MPC follows `ControlInput::theta_ref` (the terminal DARE is recomputed when
//!   it changes; allocation-free).
//! - A tick that is not solved returns `Outcome::Failed(reason)` so the supervisor falls back
//!   in the same tick, and its QP is captured as a [`QpArtefact`] and sent (non-blocking,
//!   bounded; dropped and counted when full) to an [`ArtefactReceiver`] for the logger to write
//!   as an MCAP attachment. Capturing allocates, on failed ticks only.
//! - Per-tick times of the MPC (feedback + preparation) are kept in a fixed histogram for the
//!   run summary ([`TickTimes`]).

use super::{ControlInput, Controller, Outcome};
use qube_mpc::ltv::{BudgetedSolver, FallbackReason, LtvMpc, QpArtefact, Reference, TickOutcome};
use qube_plant::State;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::time::Instant;

/// Where the failed ticks' artefacts arrive (the logger side).
pub type ArtefactReceiver = Receiver<QpArtefact>;

/// Capacity of the artefact queue: a burst of failures beyond it is counted, not stored.
pub const ARTEFACT_QUEUE: usize = 64;

/// Histogram of per-tick MPC times, 1 us bins up to 4 ms (longer ticks land in the last bin).
#[derive(Debug, Clone)]
pub struct TickTimes {
    bins: Vec<u32>,
    count: u64,
    max_us: f64,
    sum_us: f64,
}

impl TickTimes {
    const BINS: usize = 4000;

    fn new() -> Self {
        Self {
            bins: vec![0; Self::BINS],
            count: 0,
            max_us: 0.0,
            sum_us: 0.0,
        }
    }

    #[inline]
    fn add(&mut self, us: f64) {
        let i = (us.max(0.0) as usize).min(Self::BINS - 1);
        self.bins[i] += 1;
        self.count += 1;
        self.max_us = self.max_us.max(us);
        self.sum_us += us;
    }

    pub fn count(&self) -> u64 {
        self.count
    }
    pub fn max_us(&self) -> f64 {
        self.max_us
    }
    pub fn mean_us(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_us / self.count as f64
        }
    }
    /// Upper edge of the bin holding quantile `p` in [0, 1] [us] (resolution 1 us).
    pub fn percentile_us(&self, p: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let target = (p.clamp(0.0, 1.0) * self.count as f64).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += c as u64;
            if acc >= target {
                return (i + 1) as f64;
            }
        }
        self.max_us
    }
}

/// Counts of the typed outcomes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OutcomeCounts {
    pub solved: u64,
    pub timeout: u64,
    pub infeasible: u64,
    pub numerical: u64,
    pub nan: u64,
    pub outside_catch_set: u64,
    /// Artefacts that did not fit the queue.
    pub artefacts_dropped: u64,
}

/// The LTV-MPC behind the loop's controller trait.
pub struct MpcController<S: BudgetedSolver + Send> {
    mpc: LtvMpc<S>,
    name: &'static str,
    tx: SyncSender<QpArtefact>,
    counts: OutcomeCounts,
    times: TickTimes,
    theta_ref: f64,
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
                counts: OutcomeCounts::default(),
                times: TickTimes::new(),
                theta_ref,
            },
            rx,
        )
    }

    pub fn mpc(&self) -> &LtvMpc<S> {
        &self.mpc
    }
    pub fn counts(&self) -> &OutcomeCounts {
        &self.counts
    }
    pub fn tick_times(&self) -> &TickTimes {
        &self.times
    }
}

impl<S: BudgetedSolver + Send> Controller for MpcController<S> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn engage(&mut self, x: &State, _t: f64) {
        // A non-finite estimate cannot start the MPC; the first update then reports NaN.
        let _ = self.mpc.reset(0.0, x);
    }

    fn update(&mut self, input: &ControlInput) -> Outcome {
        let t0 = Instant::now();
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
        let o = self.mpc.feedback(&input.x);
        let out = match o {
            TickOutcome::Solved { u, .. } => {
                self.counts.solved += 1;
                Outcome::Command(u)
            }
            TickOutcome::Fallback { reason } => {
                match reason {
                    FallbackReason::Timeout => self.counts.timeout += 1,
                    FallbackReason::Infeasible => self.counts.infeasible += 1,
                    FallbackReason::NumericalError => self.counts.numerical += 1,
                    FallbackReason::NaN => self.counts.nan += 1,
                    FallbackReason::OutsideCatchSet => self.counts.outside_catch_set += 1,
                }
                match self.tx.try_send(self.mpc.capture_artefact()) {
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                        self.counts.artefacts_dropped += 1
                    }
                }
                Outcome::Failed(reason_str(reason))
            }
        };
        self.mpc.prepare();
        self.times.add(t0.elapsed().as_secs_f64() * 1e6);
        out
    }
}

/// Name prefix of the MCAP attachments that hold failed-tick QP artefacts (the name is
/// `mpc-qp-artefact-<tick>.json`).
pub const ARTEFACT_ATTACHMENT_PREFIX: &str = "mpc-qp-artefact";
/// Media type of those attachments.
pub const ARTEFACT_MEDIA_TYPE: &str = "application/json";

/// Write one artefact as an MCAP attachment (the logger thread calls this for everything that
/// arrives on the [`ArtefactReceiver`]). `tick` names it; `log_time_ns` is the tick's time.
pub fn write_artefact_attachment<W: std::io::Write + std::io::Seek>(
    writer: &mut mcap::Writer<W>,
    artefact: &QpArtefact,
    tick: u64,
    log_time_ns: u64,
) -> Result<(), String> {
    let data = artefact.to_json().into_bytes();
    writer
        .attach(&mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: format!("{ARTEFACT_ATTACHMENT_PREFIX}-{tick}.json"),
            media_type: ARTEFACT_MEDIA_TYPE.to_string(),
            data: std::borrow::Cow::Owned(data),
        })
        .map_err(|e| format!("cannot write the QP artefact attachment: {e}"))
}

/// Every QP artefact attached to an MCAP log, in file order, with its attachment name. Scans
/// the records linearly, so a log cut short by a crash (no summary, no end magic) still yields
/// the artefacts written before the cut.
pub fn read_artefacts_from_mcap(bytes: &[u8]) -> Result<Vec<(String, QpArtefact)>, String> {
    let reader = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    )
    .map_err(|e| format!("not an MCAP file: {e}"))?;
    let mut out = Vec::new();
    for rec in reader {
        let rec = match rec {
            Ok(r) => r,
            // a truncated tail: keep what was read
            Err(_) if !out.is_empty() => break,
            Err(e) => return Err(format!("unreadable MCAP record: {e}")),
        };
        if let mcap::records::Record::Attachment { header, data, .. } = rec {
            if header.name.starts_with(ARTEFACT_ATTACHMENT_PREFIX) {
                let text = std::str::from_utf8(&data)
                    .map_err(|_| format!("attachment `{}` is not UTF-8", header.name))?;
                let a = QpArtefact::from_json(text)
                    .map_err(|e| format!("attachment `{}`: {e}", header.name))?;
                out.push((header.name, a));
            }
        }
    }
    Ok(out)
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
        for k in 0..1000 {
            let th_ref = if k < 300 { 0.0 } else { PI / 6.0 };
            match c.update(&input(x, th_ref)) {
                Outcome::Command(u) => {
                    x = qube_plant::integrate::step(&m, qube_plant::Method::Rk4, &x, u, 2e-3)
                }
                o => panic!("tick {k}: {o:?}"),
            }
        }
        assert!((x[0] - PI / 6.0).abs() < 0.02, "theta {x:?}");
        assert!((x[1] - PI).abs() < 0.02);
        assert_eq!(c.counts().solved, 1000);
        assert_eq!(c.tick_times().count(), 1000);
        assert!(c.tick_times().percentile_us(0.5) <= c.tick_times().percentile_us(0.99));
        let bad = Vector4::new(0.0, f64::NAN, 0.0, 0.0);
        assert_eq!(
            c.update(&input(bad, PI / 6.0)),
            Outcome::Failed("mpc: NaN estimate or solution")
        );
        assert_eq!(c.counts().nan, 1);
        let a = rx.try_recv().expect("artefact of the failed tick");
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

    #[test]
    fn histogram_percentiles() {
        let mut h = TickTimes::new();
        for us in 1..=100 {
            h.add(us as f64 - 0.5);
        }
        assert_eq!(h.percentile_us(0.5), 50.0);
        assert_eq!(h.percentile_us(0.99), 99.0);
        assert_eq!(h.percentile_us(1.0), 100.0);
        assert!((h.mean_us() - 50.0).abs() < 1e-9);
    }
}
