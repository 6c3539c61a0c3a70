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
//!   time; `crate::rt::miss`); metadata records `params` and `scenario` at the start and, when the
//!   run ends normally, the records given to [`Logger::finish_with_metadata`] (the runner's
//!   `run_summary`: outcome, timing, per-controller statistics). The channel names are
//!   [`qube_plant::log::topic`]; [`qube_plant::log`] reads the file back.

use crate::types::{Fault, Mode, Transition};
use mcap::records::{MessageHeader, Metadata};
use mcap::write::NoSeek;
use qube_plant::log::topic;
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
    pub read_ns: u32,
    pub estimate_ns: u32,
    pub control_ns: u32,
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
    pub k: u64,
    pub t: f64,
    pub true_state: Option<[f64; 4]>,
    pub enc0: i32,
    pub enc1: i32,
    pub read_ok: bool,
    /// Converted measurement (model units, before any additive disturbance).
    pub theta: f64,
    pub alpha: f64,
    /// The estimate the controller used.
    pub est: [f64; 4],
    pub theta_ref: f64,
    pub v_requested: f64,
    pub v_applied: f64,
    pub mode: Mode,
    pub controller: &'static str,
    pub timing: TickTiming,
    /// The tick report of an optimisation-based controller (name, outcome, QP iterations and
    /// solve time); `/solver` channel.
    pub solver: Option<(&'static str, crate::control::TickInfo)>,
}

/// A telemetry record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    Tick(TickRecord),
    Transition(Transition),
    Fault {
        t: f64,
        k: u64,
        fault: Fault,
    },
    /// A deadline miss, charged to a phase.
    Miss(crate::rt::miss::MissEvent),
    /// Sent once at the end: the number of records the queue dropped.
    End {
        t: f64,
        dropped: u64,
    },
}

/// The RT side of the queue: never blocks, counts drops.
pub struct Telemetry {
    tx: Option<Producer<Record>>,
    dropped: u64,
    block_when_full: bool,
}

impl Telemetry {
    /// A sink that discards everything (no log file).
    pub fn disabled() -> Self {
        Self {
            tx: None,
            dropped: 0,
            block_when_full: false,
        }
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

    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// End of run (not on the tick): wait for room for the final record, then close the queue.
    pub fn close(&mut self, t: f64) {
        if let Some(mut tx) = self.tx.take() {
            let deadline = Instant::now() + Duration::from_secs(5);
            let mut rec = Record::End {
                t,
                dropped: self.dropped,
            };
            loop {
                match tx.push(rec) {
                    Ok(()) => break,
                    Err(rtrb::PushError::Full(r)) => {
                        if Instant::now() > deadline {
                            break;
                        }
                        rec = r;
                        std::thread::sleep(Duration::from_millis(1));
                    }
                }
            }
        }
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
    pub messages: u64,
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
        let mut w = McapLog::new(NoSeek::new(file), path)?;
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
            },
            Logger {
                handle: Some(handle),
                path: path.into(),
                meta_tx: Some(meta_tx),
            },
        ))
    }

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

/// Channel ids, in the order they are created.
#[derive(Debug, Clone, Copy)]
struct Channels {
    true_state: u16,
    measurement: u16,
    estimate: u16,
    command: u16,
    mode: u16,
    transition: u16,
    timing: u16,
    fault: u16,
    stats: u16,
    solver: u16,
    miss: u16,
}

struct McapLog {
    w: mcap::Writer<NoSeek<SealedFile>>,
    ch: Channels,
    seq: u32,
    buf: Vec<u8>,
    messages: u64,
    path: PathBuf,
    last_mode: Option<Mode>,
}

fn num() -> serde_json::Value {
    serde_json::json!({"type": "number"})
}

fn schema(title: &str, props: &[(&str, serde_json::Value)]) -> Vec<u8> {
    let mut p = serde_json::Map::new();
    for (k, v) in props {
        p.insert((*k).to_string(), v.clone());
    }
    serde_json::to_vec(&serde_json::json!({"title": title, "type": "object", "properties": p}))
        .expect("static schema")
}

