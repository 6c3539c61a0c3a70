//! `qube log recover IN OUT`: everything readable of a damaged or unfinished log, written as a
//! finished, indexed MCAP file (summary, chunk and message indexes, statistics), so tools that
//! need the index (seeking readers, Foxglove's time bar) open it.
//!
//! The input is read by the bounded streaming [`scan`](super::scan) up to its first damage;
//! schemas, channels, messages, metadata and attachments are copied in file order (channel
//! and schema ids renumbered by the writer; a message whose channel record was lost is
//! skipped and counted).

use super::{open_log, LogError, ScanEnd};
use mcap::records::{MessageHeader, Record};
use std::collections::HashMap;
use std::io::BufWriter;
use std::path::Path;

/// What [`recover`] copied.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize)]
pub struct RecoverReport {
    /// Messages copied.
    pub messages: u64,
    /// Channel records copied.
    pub channels: u64,
    /// Schema records copied.
    pub schemas: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// Attachments copied.
    pub attachments: u64,
    /// Messages dropped because their channel was never declared before them.
    pub orphan_messages: u64,
    /// How the input ended (complete, or where it was damaged).
    #[serde(skip)]
    pub input: ScanEnd,
}

/// Read `input` up to its first damage and write what was read to `output` as a finished
/// MCAP file. `output` must be another file than `input`.
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport, LogError> {
    let out_err = |message: String| LogError::Io {
        file: output.into(),
        message,
    };
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize()) {
        if a == b {
            return Err(out_err(
                "is the input: write the recovered log to another file".into(),
            ));
        }
    }
    let src = open_log(input)?;
    let file = std::fs::File::create(output).map_err(|e| out_err(format!("cannot write: {e}")))?;
    let mcap_err = |e: mcap::McapError| LogError::Mcap {
        file: output.into(),
        message: e.to_string(),
    };
    let mut w = mcap::WriteOptions::new()
        .profile("")
        .library("qube log recover")
        .compression(Some(mcap::Compression::Lz4))
        .chunk_size(Some(1 << 20))
        .create(BufWriter::new(file))
        .map_err(mcap_err)?;
    let mut report = RecoverReport::default();
    let mut schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut failed: Option<mcap::McapError> = None;
    let end = super::scan(src, |rec, _| {
        if failed.is_some() {
            return;
        }
        let r = match rec {
            Record::Schema { header, data } => w
                .add_schema(&header.name, &header.encoding, data)
                .map(|id| {
                    schemas.insert(header.id, id);
                    report.schemas += 1;
                }),
            Record::Channel(c) => {
                let sid = if c.schema_id == 0 {
                    Some(0)
                } else {
                    schemas.get(&c.schema_id).copied()
                };
                match sid {
                    Some(sid) => w
                        .add_channel(sid, &c.topic, &c.message_encoding, &c.metadata)
                        .map(|id| {
                            channels.insert(c.id, id);
                            report.channels += 1;
                        }),
                    // A channel whose schema was lost: its messages become orphans.
                    None => Ok(()),
                }
            }
            Record::Message { header, data } => match channels.get(&header.channel_id) {
                Some(&id) => w
                    .write_to_known_channel(
                        &MessageHeader {
                            channel_id: id,
                            ..*header
                        },
                        data,
                    )
                    .map(|()| report.messages += 1),
                None => {
                    report.orphan_messages += 1;
                    Ok(())
                }
            },
            Record::Metadata(m) => w.write_metadata(m).map(|()| report.metadata += 1),
            Record::Attachment { header, data, .. } => w
                .attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name.clone(),
                    media_type: header.media_type.clone(),
                    data: std::borrow::Cow::Borrowed(data),
                })
                .map(|()| report.attachments += 1),
            _ => Ok(()),
        };
        if let Err(e) = r {
            failed = Some(e);
        }
    })
    .map_err(|e| LogError::scan(input, e))?;
    if let Some(e) = failed {
        return Err(mcap_err(e));
    }
    w.finish().map_err(mcap_err)?;
    let mut out = w.into_inner();
    std::io::Write::flush(&mut out).map_err(|e| out_err(format!("cannot write: {e}")))?;
    report.input = end;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cut_log_becomes_a_finished_indexed_one() {
        let d = std::env::temp_dir().join(format!("qube-recover-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let whole = super::super::scan::tests::sample(5000);
        // Cut at the end of the second chunk's records (whole chunks survive).
        let recs = qube_testkit::mcap_bytes::records(&whole);
        let chunks: Vec<_> = recs.iter().filter(|r| r.0 == 0x06).collect();
        assert!(chunks.len() >= 2, "{} chunks", chunks.len());
        let cut = &whole[..chunks[1].2 + 5];
        let inp = d.join("cut.mcap");
        let out = d.join("fixed.mcap");
        std::fs::write(&inp, cut).unwrap();
        let r = recover(&inp, &out).unwrap();
        assert!(r.messages > 0 && r.messages < 5000, "{r:?}");
        assert!(!r.input.complete);
        let b = std::fs::read(&out).unwrap();
        let mut strict = 0;
        for m in mcap::MessageStream::new(&b).unwrap() {
            m.unwrap();
            strict += 1;
        }
        assert_eq!(strict as u64, r.messages);
        let s = mcap::Summary::read(&b).unwrap().expect("indexed");
        assert_eq!(s.stats.unwrap().message_count, r.messages);
        // A complete input is copied whole; the input itself is never the output.
        std::fs::write(&inp, &whole).unwrap();
        assert_eq!(recover(&inp, &out).unwrap().messages, 5000);
        assert!(recover(&inp, &inp).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
