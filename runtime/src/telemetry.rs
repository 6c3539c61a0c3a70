//! Telemetry: the RT thread pushes `Copy` records into a bounded lock-free SPSC queue (rtrb);
//! a logger thread pops them and writes MCAP with JSON-encoded messages and JSON schemas, so
//! Foxglove and any MCAP reader open the file.
//!
//! * A full queue drops the record and counts it; the loop never blocks.
//! * The file is a [`SealedFile`]: the writer builds each chunk in memory (seeking disabled)
//!   and every flush writes whole chunks followed by a provisional end (data end, footer, end
//!   magic), so after a SIGKILL the file is a complete MCAP file that every reader opens, the
//!   strict ones included; only the messages since the last flush are lost. The logger flushes
//!   as soon as the first records arrive (a run killed in its first second keeps its first
//!   ticks) and then at least every [`FLUSH_PERIOD`]. A normal end (including SIGINT/SIGTERM,
//!   which stop the loop) writes the summary and the indexes; `qube log recover` indexes a
//!   killed one.
//! * Channels: `/true_state` (simulator only), `/measurement` (raw counts and converted),
//!   `/estimate`, `/command` (requested and applied), `/mode`, `/transition`, `/timing`,
//!   `/fault`, `/stats`, `/solver` (per tick of an MPC: outcome, QP iterations, solve
//!   time), `/deadline_miss` (every missed deadline: the phase charged, how late, each phase's
//!   time; `crate::rt::miss`), `/validation` (ticks on which the measurement validation
//!   rejected an angle or ended a ride-through); metadata records `params` and `scenario` at
//!   the start and, when the
//!   run ends normally, the records given to [`Logger::finish_with_metadata`] (the runner's
//!   `run_summary`: outcome, timing, per-controller statistics). The channel names are
//!   [`qube_plant::log::topic`]; [`qube_plant::log`] reads the file back.
//! * The 3D scene (`/scene`, `/tf`, [`scene`]) at the scene's rate and the live steering events
//!   (`/live/events`); every channel is defined once in [`channels`], which the live server
//!   ([`crate::live`]) shares, and the loop may feed a second queue to it (a *tap*,
//!   [`Telemetry::set_tap`]) that drops and counts on its own.

pub mod channels;
pub mod scene;

use crate::types::{Fault, Mode, Transition};
use mcap::records::{MessageHeader, Metadata};
use mcap::write::NoSeek;
use qube_plant::log::SealedFile;
use rtrb::{Consumer, Producer, RingBuffer};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The logger finishes a chunk and flushes at least this often: what a SIGKILL can cost.
pub const FLUSH_PERIOD: Duration = Duration::from_millis(100);

/// Per-tick timing, nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct TickTiming {
    /// Wake-up latency: actual wake time minus the deadline (real time only; 0 otherwise).
    pub wake_ns: i64,
    /// Reading the device.
    pub read_ns: u32,
    /// The estimator.
    pub estimate_ns: u32,
    /// Supervisor and controller.
    pub control_ns: u32,
    /// Writing the device.
    pub write_ns: u32,
    /// Whole tick, from wake-up to the end of the write.
    pub total_ns: u32,
    /// The post-write phase after `total_ns` (controllers' preparation for the next sample).
    pub post_write_ns: u32,
    /// The tick ended after the next deadline.
    pub deadline_miss: bool,
    /// Queued samples the device read past to hand this tick the newest one (a
    /// hardware-clocked device after a stall, `QubeIo::skipped_samples`); 0 normally.
    pub skipped: u32,
}

/// Everything one tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Tick index.
    pub k: u64,
    /// Time of the tick \[s\].
    pub t: f64,
    /// The simulator's true state (`None` on hardware).
    pub true_state: Option<[f64; 4]>,
    /// Raw arm encoder count.
    pub enc0: i32,
    /// Raw pendulum encoder count.
    pub enc1: i32,
    /// The device read succeeded.
    pub read_ok: bool,
    /// Converted measurement (model units, before any additive disturbance).
    pub theta: f64,
    /// Converted pendulum angle \[rad\] (0 hanging down).
    pub alpha: f64,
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
    /// The active controller's name.
    pub controller: &'static str,
    /// The tick's phase timings.
    pub timing: TickTiming,
    /// The tick report of an optimisation-based controller (name, outcome, QP iterations and
    /// solve time); `/solver` channel.
    pub solver: Option<(&'static str, crate::control::TickInfo)>,
}

