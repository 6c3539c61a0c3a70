//! The runtime's MCAP log, read back: the channel names `qube-runtime`'s logger writes and
//! the one decoder of its records that every reader uses (`qube plot`, the identification's
//! experiment reader, the tests).
//!
//! The log is JSON messages on the [`topic`] channels, one of each per tick on
//! `/measurement` (`t, enc0, enc1, theta, alpha, read_ok`) and `/command` (`t, v_requested,
//! v_applied, theta_ref, controller`), plus metadata records (`params`, `scenario` with the
//! scenario text under `toml`, and at a normal end the run summary). Every reader goes
//! through [`scan`]: streamed from the file, every record bounded by
//! [`crate::files::MCAP_RECORD_LIMIT`], so a log cut short (crash, SIGKILL) reads back up to
//! its first damaged record and a bogus length is damage, not an allocation. The writer's
//! file is a [`SealedFile`] (a complete MCAP file after every flush); [`recover`] rewrites a
//! damaged or unfinished log as a finished, indexed one. It lives here, below the runtime and
//! the identification, so that both read one format in one place without depending on each
//! other.

use crate::files::{open_input, ReadError};
use mcap::records::Record;
use std::collections::BTreeMap;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

/// The header of test message `k` on channel `ch` (its sequence number and times are `k`).
#[cfg(test)]
fn test_header(ch: u16, k: u32) -> mcap::records::MessageHeader {
    mcap::records::MessageHeader {
        channel_id: ch,
        sequence: k,
        log_time: k as u64,
        publish_time: k as u64,
    }
}

mod recover;
mod scan;
mod sealed;

pub use recover::{recover, RecoverReport};
pub use scan::{scan, ScanEnd, ScanError, Topics};
pub use sealed::SealedFile;

/// The channel names (MCAP topics) of the runtime's log.
pub mod topic {
    /// The simulator's true state (simulated runs only).
    pub const TRUE_STATE: &str = "/true_state";
    /// Raw encoder counts and the converted angles.
    pub const MEASUREMENT: &str = "/measurement";
    /// The estimate the controller used.
    pub const ESTIMATE: &str = "/estimate";
    /// The requested and applied voltage and the arm reference.
    pub const COMMAND: &str = "/command";
    /// The supervisor's mode (on change and every 50 ticks).
    pub const MODE: &str = "/mode";
    /// Supervisor transitions with their reason.
    pub const TRANSITION: &str = "/transition";
    /// Per-tick phase timing.
    pub const TIMING: &str = "/timing";
    /// Latched faults.
    pub const FAULT: &str = "/fault";
    /// End-of-run statistics (records the queue dropped).
    pub const STATS: &str = "/stats";
    /// Per-tick report of an optimisation-based controller.
    pub const SOLVER: &str = "/solver";
    /// The measurement validation: every tick that rejected an angle, and the tick that ended
    /// a ride-through.
    pub const VALIDATION: &str = "/validation";
    /// Every missed deadline: the phase charged, how late, each phase's time.
    pub const DEADLINE_MISS: &str = "/deadline_miss";
    /// Every plan of the online re-planner: reason, verdict (applied or why discarded),
    /// solver status, solve time, cost, iterations.
    pub const REPLAN: &str = "/replan";
    /// Live commands (`qube run --live`) with their answers.
    pub const LIVE_EVENTS: &str = "/live/events";
    /// The 3D scene of the QUBE (`foxglove.SceneUpdate`, protobuf).
    pub const SCENE: &str = "/scene";
    /// The scene's frame transforms (`foxglove.FrameTransforms`, protobuf).
    pub const TRANSFORMS: &str = "/tf";
}

/// Reading or writing a log file failed.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The input could not be opened or read (or is not a regular file).
    #[error(transparent)]
    Read(#[from] ReadError),
    /// An output could not be created or written.
    #[error("{file}: {message}")]
    Io {
        /// The output file.
        file: PathBuf,
        /// The operating system's error, as text.
        message: String,
    },
    /// The file is not an MCAP log (or the MCAP writer failed).
    #[error("{file}: MCAP: {message}")]
    Mcap {
        /// The log file.
        file: PathBuf,
        /// The MCAP reader's (or writer's) error, as text.
        message: String,
    },
}

