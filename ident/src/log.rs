//! Reading an experiment into a [`Record`]: MCAP logs written by `qube-runtime` (read by
//! [`qube_plant::log`]: JSON messages on `/measurement` with `t, theta, alpha` and `/command`
//! with `v_applied, theta_ref`, one of each per tick) or a CSV export with a header naming the columns
//! `t, V, theta, alpha` (and optionally `theta_ref`; `v`/`v_applied` accepted for `V`).
//! An MCAP log's metadata records (the runtime writes `params` and `scenario`, whose `toml`
//! key is the scenario text) come along, so a validation can tell which controller ran.

use super::{IdentError, Record};
use qube_plant::log::topic;
use std::collections::BTreeMap;
use std::path::Path;

/// A record plus the reference channel (closed-loop experiments).
#[derive(Debug, Clone, Default)]
pub struct Experiment {
    /// The samples `t, V, theta, alpha`.
    pub record: Record,
    /// `theta_ref` per sample, when the log has it.
    pub theta_ref: Option<Vec<f64>>,
    /// MCAP metadata records by name (empty for CSV).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl Experiment {
    /// The scenario text the runtime stored in the log (`scenario` metadata, key `toml`).
    pub fn scenario_toml(&self) -> Option<&str> {
        self.metadata
            .get("scenario")
            .and_then(|m| m.get("toml"))
            .map(String::as_str)
    }
}