/// A tick on which the measurement validation rejected an angle or ended a ride-through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidationRecord {
    /// Time of the tick \[s\].
    pub t: f64,
    /// Tick index.
    pub k: u64,
    /// Per angle `[theta, alpha]`: used for the measurement update.
    pub valid: [bool; 2],
    /// Why each angle was rejected (`None`: valid).
    pub cause: [Option<crate::validate::Rejection>; 2],
    /// Consecutive rejected ticks per angle.
    pub run: [u32; 2],
    /// The ride-through that ended on this tick \[ticks\].
    pub ridden_through: Option<u32>,
    /// The tested deviation and its bound per angle \[rad\] (NaN: no test ran).
    pub residual: [f64; 2],
    /// The bound each deviation was tested against \[rad\] (NaN: no test ran).
    pub bound: [f64; 2],
    /// The fault this tick latched (the rejection outlasted the window).
    pub latched: Option<Fault>,
}

/// A telemetry record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    /// One tick.
    Tick(TickRecord),
    /// A measurement-validation event.
    Validation(ValidationRecord),
    /// A supervisor transition.
    Transition(Transition),
    /// A latched fault.
    Fault {
        /// Time \[s\].
        t: f64,
        /// Tick index.
        k: u64,
        /// The fault.
        fault: Fault,
    },
    /// A deadline miss, charged to a phase.
    Miss(crate::rt::miss::MissEvent),
    /// Sent once at the end: the number of records the queue dropped.
    End {
        /// Time \[s\].
        t: f64,
        /// Records dropped.
        dropped: u64,
    },
    /// The active controller's plan at the scene's rate (drives `/scene` and `/tf`; the tick
    /// record of the same `k` comes first).
    Plan {
        /// Time \[s\].
        t: f64,
        /// Tick index.
        k: u64,
        /// The plan.
        plan: crate::control::Plan,
    },
    /// A live steering command the loop applied or refused (`/live/events`).
    Live(crate::live::LiveEvent),
    /// A plan of the online re-planner, applied or discarded (`/replan`).
    Replan(crate::replan::ReplanEvent),
}

/// The RT side of the queue: never blocks, counts drops.
pub struct Telemetry {
    tx: Option<Producer<Record>>,
    dropped: u64,
    block_when_full: bool,
    /// A second consumer (the live server): never waits, drops and counts on its own.
    tap: Option<Producer<Record>>,
    tap_dropped: u64,
}

impl Telemetry {
    /// A sink that discards everything (no log file).
    pub fn disabled() -> Self {
        Self {
            tx: None,
            dropped: 0,
            block_when_full: false,
            tap: None,
            tap_dropped: 0,
        }
    }

    /// Also send every record to `tap` (the live server's queue). The tap never blocks, in
    /// simulated time either: a full tap drops the record and counts it
    /// ([`Telemetry::tap_dropped`]).
    pub fn set_tap(&mut self, tap: Producer<Record>) {
        self.tap = Some(tap);
    }

    /// Records the tap dropped.
    pub fn tap_dropped(&self) -> u64 {
        self.tap_dropped
    }

    /// True when some consumer (log or tap) takes records.
    pub fn is_active(&self) -> bool {
        self.tx.is_some() || self.tap.is_some()
    }

    /// In simulated time nothing is real-time, so a full queue may wait for the logger
    /// (complete logs, same results); in real time it must drop (the default).
    pub fn set_block_when_full(&mut self, block: bool) {
        self.block_when_full = block;
    }