impl McapLog {
    fn new(out: NoSeek<SealedFile>, path: &Path) -> Result<Self, LogError> {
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
        let s = serde_json::json!({"type": "string"});
        let b = serde_json::json!({"type": "boolean"});
        let i = serde_json::json!({"type": "integer"});
        let mut add = |topic: &str,
                       title: &str,
                       props: &[(&str, serde_json::Value)]|
         -> Result<u16, LogError> {
            let sid = w
                .add_schema(title, "jsonschema", &schema(title, props))
                .map_err(me)?;
            w.add_channel(sid, topic, "json", &BTreeMap::new())
                .map_err(me)
        };
        let state_props = [
            ("t", num()),
            ("theta", num()),
            ("alpha", num()),
            ("theta_dot", num()),
            ("alpha_dot", num()),
        ];
        let ch = Channels {
            true_state: add(topic::TRUE_STATE, "qube.TrueState", &state_props)?,
            measurement: add(
                topic::MEASUREMENT,
                "qube.Measurement",
                &[
                    ("t", num()),
                    ("enc0", i.clone()),
                    ("enc1", i.clone()),
                    ("theta", num()),
                    ("alpha", num()),
                    ("read_ok", b.clone()),
                ],
            )?,
            estimate: add(
                topic::ESTIMATE,
                "qube.Estimate",
                &[
                    ("t", num()),
                    ("theta", num()),
                    ("alpha", num()),
                    ("theta_dot", num()),
                    ("alpha_dot", num()),
                    ("alpha_up", num()),
                ],
            )?,
            command: add(
                topic::COMMAND,
                "qube.Command",
                &[
                    ("t", num()),
                    ("v_requested", num()),
                    ("v_applied", num()),
                    ("theta_ref", num()),
                    ("controller", s.clone()),
                ],
            )?,
            mode: add(
                topic::MODE,
                "qube.Mode",
                &[("t", num()), ("mode", s.clone()), ("index", i.clone())],
            )?,
            transition: add(
                topic::TRANSITION,
                "qube.Transition",
                &[
                    ("t", num()),
                    ("k", i.clone()),
                    ("from", s.clone()),
                    ("to", s.clone()),
                    ("reason", s.clone()),
                ],
            )?,
            timing: add(
                topic::TIMING,
                "qube.Timing",
                &[
                    ("t", num()),
                    ("wake_us", num()),
                    ("read_us", num()),
                    ("estimate_us", num()),
                    ("control_us", num()),
                    ("write_us", num()),
                    ("total_us", num()),
                    ("post_write_us", num()),
                    ("deadline_miss", b.clone()),
                    ("skipped", i.clone()),
                ],
            )?,
            fault: add(
                topic::FAULT,
                "qube.Fault",
                &[("t", num()), ("k", i.clone()), ("fault", s.clone())],
            )?,
            stats: add(
                topic::STATS,
                "qube.Stats",
                &[("t", num()), ("dropped", i.clone())],
            )?,
            solver: add(
                topic::SOLVER,
                "qube.SolverTick",
                &[
                    ("t", num()),
                    ("k", i.clone()),
                    ("controller", s.clone()),
                    ("outcome", s.clone()),
                    ("iterations", i.clone()),
                    ("solve_us", num()),
                ],
            )?,
            miss: add(
                "/deadline_miss",
                "qube.DeadlineMiss",
                &[
                    ("t", num()),
                    ("k", i),
                    ("phase", s.clone()),
                    ("late_us", num()),
                    ("wake_us", num()),
                    ("read_us", num()),
                    ("estimate_us", num()),
                    ("decide_us", num()),
                    ("write_us", num()),
                    ("prepare_us", num()),
                ],
            )?,
        };
        Ok(Self {
            w,
            ch,
            seq: 0,
            buf: Vec::with_capacity(512),
            messages: 0,
            path: path.into(),
            last_mode: None,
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

    fn msg<T: Serialize>(&mut self, channel: u16, t: f64, v: &T) -> Result<(), LogError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, v).map_err(|e| LogError::Io {
            file: self.path.clone(),
            message: e.to_string(),
        })?;
        let ns = if t.is_finite() && t > 0.0 {
            (t * 1e9).round() as u64
        } else {
            0
        };
        self.seq = self.seq.wrapping_add(1);
        let h = MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: ns,
            publish_time: ns,
        };
        let buf = std::mem::take(&mut self.buf);
        let r = self.w.write_to_known_channel(&h, &buf);
        self.buf = buf;
        r.map_err(|e| self.err(e))?;
        self.messages += 1;
        Ok(())
    }

