//! One bounded pass over the records of an MCAP stream: the reader under every log reader.
//!
//! Why not `mcap::MessageStream`: it flattens chunks without a record-length limit, so one
//! bogus length inside a compressed chunk makes it allocate that many bytes (a 1 TB request
//! aborts the process). Here the crate's sans-I/O reader runs with
//! [`MCAP_RECORD_LIMIT`](crate::files::MCAP_RECORD_LIMIT), reads from any `Read` (a file is
//! streamed, never loaded whole), opens chunks, and stops at the first damage, reporting it
//! instead of failing: a log cut short by a crash reads back up to its last whole record.

use crate::files::MCAP_RECORD_LIMIT;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::HashMap;
use std::io::Read;

/// How a pass over a log ended.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ScanEnd {
    /// The data section's end (its `DataEnd` record) was reached: nothing written is missing.
    pub complete: bool,
    /// The first damage (what the MCAP reader said); the pass stopped there.
    pub damage: Option<String>,
    /// Bytes of input consumed before the pass ended.
    pub bytes: u64,
}

impl ScanEnd {
    /// "complete", or what is missing and why, for messages.
    pub fn describe(&self) -> String {
        match (&self.damage, self.complete) {
            (Some(d), _) => format!("damaged after {} bytes ({d})", self.bytes),
            (None, true) => "complete".into(),
            (None, false) => format!("cut short after {} bytes (no data end record)", self.bytes),
        }
    }
}

/// The stream is not an MCAP log at all, or could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    /// Reading the stream failed.
    #[error("cannot read: {0}")]
    Io(#[from] std::io::Error),
    /// The bytes are not an MCAP file (the reason: bad magic, bad record, ...).
    #[error("not an MCAP file ({0})")]
    NotMcap(String),
}

/// The topic of every channel seen so far, by channel id.
pub type Topics = HashMap<u16, String>;

/// Feed every record of `src` to `on` in file order, chunks opened (their records come
/// instead of the chunk), with the topics of the channels seen so far. Ends at the data end
/// record, at the end of input, or at the first damage. Errors only when nothing of `src`
/// reads as MCAP (bad magic, unreadable first record) or when reading fails.
pub fn scan<R: Read>(
    mut src: R,
    mut on: impl FnMut(&Record<'_>, &Topics),
) -> Result<ScanEnd, ScanError> {
    let opts = LinearReaderOptions::default()
        .with_skip_end_magic(true)
        .with_emit_chunks(false)
        .with_record_length_limit(MCAP_RECORD_LIMIT);
    let mut reader = LinearReader::new_with_options(opts);
    let mut topics = Topics::new();
    let mut records = 0u64;
    let mut end = ScanEnd::default();
    loop {
        let need = match reader.next_event() {
            None => return Ok(end),
            Some(Ok(LinearReadEvent::ReadRequest(n))) => n,
            Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                if opcode == mcap::records::op::DATA_END {
                    end.complete = true;
                    return Ok(end);
                }
                match mcap::parse_record(opcode, data) {
                    Ok(rec) => {
                        records += 1;
                        if let Record::Channel(c) = &rec {
                            topics.insert(c.id, c.topic.clone());
                        }
                        on(&rec, &topics);
                    }
                    Err(e) if records == 0 => return Err(ScanError::NotMcap(e.to_string())),
                    Err(e) => {
                        end.damage = Some(e.to_string());
                        return Ok(end);
                    }
                }
                continue;
            }
            Some(Err(e)) if records == 0 => return Err(ScanError::NotMcap(e.to_string())),
            Some(Err(e)) => {
                end.damage = Some(e.to_string());
                return Ok(end);
            }
        };
        let buf = reader.insert(need);
        let n = loop {
            match src.read(buf) {
                Ok(n) => break n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(ScanError::Io(e)),
            }
        };
        end.bytes += n as u64;
        reader.notify_read(n);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// A log with one channel in lz4 chunks of about 4 kB.
    pub(crate) fn sample(n: u32) -> Vec<u8> {
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Lz4))
                .chunk_size(Some(4096))
                .create(&mut buf)
                .unwrap();
            let sid = w.add_schema("m", "jsonschema", b"{}").unwrap();
            let ch = w
                .add_channel(sid, "/measurement", "json", &BTreeMap::new())
                .unwrap();
            for k in 0..n {
                w.write_to_known_channel(
                    &super::super::test_header(ch, k),
                    format!("{{\"t\": {k}}}").as_bytes(),
                )
                .unwrap();
            }
            w.finish().unwrap();
        }
        buf.into_inner()
    }

    fn count(bytes: &[u8]) -> (usize, ScanEnd) {
        let mut n = 0;
        let end = scan(bytes, |r, t| {
            if let Record::Message { header, .. } = r {
                assert_eq!(t[&header.channel_id], "/measurement");
                n += 1;
            }
        })
        .unwrap();
        (n, end)
    }

    #[test]
    fn reads_whole_and_cut_logs() {
        let b = sample(1000);
        let (n, end) = count(&b);
        assert_eq!(n, 1000);
        assert!(end.complete && end.damage.is_none(), "{end:?}");
        // Cut in the middle: the whole chunks before the cut, and no data end.
        let (n, end) = count(&b[..b.len() / 2]);
        assert!(n > 0 && n < 1000, "{n}");
        assert!(!end.complete, "{end:?}");
        assert!(matches!(
            scan(&b"not mcap"[..], |_, _| {}),
            Err(ScanError::NotMcap(_))
        ));
        assert!(matches!(
            scan(&[][..], |_, _| {}),
            Err(ScanError::NotMcap(_)) | Ok(_)
        ));
    }

    /// A record length of 2^40 inside a compressed chunk is damage, not a 1 TB allocation.
    #[test]
    fn a_bogus_length_inside_a_compressed_chunk_is_damage() {
        let b = sample(10);
        let bad = qube_testkit::mcap_bytes::with_bogus_inner_length(&b, 1 << 40);
        let (n, end) = count(&bad);
        assert_eq!(n, 0);
        assert!(end.damage.is_some(), "{end:?}");
    }
}