    /// Push without blocking; a full queue drops the record and counts it (unless
    /// [`Telemetry::set_block_when_full`], for simulated time).
    #[inline]
    pub fn push(&mut self, r: Record) {
        if let Some(tap) = self.tap.as_mut() {
            if tap.push(r).is_err() {
                self.tap_dropped += 1;
            }
        }
        if let Some(tx) = self.tx.as_mut() {
            let mut r = r;
            loop {
                match tx.push(r) {
                    Ok(()) => return,
                    Err(rtrb::PushError::Full(back))
                        if self.block_when_full && !tx.is_abandoned() =>
                    {
                        r = back;
                        std::thread::yield_now();
                    }
                    Err(_) => {
                        self.dropped += 1;
                        return;
                    }
                }
            }
        }
    }

    /// Records the queue dropped so far (the real-time side never blocks on a full queue).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// End of run (not on the tick): wait for room for the final record, then close the queue
    /// (and the tap's, which gets its own drop count).
    pub fn close(&mut self, t: f64) {
        if let Some(tx) = self.tx.take() {
            push_end(tx, t, self.dropped, Duration::from_secs(5));
        }
        if let Some(tap) = self.tap.take() {
            push_end(tap, t, self.tap_dropped, Duration::from_secs(1));
        }
    }
}

/// Push the final record, waiting up to `wait` for room; dropping `tx` closes the queue.
fn push_end(mut tx: Producer<Record>, t: f64, dropped: u64, wait: Duration) {
    let deadline = Instant::now() + wait;
    let mut rec = Record::End { t, dropped };
    while let Err(rtrb::PushError::Full(r)) = tx.push(rec) {
        if Instant::now() > deadline || tx.is_abandoned() {
            break;
        }
        rec = r;
        std::thread::sleep(Duration::from_millis(1));
    }
}

impl Drop for Telemetry {
    fn drop(&mut self) {
        self.close(f64::NAN);
    }
}

/// Log I/O errors: one type for the writer here and the reader in [`qube_plant::log`].
pub use qube_plant::log::LogError;

/// What the logger wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct LogStats {
    /// MCAP messages written.
    pub messages: u64,
    /// MCAP chunks flushed.
    pub chunks_flushed: u64,
    /// Records the RT side dropped (from the final `End` record).
    pub dropped: u64,
}

/// The logger thread's handle.
pub struct Logger {
    handle: Option<JoinHandle<Result<LogStats, LogError>>>,
    path: PathBuf,
    /// End-of-run metadata for the logger thread; dropping it lets the thread finalise.
    meta_tx: Option<std::sync::mpsc::Sender<MetadataRecord>>,
}

/// A metadata record: its name and key/value map.
pub type MetadataRecord = (String, BTreeMap<String, String>);

impl Logger {
    /// A run's telemetry: the log `start` opens at `path`, or none without a path. Its queue
    /// blocks when full if `block_when_full` (a run in simulated time waits for its log rather
    /// than drop records). `err` turns a failed start into the caller's error.
    pub fn optional<E>(
        path: Option<&Path>,
        block_when_full: bool,
        start: impl FnOnce(&Path) -> Result<(Telemetry, Logger), LogError>,
        err: impl FnOnce(&Path, LogError) -> E,
    ) -> Result<(Telemetry, Option<Logger>), E> {
        let (mut telemetry, logger) = match path {
            Some(p) => {
                let (t, l) = start(p).map_err(|e| err(p, e))?;
                (t, Some(l))
            }
            None => (Telemetry::disabled(), None),
        };
        telemetry.set_block_when_full(block_when_full);
        Ok((telemetry, logger))
    }

    /// Create the file, write the metadata, and start the logger thread with a queue of
    /// `capacity` records. `metadata` is a list of (name, key/value map) records.
    pub fn start(
        path: &Path,
        capacity: usize,
        metadata: Vec<(String, BTreeMap<String, String>)>,
    ) -> Result<(Telemetry, Logger), LogError> {
        Self::start_with_artefacts(path, capacity, metadata, Vec::new())
    }

    /// [`Self::start`], and the logger thread also drains the MPC's failed-tick QP artefacts
    /// from `artefacts` into MCAP attachments (`mpc-qp-artefact-<tick>.json`), so the RT side
    /// only pays a non-blocking channel send on failed ticks.
    pub fn start_with_artefacts(
        path: &Path,
        capacity: usize,
        metadata: Vec<(String, BTreeMap<String, String>)>,
        artefacts: Vec<crate::control::mpc::ArtefactReceiver>,
    ) -> Result<(Telemetry, Logger), LogError> {
        Self::start_with_scene(
            path,
            capacity,
            metadata,
            artefacts,
            scene::SceneGeometry::default(),
        )
    }

