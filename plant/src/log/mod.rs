//! The runtime's MCAP log, read back: the channel names `qube-runtime`'s logger writes and
//! the one decoder of its records that every reader uses (`qube plot`, the identification's
//! experiment reader, the tests).
//!
//! The log is JSON messages on the [`topic`] channels, one of each per tick on
//! `/measurement` (`t, enc0, enc1, theta, alpha, read_ok`) and `/command` (`t, v_requested,
//! v_applied, theta_ref, controller`), plus metadata records (`params`, `scenario` with the
//! scenario text under `toml`, and at a normal end the run summary). Reading uses the MCAP
//! streaming reader, so a log cut short (crash, SIGKILL) reads back up to its first damaged
//! record. It lives here, below the runtime and the identification, so that both read one
//! format in one place without depending on each other.

use mcap::records::Metadata;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
}

/// Reading or writing a log file failed.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{file}: {message}")]
    Io { file: PathBuf, message: String },
    #[error("{file}: MCAP: {message}")]
    Mcap { file: PathBuf, message: String },
}

/// The series `qube plot`, the identification and the tests need, read back from a log
/// (also from a truncated one: the streaming reader stops at the first damaged record).
#[derive(Debug, Clone, Default)]
pub struct LogData {
    pub t: Vec<f64>,
    pub theta: Vec<f64>,
    pub alpha: Vec<f64>,
    pub v_applied: Vec<f64>,
    /// `theta_ref` per sample; NaN where a `/command` message has none.
    pub theta_ref: Vec<f64>,
    pub mode_t: Vec<f64>,
    /// The `/mode` messages' mode names (the runtime's `Mode::as_str`).
    pub mode: Vec<String>,
    pub transitions: Vec<(f64, String, String, String)>,
    pub faults: Vec<(f64, String)>,
    pub dropped: Option<u64>,
    /// Total messages read.
    pub messages: u64,
    /// `/measurement` and `/command` messages read (before pairing them by tick).
    pub measurements: usize,
    pub commands: usize,
    /// Every `/command` message carried a numeric `theta_ref`.
    pub theta_ref_complete: bool,
    /// The reader hit a damaged or truncated record (expected after SIGKILL).
    pub truncated: bool,
    /// The metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

/// Decode a log's bytes: one pass of the streaming reader over the messages, measurements and
/// commands paired by tick (truncated to the shorter of the two), and the metadata records.
pub fn decode(bytes: &[u8]) -> Result<LogData, mcap::McapError> {
    let mut d = LogData {
        theta_ref_complete: true,
        ..LogData::default()
    };
    let f = |v: &serde_json::Value, k: &str| v.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
    let s = |v: &serde_json::Value, k: &str| {
        v.get(k).and_then(|x| x.as_str()).unwrap_or("").to_string()
    };
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())?;
    // Measurements are paired with commands by order; both come from one tick.
    let mut cmd_v = Vec::new();
    let mut cmd_ref = Vec::new();
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(_) => {
                d.truncated = true;
                break;
            }
        };
        d.messages += 1;
        let v: serde_json::Value = match serde_json::from_slice(&m.data) {
            Ok(v) => v,
            Err(_) => continue,
        };
        match m.channel.topic.as_str() {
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
    }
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
    d.metadata = read_metadata(bytes);
    Ok(d)
}

/// The top-level metadata records of an MCAP file by name (a damaged tail ends the scan, so
/// a truncated log keeps the records written before the damage).
pub fn read_metadata(bytes: &[u8]) -> BTreeMap<String, BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    let Ok(reader) = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    ) else {
        return out;
    };
    for rec in reader {
        match rec {
            Ok(mcap::records::Record::Metadata(Metadata { name, metadata })) => {
                out.insert(name, metadata);
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    out
}

/// Read a log file with the MCAP streaming reader ([`decode`]).
pub fn read_log(path: &Path) -> Result<LogData, LogError> {
    let bytes = std::fs::read(path).map_err(|e| LogError::Io {
        file: path.into(),
        message: format!("cannot read: {e}"),
    })?;
    decode(&bytes).map_err(|e| LogError::Mcap {
        file: path.into(),
        message: e.to_string(),
    })
}

/// The JSON messages of one channel (`/solver`, `/transition`, ...) in file order, from a
/// complete or a truncated log. For tests and tools, not for the tick.
pub fn read_topic(path: &Path, topic: &str) -> Result<Vec<serde_json::Value>, LogError> {
    let bytes = std::fs::read(path).map_err(|e| LogError::Io {
        file: path.into(),
        message: e.to_string(),
    })?;
    let mut out = Vec::new();
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| LogError::Mcap {
            file: path.into(),
            message: e.to_string(),
        })?;
    for m in stream {
        let Ok(m) = m else { break };
        if m.channel.topic == topic {
            if let Ok(v) = serde_json::from_slice(&m.data) {
                out.push(v);
            }
        }
    }
    Ok(out)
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

/// Decode every channel of a log's bytes into columns ([`Channels`]).
pub fn decode_channels(bytes: &[u8]) -> Result<Channels, mcap::McapError> {
    let mut out = Channels::default();
    // Rows per topic so far: a field first seen late is padded for the rows before it.
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())?;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(_) => {
                out.truncated = true;
                break;
            }
        };
        let Ok(serde_json::Value::Object(obj)) = serde_json::from_slice(&m.data) else {
            continue;
        };
        let topic = m.channel.topic.clone();
        let n = rows.entry(topic.clone()).or_insert(0);
        let cols = out.channels.entry(topic).or_default();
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
    }
    out.metadata = read_metadata(bytes);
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
    let bytes = std::fs::read(path).map_err(|e| LogError::Io {
        file: path.into(),
        message: format!("cannot read: {e}"),
    })?;
    decode_channels(&bytes).map_err(|e| LogError::Mcap {
        file: path.into(),
        message: e.to_string(),
    })
}

/// True when the file ends with a complete summary and the end magic (a normal end, SIGINT or
/// SIGTERM), false when it was cut short (SIGKILL, power loss).
pub fn log_is_finalised(path: &Path) -> Result<bool, LogError> {
    let bytes = std::fs::read(path).map_err(|e| LogError::Io {
        file: path.into(),
        message: format!("cannot read: {e}"),
    })?;
    if !bytes.ends_with(mcap::MAGIC) {
        return Ok(false);
    }
    // A strict pass of the streaming reader over the whole file must succeed too.
    let stream = match mcap::MessageStream::new(&bytes) {
        Ok(s) => s,
        Err(_) => return Ok(false),
    };
    for m in stream {
        if m.is_err() {
            return Ok(false);
        }
    }
    Ok(matches!(mcap::Summary::read(&bytes), Ok(Some(_))))
}