impl LogError {
    fn scan(file: &Path, e: ScanError) -> Self {
        match e {
            ScanError::Io(source) => LogError::Read(ReadError::Io {
                file: file.into(),
                source,
            }),
            ScanError::NotMcap(message) => LogError::Mcap {
                file: file.into(),
                message: format!("not an MCAP log ({message})"),
            },
        }
    }
}

/// A log file opened for one streamed pass.
fn open_log(path: &Path) -> Result<BufReader<std::fs::File>, LogError> {
    let (f, _) = open_input(path)?;
    Ok(BufReader::with_capacity(1 << 16, f))
}

/// The series `qube plot`, the identification and the tests need, read back from a log
/// (also from a truncated one: the streaming reader stops at the first damaged record).
#[derive(Debug, Clone, Default)]
pub struct LogData {
    /// Tick times \[s\] of the paired measurement/command samples, from the start of the run.
    pub t: Vec<f64>,
    /// Arm angle theta \[rad\] per sample (model convention, positive counter-clockwise).
    pub theta: Vec<f64>,
    /// Pendulum angle alpha \[rad\] per sample (0 hanging down, pi upright).
    pub alpha: Vec<f64>,
    /// The voltage applied to the motor after the safety layer \[V\] per sample.
    pub v_applied: Vec<f64>,
    /// `theta_ref` per sample; NaN where a `/command` message has none.
    pub theta_ref: Vec<f64>,
    /// Times \[s\] of the `/mode` messages (one per mode change), paired with `mode`.
    pub mode_t: Vec<f64>,
    /// The `/mode` messages' mode names (the runtime's `Mode::as_str`).
    pub mode: Vec<String>,
    /// Supervisor transitions `(t [s], from, to, reason)` from `/transition`.
    pub transitions: Vec<(f64, String, String, String)>,
    /// Latched faults `(t [s], fault name)` from `/fault`.
    pub faults: Vec<(f64, String)>,
    /// Records the telemetry queue dropped (end-of-run `/stats`); `None` when the log has no
    /// stats record (a truncated log).
    pub dropped: Option<u64>,
    /// Total messages read.
    pub messages: u64,
    /// `/measurement` and `/command` messages read (before pairing them by tick).
    pub measurements: usize,
    /// `/command` messages read (see `measurements`).
    pub commands: usize,
    /// Every `/command` message carried a numeric `theta_ref`.
    pub theta_ref_complete: bool,
    /// The reader hit a damaged or truncated record, or the file ended before its data end
    /// record (an unfinished log; a killed run's log ends properly since `SealedFile`).
    pub truncated: bool,
    /// How the pass ended (complete, or where and why it stopped).
    pub end: ScanEnd,
    /// The metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

/// Decode a log from `src` in one streamed pass: the messages, measurements and commands
/// paired by tick (truncated to the shorter of the two), and the metadata records.
pub fn decode<R: Read>(src: R) -> Result<LogData, ScanError> {
    let mut d = LogData {
        theta_ref_complete: true,
        ..LogData::default()
    };
    let f = |v: &serde_json::Value, k: &str| v.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
    let s = |v: &serde_json::Value, k: &str| {
        v.get(k).and_then(|x| x.as_str()).unwrap_or("").to_string()
    };
    // Measurements are paired with commands by order; both come from one tick.
    let mut cmd_v = Vec::new();
    let mut cmd_ref = Vec::new();
    let end = scan(src, |rec, topics| {
        let (header, data) = match rec {
            Record::Message { header, data } => (header, data),
            Record::Metadata(m) => {
                d.metadata.insert(m.name.clone(), m.metadata.clone());
                return;
            }
            _ => return,
        };
        d.messages += 1;
        let Some(topic) = topics.get(&header.channel_id) else {
            return;
        };
        let v: serde_json::Value = match serde_json::from_slice(data) {
            Ok(v) => v,
            Err(_) => return,
        };
        match topic.as_str() {
            topic::MEASUREMENT => {
                d.t.push(f(&v, "t"));
                d.theta.push(f(&v, "theta"));
                d.alpha.push(f(&v, "alpha"));
            }
            topic::COMMAND => {
                cmd_v.push(f(&v, "v_applied"));
                match v.get("theta_ref").and_then(|x| x.as_f64()) {
                    Some(x) => cmd_ref.push(x),
                    None => {
                        d.theta_ref_complete = false;
                        cmd_ref.push(f64::NAN);
                    }
                }
            }
            topic::MODE => {
                d.mode_t.push(f(&v, "t"));
                d.mode.push(s(&v, "mode"));
            }
            topic::TRANSITION => {
                d.transitions
                    .push((f(&v, "t"), s(&v, "from"), s(&v, "to"), s(&v, "reason")))
            }
            topic::FAULT => d.faults.push((f(&v, "t"), s(&v, "fault"))),
            topic::STATS => d.dropped = v.get("dropped").and_then(|x| x.as_u64()),
            _ => {}
        }
    })?;
    d.truncated = end.damage.is_some() || !end.complete;
    d.end = end;
    d.measurements = d.t.len();
    d.commands = cmd_v.len();
    let n = d.t.len().min(cmd_v.len());
    d.t.truncate(n);
    d.theta.truncate(n);
    d.alpha.truncate(n);
    cmd_v.truncate(n);
    cmd_ref.truncate(n);
    d.v_applied = cmd_v;
    d.theta_ref = cmd_ref;
    Ok(d)
}

/// The metadata records of an MCAP stream by name (a damaged tail ends the scan, so a
/// truncated log keeps the records written before the damage).
pub fn read_metadata<R: Read>(src: R) -> BTreeMap<String, BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    let _ = scan(src, |rec, _| {
        if let Record::Metadata(m) = rec {
            out.insert(m.name.clone(), m.metadata.clone());
        }
    });
    out
}