    /// [`Self::start_with_artefacts`], the 3D scene drawn with `geometry` (the run's `Lr`,
    /// `Lp`).
    pub fn start_with_scene(
        path: &Path,
        capacity: usize,
        metadata: Vec<(String, BTreeMap<String, String>)>,
        artefacts: Vec<crate::control::mpc::ArtefactReceiver>,
        geometry: scene::SceneGeometry,
    ) -> Result<(Telemetry, Logger), LogError> {
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| LogError::Io {
                    file: path.into(),
                    message: e.to_string(),
                })?;
            }
        }
        let file = SealedFile::create(path).map_err(|e| LogError::Io {
            file: path.into(),
            message: format!("cannot write: {e}"),
        })?;
        let mut w = McapLog::new(NoSeek::new(file), path, geometry)?;
        for (name, m) in metadata {
            w.metadata(&name, m)?;
        }
        w.flush()?;
        let (tx, rx) = RingBuffer::new(capacity);
        let (meta_tx, meta_rx) = std::sync::mpsc::channel();
        // Off the loop's CPU (crate::rt::placement).
        let handle = crate::rt::placement::spawn_non_loop("qube-logger", move || {
            logger_thread(rx, w, artefacts, meta_rx)
        })
        .map_err(|e| LogError::Io {
            file: path.into(),
            message: format!("cannot spawn logger: {e}"),
        })?;
        Ok((
            Telemetry {
                tx: Some(tx),
                dropped: 0,
                block_when_full: false,
                tap: None,
                tap_dropped: 0,
            },
            Logger {
                handle: Some(handle),
                path: path.into(),
                meta_tx: Some(meta_tx),
            },
        ))
    }

    /// The log file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Wait for the logger to drain the queue and finalise the file. Call after the RT side
    /// was closed (or dropped).
    pub fn finish(self) -> Result<LogStats, LogError> {
        self.finish_with_metadata(Vec::new())
    }

    /// [`Self::finish`], writing `metadata` records into the file before its summary (the
    /// end-of-run summary of the runner). Not for the tick: it runs after the loop.
    pub fn finish_with_metadata(
        mut self,
        metadata: Vec<MetadataRecord>,
    ) -> Result<LogStats, LogError> {
        if let Some(tx) = self.meta_tx.take() {
            for m in metadata {
                // a logger thread that already stopped on an error reports it on join
                let _ = tx.send(m);
            }
        }
        let h = self.handle.take().expect("finish called once");
        h.join().unwrap_or_else(|_| {
            Err(LogError::Io {
                file: self.path.clone(),
                message: "logger thread panicked".into(),
            })
        })
    }
}

