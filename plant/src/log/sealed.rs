//! A log file that is a complete MCAP file after every flush, so a run killed at any moment
//! (SIGKILL, power loss) leaves a file that every MCAP reader opens, the strict ones included.
//!
//! How: the MCAP writer runs with seeking disabled (each chunk is built in memory and written
//! whole), its bytes collect in memory, and each [`std::io::Write::flush`] writes them in one
//! positioned write followed by a provisional end: a `DataEnd` record, a `Footer` without a
//! summary and the end magic. The next flush writes over that provisional end. A reader of a
//! killed log therefore sees whole chunks, then a proper end; readers that need the summary
//! (indexes, statistics) fall back to a linear read, as the format allows when the footer's
//! `summary_start` is 0. When the writer finishes, its real end (summary, footer, magic)
//! replaces the provisional one. `qube log recover` turns any readable log into an indexed one.
//!
//! Only a kill during the one write of a flush (microseconds every flush period) can leave a
//! torn end; the streaming readers and `qube log recover` still read everything before it.

use std::fs::File;
use std::io::{self, Write};
use std::os::unix::fs::FileExt;
use std::path::Path;

/// `DataEnd` (no data CRC), `Footer` (no summary), end magic: 13 + 29 + 8 bytes.
fn provisional_end() -> [u8; 50] {
    let mut t = [0u8; 50];
    t[0] = mcap::records::op::DATA_END;
    t[1..9].copy_from_slice(&4u64.to_le_bytes());
    // data_section_crc 0 = not computed (bytes 9..13)
    t[13] = mcap::records::op::FOOTER;
    t[14..22].copy_from_slice(&20u64.to_le_bytes());
    // summary_start 0, summary_offset_start 0, summary_crc 0 (bytes 22..42)
    t[42..50].copy_from_slice(mcap::MAGIC);
    t
}

/// True when `b` ends with a footer record and the end magic: the writer has finished.
fn ends_with_footer(b: &[u8]) -> bool {
    let n = b.len();
    n >= 37
        && b.ends_with(mcap::MAGIC)
        && b[n - 37] == mcap::records::op::FOOTER
        && b[n - 36..n - 28] == 20u64.to_le_bytes()
}

/// The log file under the MCAP writer (wrap it in `mcap::write::NoSeek` and create the writer
/// with `disable_seeking(true)`). See the module docs.
#[derive(Debug)]
pub struct SealedFile {
    file: File,
    /// Bytes the writer produced since the last flush.
    pending: Vec<u8>,
    /// Bytes of the log on disk, not counting the provisional end.
    written: u64,
    /// Length of the file on disk (with the provisional end, if any).
    on_disk: u64,
}

impl SealedFile {
    /// Create (or truncate) `path`.
    pub fn create(path: &Path) -> io::Result<Self> {
        Ok(Self {
            file: File::create(path)?,
            pending: Vec::with_capacity(64 << 10),
            written: 0,
            on_disk: 0,
        })
    }

    /// Write what the writer produced, then the provisional end unless the writer has
    /// written its own.
    fn seal(&mut self) -> io::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let finished = ends_with_footer(&self.pending);
        let body = self.pending.len();
        if !finished {
            self.pending.extend_from_slice(&provisional_end());
        }
        let r = self.file.write_all_at(&self.pending, self.written);
        self.pending.truncate(body);
        r?;
        let end = self.written + self.pending.len() as u64 + if finished { 0 } else { 50 };
        if end < self.on_disk {
            self.file.set_len(end)?;
        }
        self.on_disk = end;
        self.written += body as u64;
        self.pending.clear();
        Ok(())
    }

    /// Flush what is left and sync the file to disk (call after the writer finished).
    pub fn finish(mut self) -> io::Result<()> {
        self.seal()?;
        self.file.sync_data()
    }
}

impl Write for SealedFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.pending.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        self.seal()
    }
}

impl Drop for SealedFile {
    fn drop(&mut self) {
        let _ = self.seal();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcap::write::NoSeek;
    use std::collections::BTreeMap;

    fn writer(path: &Path) -> mcap::Writer<NoSeek<SealedFile>> {
        mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .disable_seeking(true)
            .create(NoSeek::new(SealedFile::create(path).unwrap()))
            .unwrap()
    }

    fn strict_messages(b: &[u8]) -> usize {
        let mut n = 0;
        for m in mcap::MessageStream::new(b).unwrap() {
            m.unwrap();
            n += 1;
        }
        n
    }

    #[test]
    fn every_flush_leaves_a_complete_file_and_finish_an_indexed_one() {
        let d = std::env::temp_dir().join(format!("qube-sealed-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("log.mcap");
        let mut w = writer(&p);
        w.flush().unwrap();
        // Header and nothing else: already a valid, empty MCAP file.
        assert_eq!(strict_messages(&std::fs::read(&p).unwrap()), 0);
        let sid = w.add_schema("m", "jsonschema", b"{}").unwrap();
        let ch = w.add_channel(sid, "/m", "json", &BTreeMap::new()).unwrap();
        for k in 0..30u32 {
            w.write_to_known_channel(&super::super::test_header(ch, k), b"{}")
                .unwrap();
            if k % 10 == 9 {
                w.flush().unwrap();
                let b = std::fs::read(&p).unwrap();
                assert_eq!(strict_messages(&b), k as usize + 1, "after flush at {k}");
                // No summary yet: the footer says so.
                assert!(matches!(mcap::Summary::read(&b), Ok(None)));
            }
        }
        w.finish().unwrap();
        w.into_inner().into_inner().finish().unwrap();
        let b = std::fs::read(&p).unwrap();
        assert_eq!(strict_messages(&b), 30);
        let s = mcap::Summary::read(&b).unwrap().expect("a summary");
        assert_eq!(s.stats.unwrap().message_count, 30);
        assert_eq!(s.chunk_indexes.len(), 3);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_provisional_end_is_a_footer() {
        assert!(ends_with_footer(&provisional_end()));
        assert!(!ends_with_footer(&provisional_end()[..49]));
    }
}