/// Read a log file ([`decode`], streamed).
pub fn read_log(path: &Path) -> Result<LogData, LogError> {
    decode(open_log(path)?).map_err(|e| LogError::scan(path, e))
}

/// The JSON messages of one channel (`/solver`, `/transition`, ...) in file order, from a
/// complete or a truncated log. For tests and tools, not for the tick.
pub fn read_topic(path: &Path, topic: &str) -> Result<Vec<serde_json::Value>, LogError> {
    let mut out = Vec::new();
    scan(open_log(path)?, |rec, topics| {
        if let Record::Message { header, data } = rec {
            if topics.get(&header.channel_id).is_some_and(|t| t == topic) {
                if let Ok(v) = serde_json::from_slice(data) {
                    out.push(v);
                }
            }
        }
    })
    .map_err(|e| LogError::scan(path, e))?;
    Ok(out)
}

/// Attachments by name and bytes, in file order.
pub type Attachments = Vec<(String, Vec<u8>)>;

/// The attachments whose name starts with `prefix`, in file order (name, bytes), and how the
/// pass ended (a truncated log yields those written before the damage).
pub fn read_attachments<R: Read>(
    src: R,
    prefix: &str,
) -> Result<(Attachments, ScanEnd), ScanError> {
    let mut out = Vec::new();
    let end = scan(src, |rec, _| {
        if let Record::Attachment { header, data, .. } = rec {
            if header.name.starts_with(prefix) {
                out.push((header.name.clone(), data.to_vec()));
            }
        }
    })?;
    Ok((out, end))
}

/// [`read_attachments`] of a log file.
pub fn read_attachments_from(
    path: &Path,
    prefix: &str,
) -> Result<(Attachments, ScanEnd), LogError> {
    read_attachments(open_log(path)?, prefix).map_err(|e| LogError::scan(path, e))
}

/// One field of a channel over its messages.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// Numbers (booleans as 0/1; NaN where a message lacks the field or holds another type).
    Number(Vec<f64>),
    /// Strings (other non-numeric values as their compact JSON text; "" where missing).
    Text(Vec<String>),
}