    fn record(&mut self, r: &Record) -> Result<(), LogError> {
        use serde_json::json;
        let ch = self.ch;
        match *r {
            Record::Tick(ref x) => {
                let t = x.t;
                if let Some(s) = x.true_state {
                    self.msg(ch.true_state, t, &json!({"t": t, "theta": s[0], "alpha": s[1], "theta_dot": s[2], "alpha_dot": s[3]}))?;
                }
                self.msg(
                    ch.measurement,
                    t,
                    &json!({"t": t, "enc0": x.enc0, "enc1": x.enc1, "theta": x.theta, "alpha": x.alpha, "read_ok": x.read_ok}),
                )?;
                let e = x.est;
                self.msg(
                    ch.estimate,
                    t,
                    &json!({"t": t, "theta": e[0], "alpha": e[1], "theta_dot": e[2], "alpha_dot": e[3], "alpha_up": crate::types::alpha_up(e[1])}),
                )?;
                self.msg(
                    ch.command,
                    t,
                    &json!({"t": t, "v_requested": x.v_requested, "v_applied": x.v_applied, "theta_ref": x.theta_ref, "controller": x.controller}),
                )?;
                if self.last_mode != Some(x.mode) || x.k % 50 == 0 {
                    self.last_mode = Some(x.mode);
                    self.msg(
                        ch.mode,
                        t,
                        &json!({"t": t, "mode": x.mode.as_str(), "index": x.mode.index()}),
                    )?;
                }
                if let Some((name, si)) = x.solver {
                    self.msg(
                        ch.solver,
                        t,
                        &json!({"t": t, "k": x.k, "controller": name, "outcome": si.outcome, "iterations": si.iterations, "solve_us": si.solve_ns as f64 * 1e-3}),
                    )?;
                }
                let tm = x.timing;
                self.msg(
                    ch.timing,
                    t,
                    &json!({
                        "t": t,
                        "wake_us": tm.wake_ns as f64 * 1e-3,
                        "read_us": tm.read_ns as f64 * 1e-3,
                        "estimate_us": tm.estimate_ns as f64 * 1e-3,
                        "control_us": tm.control_ns as f64 * 1e-3,
                        "write_us": tm.write_ns as f64 * 1e-3,
                        "total_us": tm.total_ns as f64 * 1e-3,
                        "post_write_us": tm.post_write_ns as f64 * 1e-3,
                        "deadline_miss": tm.deadline_miss,
                        "skipped": tm.skipped,
                    }),
                )?;
            }
            Record::Transition(tr) => {
                self.msg(
                    ch.transition,
                    tr.t,
                    &json!({"t": tr.t, "k": tr.k, "from": tr.from.as_str(), "to": tr.to.as_str(), "reason": tr.reason.to_string()}),
                )?;
                self.last_mode = Some(tr.to);
                self.msg(
                    ch.mode,
                    tr.t,
                    &json!({"t": tr.t, "mode": tr.to.as_str(), "index": tr.to.index()}),
                )?;
            }
            Record::Fault { t, k, fault } => {
                self.msg(
                    ch.fault,
                    t,
                    &json!({"t": t, "k": k, "fault": fault.as_str()}),
                )?;
            }
            Record::Miss(e) => {
                let us = |ns: i64| ns as f64 * 1e-3;
                let tm = e.timing;
                self.msg(
                    ch.miss,
                    e.t,
                    &json!({
                        "t": e.t,
                        "k": e.k,
                        "phase": e.phase.as_str(),
                        "late_us": us(e.late_ns),
                        "wake_us": us(tm.wake_ns),
                        "read_us": us(tm.read_ns as i64),
                        "estimate_us": us(tm.estimate_ns as i64),
                        "decide_us": us(tm.control_ns as i64),
                        "write_us": us(tm.write_ns as i64),
                        "prepare_us": us(tm.post_write_ns as i64),
                    }),
                )?;
            }
            Record::End { t, dropped } => {
                let t = if t.is_finite() { t } else { 0.0 };
                self.msg(ch.stats, t, &json!({"t": t, "dropped": dropped}))?;
            }
        }
        Ok(())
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
                    .map_err(|message| LogError::Mcap {
                        file: self.path.clone(),
                        message,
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