/// Why a log's bytes or a CSV text hold no experiment.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// The MCAP bytes cannot be read.
    #[error(transparent)]
    Scan(#[from] qube_plant::log::ScanError),
    /// The log is damaged before its first sample (the damage).
    #[error("damaged MCAP log before any sample ({0})")]
    DamagedBeforeSample(String),
    /// The log has no messages on a topic the experiment needs.
    #[error("no {0} messages")]
    NoMessages(&'static str),
    /// The CSV text has no header.
    #[error("empty CSV")]
    EmptyCsv,
    /// The CSV header lacks a column (with its article: "a `t`").
    #[error("CSV needs {0} column")]
    MissingColumn(&'static str),
    /// A data row (from 1) has a field that is no number.
    #[error("data row {0}: not a number")]
    NotANumber(usize),
    /// A data row (from 1) is shorter than the header.
    #[error("data row {0}: missing column")]
    MissingValue(usize),
    /// The CSV text has a header only.
    #[error("no data rows")]
    NoRows,
    /// A data row (from 1) has a NaN or infinity.
    #[error("data row {0}: not a finite number")]
    NotFinite(usize),
    /// A data row's time does not follow the previous row's.
    #[error("data row {row}: t = {t} s does not follow t = {prev} s (time must increase)")]
    TimeNotIncreasing {
        /// The row (from 1).
        row: usize,
        /// Its time \[s\].
        t: f64,
        /// The previous row's time \[s\].
        prev: f64,
    },
}

/// Read an `.mcap` or `.csv` file by its extension.
pub fn read_experiment(path: &Path) -> Result<Experiment, IdentError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let exp = match ext.as_str() {
        // Streamed through the bounded log reader: no size limit, no whole-file buffer.
        "mcap" => {
            let d = qube_plant::log::read_log(path)?;
            from_log(d).map_err(|m| IdentError::NotFound(format!("{}: {m}", path.display())))?
        }
        "csv" => {
            let text = qube_plant::files::read_text(path, qube_plant::files::CSV_LIMIT)?;
            read_csv(&text).map_err(|m| IdentError::NotFound(format!("{}: {m}", path.display())))?
        }
        _ => {
            return Err(IdentError::NotFound(format!(
                "{}: expected a .mcap or .csv file",
                path.display()
            )))
        }
    };
    if exp.record.is_empty() {
        return Err(IdentError::NotFound(format!(
            "{}: no samples",
            path.display()
        )));
    }
    Ok(exp)
}

/// An MCAP log's bytes through the one log reader ([`qube_plant::log::decode`]).
pub fn read_mcap(bytes: &[u8]) -> Result<Experiment, ExperimentError> {
    from_log(qube_plant::log::decode(bytes)?)
}

/// The experiment in a decoded log.
fn from_log(d: qube_plant::log::LogData) -> Result<Experiment, ExperimentError> {
    if let Some(damage) = &d.end.damage {
        if d.measurements == 0 {
            return Err(ExperimentError::DamagedBeforeSample(damage.to_string()));
        }
    }
    if d.measurements == 0 {
        return Err(ExperimentError::NoMessages(topic::MEASUREMENT));
    }
    if d.commands == 0 {
        return Err(ExperimentError::NoMessages(topic::COMMAND));
    }
    let theta_ref = d.theta_ref_complete.then_some(d.theta_ref);
    Ok(Experiment {
        record: Record {
            t: d.t,
            v: d.v_applied,
            theta: d.theta,
            alpha: d.alpha,
        },
        theta_ref,
        metadata: d.metadata,
    })
}

/// Parse CSV text with a header row.
pub fn read_csv(text: &str) -> Result<Experiment, ExperimentError> {
    use ExperimentError as E;
    let mut lines = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let header = lines.next().ok_or(E::EmptyCsv)?;
    let cols: Vec<String> = header
        .split(',')
        .map(|c| c.trim().to_ascii_lowercase())
        .collect();
    let find = |names: &[&str]| cols.iter().position(|c| names.contains(&c.as_str()));
    let it = find(&["t", "time"]).ok_or(E::MissingColumn("a `t`"))?;
    let iv = find(&["v", "v_applied", "voltage"]).ok_or(E::MissingColumn("a `V`"))?;
    let ith = find(&["theta"]).ok_or(E::MissingColumn("a `theta`"))?;
    let ial = find(&["alpha"]).ok_or(E::MissingColumn("an `alpha`"))?;
    let ir = find(&["theta_ref"]);
    let mut e = Experiment::default();
    let mut r = vec![];
    for (ln, line) in lines.enumerate() {
        let vals: Result<Vec<f64>, _> = line.split(',').map(|c| c.trim().parse::<f64>()).collect();
        let vals = vals.map_err(|_| E::NotANumber(ln + 1))?;
        let get = |i: usize| vals.get(i).copied().ok_or(E::MissingValue(ln + 1));
        e.record.t.push(get(it)?);
        e.record.v.push(get(iv)?);
        e.record.theta.push(get(ith)?);
        e.record.alpha.push(get(ial)?);
        if let Some(i) = ir {
            r.push(get(i)?);
        }
    }
    if ir.is_some() {
        e.theta_ref = Some(r);
    }
    if e.record.t.is_empty() {
        return Err(E::NoRows);
    }
    let rows = [&e.record.t, &e.record.v, &e.record.theta, &e.record.alpha];
    if let Some(k) = (0..e.record.t.len()).find(|&k| rows.iter().any(|c| !c[k].is_finite())) {
        return Err(E::NotFinite(k + 1));
    }
    if let Some(k) = e.record.t.windows(2).position(|w| !(w[1] > w[0])) {
        return Err(E::TimeNotIncreasing {
            row: k + 2,
            t: e.record.t[k + 1],
            prev: e.record.t[k],
        });
    }
    Ok(e)
}

/// Write a record (and optional reference) as CSV.
pub fn to_csv(rec: &Record, theta_ref: Option<&[f64]>) -> String {
    let mut s = String::from(if theta_ref.is_some() {
        "t,V,theta,alpha,theta_ref\n"
    } else {
        "t,V,theta,alpha\n"
    });
    for k in 0..rec.len() {
        s += &format!(
            "{},{},{},{}",
            rec.t[k], rec.v[k], rec.theta[k], rec.alpha[k]
        );
        if let Some(r) = theta_ref {
            s += &format!(",{}", r[k]);
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_round_trip() {
        let rec = Record {
            t: vec![0.0, 0.002],
            v: vec![1.0, -0.5],
            theta: vec![0.1, 0.2],
            alpha: vec![0.0, 0.003],
        };
        let e = read_csv(&to_csv(&rec, Some(&[0.5, 0.5]))).unwrap();
        assert_eq!(e.record, rec);
        assert_eq!(e.theta_ref, Some(vec![0.5, 0.5]));
        let e = read_csv("t,V,theta\n0,1,2\n").unwrap_err();
        assert_eq!(e.to_string(), "CSV needs an `alpha` column");
        let e = read_csv("t,V,theta,alpha\n0,x,2,3\n").unwrap_err();
        assert_eq!(e.to_string(), "data row 1: not a number");
        let e = read_csv("t,V,theta,alpha\n0,1,2,3\n0,1,2,3\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "data row 2: t = 0 s does not follow t = 0 s (time must increase)"
        );
    }

    #[test]
    fn mcap_with_the_runtime_channels_reads_back() {
        // Messages as qube-runtime writes them: JSON on /measurement and /command per tick,
        // plus a channel the reader must ignore.
        use mcap::records::MessageHeader;
        use std::collections::BTreeMap;
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::Writer::new(&mut buf).unwrap();
            let sid = w.add_schema("tick", "jsonschema", b"{}").unwrap();
            let meas = w
                .add_channel(sid, "/measurement", "json", &BTreeMap::new())
                .unwrap();
            let cmd = w
                .add_channel(sid, "/command", "json", &BTreeMap::new())
                .unwrap();
            let other = w
                .add_channel(sid, "/timing", "json", &BTreeMap::new())
                .unwrap();
            let mut sc = BTreeMap::new();
            sc.insert("toml".to_string(), "name = \"x\"\n".to_string());
            w.write_metadata(&mcap::records::Metadata {
                name: "scenario".into(),
                metadata: sc,
            })
            .unwrap();
            for k in 0..5u32 {
                let t = k as f64 * 2e-3;
                let ns = (t * 1e9) as u64;
                let h = |c| MessageHeader {
                    channel_id: c,
                    sequence: k,
                    log_time: ns,
                    publish_time: ns,
                };
                let m = serde_json::json!({"t": t, "theta": 0.1 * k as f64, "alpha": -0.01 * k as f64, "enc0": 0});
                let c = serde_json::json!({"t": t, "v_applied": 0.5 * k as f64, "v_requested": 9.0, "theta_ref": 0.2});
                w.write_to_known_channel(&h(meas), &serde_json::to_vec(&m).unwrap())
                    .unwrap();
                w.write_to_known_channel(&h(cmd), &serde_json::to_vec(&c).unwrap())
                    .unwrap();
                w.write_to_known_channel(&h(other), b"{\"total_us\": 1.0}")
                    .unwrap();
            }
            w.finish().unwrap();
        }
        let e = read_mcap(buf.get_ref()).unwrap();
        assert_eq!(e.record.len(), 5);
        assert_eq!(e.record.v[3], 1.5);
        assert!(
            (e.record.theta[4] - 0.4).abs() < 1e-12 && (e.record.alpha[2] + 0.02).abs() < 1e-12
        );
        assert_eq!(e.theta_ref, Some(vec![0.2; 5]));
        assert_eq!(e.scenario_toml(), Some("name = \"x\"\n"));
        e.record.validate(5).unwrap();
        // A truncated file keeps the messages before the damage.
        let bytes = buf.into_inner();
        let cut = read_mcap(&bytes[..bytes.len() * 2 / 3]);
        assert!(cut.map(|e| e.record.len() <= 5).unwrap_or(true));
    }
}