impl Column {
    /// Number of rows.
    pub fn len(&self) -> usize {
        match self {
            Column::Number(v) => v.len(),
            Column::Text(v) => v.len(),
        }
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Every channel of a log as columns: `channels[topic][field]`, one row per message in file
/// order (a script's or a notebook's view of a run; [`read_log`] is the tick-paired subset the
/// plots use).
#[derive(Debug, Clone, Default)]
pub struct Channels {
    /// Topic -> field -> column. A field's type is that of its first non-null value.
    pub channels: BTreeMap<String, BTreeMap<String, Column>>,
    /// The metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// The reader hit a damaged or truncated record (expected after SIGKILL).
    pub truncated: bool,
}

fn json_number(v: &serde_json::Value) -> Option<f64> {
    match v {
        serde_json::Value::Number(n) => n.as_f64(),
        serde_json::Value::Bool(b) => Some(f64::from(u8::from(*b))),
        _ => None,
    }
}

fn json_text(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Null => String::new(),
        other => other.to_string(),
    }
}

/// Decode every channel of a log into columns ([`Channels`]), in one bounded streaming pass
/// ([`scan`]: a truncated or damaged log yields what was written before the damage).
pub fn decode_channels<R: Read>(src: R) -> Result<Channels, ScanError> {
    let mut out = Channels::default();
    // Rows per topic so far: a field first seen late is padded for the rows before it.
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    let end = scan(src, |rec, topics| {
        let (header, data) = match rec {
            Record::Message { header, data } => (header, data),
            Record::Metadata(m) => {
                out.metadata.insert(m.name.clone(), m.metadata.clone());
                return;
            }
            _ => return,
        };
        let Some(topic) = topics.get(&header.channel_id) else {
            return;
        };
        let Ok(serde_json::Value::Object(obj)) = serde_json::from_slice(data) else {
            return;
        };
        let n = rows.entry(topic.clone()).or_insert(0);
        let cols = out.channels.entry(topic.clone()).or_default();
        for (k, v) in &obj {
            if !cols.contains_key(k) {
                if v.is_null() {
                    continue;
                }
                let col = match json_number(v) {
                    Some(_) => Column::Number(vec![f64::NAN; *n]),
                    None => Column::Text(vec![String::new(); *n]),
                };
                cols.insert(k.clone(), col);
            }
        }
        for (k, col) in cols.iter_mut() {
            let v = obj.get(k);
            match col {
                Column::Number(c) => c.push(v.and_then(json_number).unwrap_or(f64::NAN)),
                Column::Text(c) => c.push(v.map(json_text).unwrap_or_default()),
            }
        }
        *n += 1;
    })?;
    out.truncated = end.damage.is_some();
    Ok(out)
}

/// Read every channel of a log file as columns ([`decode_channels`]).
///
/// ```no_run
/// use qube_plant::log::{read_channels, Column};
/// let ch = read_channels(std::path::Path::new("out/swingup_mpc.mcap")).unwrap();
/// if let Some(Column::Number(theta)) = ch.channels["/measurement"].get("theta") {
///     println!("{} samples, last theta {:.3} rad", theta.len(), theta[theta.len() - 1]);
/// }
/// ```
pub fn read_channels(path: &Path) -> Result<Channels, LogError> {
    decode_channels(open_log(path)?).map_err(|e| LogError::scan(path, e))
}

/// True when the file ends with a complete summary and the end magic (a normal end, SIGINT or
/// SIGTERM), false when it was cut short (SIGKILL, power loss).
pub fn log_is_finalised(path: &Path) -> Result<bool, LogError> {
    // A strict pass first: every record whole, up to the data end.
    let end = scan(open_log(path)?, |_, _| {}).map_err(|e| LogError::scan(path, e))?;
    if !end.complete || end.damage.is_some() {
        return Ok(false);
    }
    let (mut f, size) = open_input(path)?;
    let mut bytes = Vec::with_capacity(size as usize);
    f.read_to_end(&mut bytes).map_err(|source| ReadError::Io {
        file: path.into(),
        source,
    })?;
    if !bytes.ends_with(mcap::MAGIC) {
        return Ok(false);
    }
    Ok(matches!(mcap::Summary::read(&bytes), Ok(Some(_))))
}