fn logger_thread(
    mut rx: Consumer<Record>,
    mut w: McapLog,
    artefacts: Vec<crate::control::mpc::ArtefactReceiver>,
    meta_rx: std::sync::mpsc::Receiver<MetadataRecord>,
) -> Result<LogStats, LogError> {
    let mut last_flush = Instant::now();
    let mut stats = LogStats::default();
    // The first records go to disk at once: a run killed in its first period keeps them.
    let mut first = true;
    loop {
        let mut got = 0usize;
        got += w.drain_artefacts(&artefacts)?;
        while let Ok(r) = rx.pop() {
            got += 1;
            if let Record::End { dropped, .. } = r {
                stats.dropped = dropped;
            }
            w.record(&r)?;
            if last_flush.elapsed() >= FLUSH_PERIOD {
                w.flush()?;
                stats.chunks_flushed += 1;
                last_flush = Instant::now();
            }
        }
        if last_flush.elapsed() >= FLUSH_PERIOD || (first && got > 0) {
            first &= got == 0;
            w.flush()?;
            stats.chunks_flushed += 1;
            last_flush = Instant::now();
        }
        if got == 0 {
            if rx.is_abandoned() && rx.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    w.drain_artefacts(&artefacts)?;
    // The end-of-run records: waits until the `Logger` sends them or is dropped.
    while let Ok((name, m)) = meta_rx.recv() {
        w.metadata(&name, m)?;
    }
    stats.messages = w.messages;
    w.finish()?;
    Ok(stats)
}

struct McapLog {
    w: mcap::Writer<NoSeek<SealedFile>>,
    /// MCAP channel id of each [`channels::Topic`], by index.
    ch: Vec<u16>,
    enc: channels::Encoder,
    seq: u32,
    messages: u64,
    path: PathBuf,
}

impl McapLog {
    fn new(
        out: NoSeek<SealedFile>,
        path: &Path,
        geometry: scene::SceneGeometry,
    ) -> Result<Self, LogError> {
        let me = |e: mcap::McapError| LogError::Mcap {
            file: path.into(),
            message: e.to_string(),
        };
        let mut w = mcap::WriteOptions::new()
            .profile("")
            .library("qube-runtime")
            .compression(Some(mcap::Compression::Lz4))
            // Chunks are built in memory and written whole (SealedFile); a flush ends one
            // early, this bounds one between flushes.
            .disable_seeking(true)
            .chunk_size(Some(1 << 20))
            .create(out)
            .map_err(me)?;
        let mut ch = Vec::new();
        for d in channels::channel_defs() {
            let sid = w
                .add_schema(&d.schema_name, &d.schema_encoding, &d.schema)
                .map_err(me)?;
            ch.push(
                w.add_channel(sid, d.topic.name(), &d.message_encoding, &BTreeMap::new())
                    .map_err(me)?,
            );
        }
        Ok(Self {
            w,
            ch,
            enc: channels::Encoder::new(geometry),
            seq: 0,
            messages: 0,
            path: path.into(),
        })
    }

    fn err(&self, e: mcap::McapError) -> LogError {
        LogError::Mcap {
            file: self.path.clone(),
            message: e.to_string(),
        }
    }

    fn metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<(), LogError> {
        self.w
            .write_metadata(&Metadata {
                name: name.into(),
                metadata,
            })
            .map_err(|e| self.err(e))
    }

    fn record(&mut self, r: &Record) -> Result<(), LogError> {
        let Self {
            w,
            ch,
            enc,
            seq,
            messages,
            path,
        } = self;
        enc.encode(
            r,
            |_| true,
            |topic, t, data| {
                let ns = if t.is_finite() && t > 0.0 {
                    (t * 1e9).round() as u64
                } else {
                    0
                };
                *seq = seq.wrapping_add(1);
                let h = MessageHeader {
                    channel_id: ch[topic.index()],
                    sequence: *seq,
                    log_time: ns,
                    publish_time: ns,
                };
                w.write_to_known_channel(&h, data)
                    .map_err(|e| LogError::Mcap {
                        file: path.clone(),
                        message: e.to_string(),
                    })?;
                *messages += 1;
                Ok(())
            },
        )
    }

    /// Write every queued QP artefact as an attachment named by its loop tick.
    fn drain_artefacts(
        &mut self,
        artefacts: &[crate::control::mpc::ArtefactReceiver],
    ) -> Result<usize, LogError> {
        let mut n = 0;
        for rx in artefacts {
            while let Ok(a) = rx.try_recv() {
                let t_ns = if a.t.is_finite() && a.t >= 0.0 {
                    (a.t * 1e9).round() as u64
                } else {
                    0
                };
                crate::control::mpc::write_artefact_attachment(&mut self.w, &a.artefact, a.k, t_ns)
                    .map_err(|e| LogError::Mcap {
                        file: self.path.clone(),
                        message: e.to_string(),
                    })?;
                n += 1;
            }
        }
        Ok(n)
    }

    fn flush(&mut self) -> Result<(), LogError> {
        self.w.flush().map_err(|e| self.err(e))
    }

    fn finish(mut self) -> Result<(), LogError> {
        self.w.finish().map_err(|e| LogError::Mcap {
            file: self.path.clone(),
            message: e.to_string(),
        })?;
        self.w
            .into_inner()
            .into_inner()
            .finish()
            .map_err(|e| LogError::Io {
                file: self.path,
                message: format!("cannot write: {e}"),
            })
    }
}
