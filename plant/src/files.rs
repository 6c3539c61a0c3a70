//! The files qube reads and writes, at the edge: bounded reading, checked writing, TOML parsing
//! whose errors name the key, and output names that stay inside their directory.
//!
//! Why one place: every reader of the workspace (parameters, scenarios, campaigns, designs,
//! FHOCP problems and trajectories, device settings, shard results, QP artefacts, CSV and MCAP
//! logs) must refuse what it cannot use in one clear line instead of hanging on a FIFO,
//! reading `/dev/zero` until memory runs out, or saying "cannot read" for a failed write.
//!
//! - [`read_text`] / [`read_bytes`] / [`open_input`] open only regular files (a FIFO would
//!   block in `open`, a device never ends) and refuse a file larger than its kind's
//!   [`Limit`]; they read at most the limit even if the file grows meanwhile.
//! - [`write_file`] reports "cannot write" with the file's name.
//! - [`from_toml`] deserialises TOML and names the line, the column and the dotted key of the
//!   first problem (`line 9, column 11: key `device.safety.v_limit`: invalid type: ...`).
//! - [`output_stem`] accepts a name only if it is a plain file name, so `out/<name>.mcap`
//!   cannot leave `out/` (`../../x`, `/abs/x`).

use serde::de::DeserializeOwned;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

/// The largest file a reader accepts, by kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limit {
    /// What the file is, for the message (`"TOML file"`).
    pub what: &'static str,
    /// At most this many bytes.
    pub bytes: u64,
}

/// TOML settings files (parameters, scenarios, campaigns, designs, problems): the shipped
/// ones are a few kB.
pub const TOML_LIMIT: Limit = Limit {
    what: "TOML file",
    bytes: 4 << 20,
};

/// JSON files (trajectories, shard results, QP artefacts): a 5 s trajectory is ~0.5 MB, a
/// shard of 10 000 runs ~10 MB.
pub const JSON_LIMIT: Limit = Limit {
    what: "JSON file",
    bytes: 512 << 20,
};

/// CSV experiment exports: an hour at 500 Hz is ~100 MB.
pub const CSV_LIMIT: Limit = Limit {
    what: "CSV file",
    bytes: 1 << 30,
};

/// The largest single MCAP record (message, attachment, metadata, or a record inside a
/// chunk) a reader accepts: a log's messages are ~200 bytes, a QP artefact of the longest
/// allowed horizon a few MB. A bogus length beyond this is damage, not an allocation.
pub const MCAP_RECORD_LIMIT: usize = 64 << 20;

/// Opening or reading an input file failed.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The operating system refused (missing, permission, is a directory, ...).
    #[error("{}: cannot read: {source}", file.display())]
    Io {
        /// The file that could not be read.
        file: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A FIFO, socket or device: opening could block and reading could never end.
    #[error("{}: not a regular file ({kind}); qube reads its inputs from regular files only", file.display())]
    NotAFile {
        /// The file that is not a regular file.
        file: PathBuf,
        /// What it is instead ("a directory", "a FIFO", "a socket", ...).
        kind: &'static str,
    },
    /// Larger than its kind allows.
    #[error("{}: too large for a {what} ({size} bytes; at most {limit})", file.display())]
    TooLarge {
        /// The file that is too large.
        file: PathBuf,
        /// What kind of input it was read as (the limit depends on it).
        what: &'static str,
        /// Its size \[bytes\].
        size: u64,
        /// The largest size accepted for this kind \[bytes\].
        limit: u64,
    },
    /// A text file that is not UTF-8.
    #[error("{}: not UTF-8 text (invalid byte at offset {offset})", file.display())]
    NotUtf8 {
        /// The file that is not UTF-8.
        file: PathBuf,
        /// Byte offset of the first invalid UTF-8 sequence.
        offset: usize,
    },
}

impl ReadError {
    /// True when the operating system refused the read (as opposed to a file that is there
    /// but is not what it must be).
    pub fn is_io(&self) -> bool {
        matches!(self, ReadError::Io { .. })
    }
}

/// Writing an output file failed.
#[derive(Debug, thiserror::Error)]
#[error("{}: cannot write: {source}", file.display())]
pub struct WriteError {
    /// The file that could not be written.
    pub file: PathBuf,
    /// The operating system's error.
    #[source]
    pub source: std::io::Error,
}

fn kind_of(t: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else {
        "not a file"
    }
}

/// Open `path` for reading if it is a regular file (symbolic links followed); the size it
/// has now comes along. Checks the type before opening, so a FIFO never blocks.
pub fn open_input(path: &Path) -> Result<(File, u64), ReadError> {
    let io = |source| ReadError::Io {
        file: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(ReadError::NotAFile {
            file: path.to_path_buf(),
            kind: kind_of(meta.file_type()),
        });
    }
    let f = File::open(path).map_err(io)?;
    // The file may have been replaced between the two calls: check what was opened.
    let meta = f.metadata().map_err(io)?;
    if !meta.is_file() {
        return Err(ReadError::NotAFile {
            file: path.to_path_buf(),
            kind: kind_of(meta.file_type()),
        });
    }
    Ok((f, meta.len()))
}

/// The whole of a regular file of at most `limit` bytes.
pub fn read_bytes(path: &Path, limit: Limit) -> Result<Vec<u8>, ReadError> {
    let (f, size) = open_input(path)?;
    let too_large = |size| ReadError::TooLarge {
        file: path.to_path_buf(),
        what: limit.what,
        size,
        limit: limit.bytes,
    };
    if size > limit.bytes {
        return Err(too_large(size));
    }
    let mut buf = Vec::with_capacity(size as usize);
    // One byte more than the limit tells a file that grew past it.
    f.take(limit.bytes + 1)
        .read_to_end(&mut buf)
        .map_err(|source| ReadError::Io {
            file: path.to_path_buf(),
            source,
        })?;
    if buf.len() as u64 > limit.bytes {
        return Err(too_large(buf.len() as u64));
    }
    Ok(buf)
}

/// [`read_bytes`] as UTF-8 text.
pub fn read_text(path: &Path, limit: Limit) -> Result<String, ReadError> {
    let bytes = read_bytes(path, limit)?;
    String::from_utf8(bytes).map_err(|e| ReadError::NotUtf8 {
        file: path.to_path_buf(),
        offset: e.utf8_error().valid_up_to(),
    })
}

/// Write `bytes` to `path` (created or truncated).
pub fn write_file(path: &Path, bytes: impl AsRef<[u8]>) -> Result<(), WriteError> {
    std::fs::write(path, bytes).map_err(|source| WriteError {
        file: path.to_path_buf(),
        source,
    })
}

/// Errors of a settings file (TOML with documented ranges: parameters, design files, FHOCP
/// problems), written once for every crate that reads one: the file could not be read (or
/// written), its TOML does not parse, or a value is out of its range. Every message names
/// the file.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The file could not be written.
    #[error(transparent)]
    Write(#[from] WriteError),
    /// TOML syntax error, unknown key, missing key or wrong type (the message names the key).
    #[error("{file}: {message}")]
    Parse {
        /// The settings file.
        file: PathBuf,
        /// The TOML error (line, key, problem).
        message: String,
    },
    /// A value outside its documented range (the message names table, key, value, range).
    #[error("{file}: {source}")]
    Invalid {
        /// The settings file.
        file: PathBuf,
        /// Which key is out of its range, with value and range.
        #[source]
        source: Box<crate::limits::OutOfRange>,
    },
}

impl SettingsError {
    /// A parse error of `file`.
    pub fn parse(file: &Path, message: String) -> Self {
        Self::Parse {
            file: file.to_path_buf(),
            message,
        }
    }

    /// A value of `file` out of its range.
    pub fn invalid(file: &Path, source: crate::limits::OutOfRange) -> Self {
        Self::Invalid {
            file: file.to_path_buf(),
            source: Box::new(source),
        }
    }
}

/// A TOML document that does not deserialise: where and what.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", self.render())]
pub struct TomlError {
    /// 1-based line and column of the problem, when the parser knows them.
    pub line_col: Option<(usize, usize)>,
    /// The dotted key (`device.safety.v_limit`, `x0[2]`), when known.
    pub key: Option<String>,
    /// The parser's message (`invalid type: string "ten", expected f64`).
    pub message: String,
}

impl TomlError {
    fn render(&self) -> String {
        let mut s = String::new();
        if let Some((l, c)) = self.line_col {
            s += &format!("line {l}, column {c}: ");
        }
        if let Some(k) = &self.key {
            s += &format!("key `{k}`: ");
        }
        s += &self.message;
        s
    }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text.as_bytes()[..offset];
    let line = before.iter().filter(|&&b| b == b'\n').count() + 1;
    let start = before
        .iter()
        .rposition(|&b| b == b'\n')
        .map_or(0, |i| i + 1);
    let col = String::from_utf8_lossy(&before[start..]).chars().count() + 1;
    (line, col)
}

/// A parser's message on one line (the TOML parser's span several: "invalid string\nexpected
/// `\"`, `'`"): its non-empty lines trimmed and joined by "; ".
pub fn one_line(message: &str) -> String {
    message
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}

/// Deserialise TOML `text` as `T`; the error names the line, the column and the dotted key of
/// the first problem.
pub fn from_toml<T: DeserializeOwned>(text: &str) -> Result<T, TomlError> {
    let de = toml::Deserializer::new(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let key = (!path.is_empty() && path != ".").then_some(path);
        TomlError {
            line_col: inner.span().map(|s| line_col(text, s.start)),
            key,
            message: one_line(inner.message()),
        }
    })
}

/// A value a reader refuses, by its key: the one shape of a settings error
/// (`key `safety.vsat`: must be in (0, 15] V, got 16`). The key is dotted within the table
/// the reader was given; the caller that knows the table or the file adds them.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("key `{key}`: {problem}")]
pub struct KeyError {
    /// The key as the file spells it (`hil.board`, `q[2]`).
    pub key: String,
    /// What is wrong with its value (`must be >= 1, got 0`).
    pub problem: String,
}

impl KeyError {
    /// The refusal of `key`'s value.
    pub fn new(key: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            problem: problem.into(),
        }
    }
}

/// Why a name cannot name an output file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{name}` is not a plain file name ({why}): an output named after it would leave its directory; use letters, digits, `-`, `_` and `.`")]
pub struct NameError {
    /// The rejected name, as given.
    pub name: String,
    /// Why it is rejected (empty, a path separator, `..`, a control character, ...).
    pub why: &'static str,
}

/// `name` as the stem of an output file (`out/<name>.mcap`): a single normal path component,
/// no separators, no `..`, not absolute, not empty, no control characters, at most 200 bytes.
pub fn output_stem(name: &str) -> Result<&str, NameError> {
    let bad = |why| NameError {
        name: name.chars().take(80).collect(),
        why,
    };
    if name.is_empty() || name.trim().is_empty() {
        return Err(bad("empty"));
    }
    if name.len() > 200 {
        return Err(bad("longer than 200 bytes"));
    }
    if name.contains('/') || name.contains('\\') {
        return Err(bad("it contains a path separator"));
    }
    if name == "." || name == ".." {
        return Err(bad("it refers to a parent or the current directory"));
    }
    if name.chars().any(|c| c.is_control()) {
        return Err(bad("it contains a control character"));
    }
    Ok(name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("qube-files-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn refuses_what_is_not_a_regular_file_without_blocking() {
        let d = tmp("kinds");
        let e = read_text(&d, TOML_LIMIT).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
        let e = read_text(Path::new("/dev/zero"), TOML_LIMIT).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
        let fifo = d.join("fifo");
        let _ = std::fs::remove_file(&fifo);
        let ok = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            // No writer: opening would block forever.
            let e = read_text(&fifo, TOML_LIMIT).unwrap_err();
            assert!(e.to_string().contains("a FIFO"), "{e}");
        }
        let e = read_text(&d.join("missing"), TOML_LIMIT).unwrap_err();
        assert!(e.is_io() && e.to_string().contains("cannot read"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn refuses_files_over_the_limit_and_non_utf8() {
        let d = tmp("limit");
        let p = d.join("big.toml");
        std::fs::write(&p, vec![b'#'; 2000]).unwrap();
        let small = Limit {
            what: "test file",
            bytes: 1000,
        };
        let e = read_bytes(&p, small).unwrap_err();
        assert!(
            e.to_string()
                .contains("too large for a test file (2000 bytes; at most 1000)"),
            "{e}"
        );
        assert_eq!(read_bytes(&p, TOML_LIMIT).unwrap().len(), 2000);
        std::fs::write(&p, b"a = 1\n\xff\xfe").unwrap();
        let e = read_text(&p, TOML_LIMIT).unwrap_err();
        assert!(
            e.to_string()
                .contains("not UTF-8 text (invalid byte at offset 6)"),
            "{e}"
        );
        let e = write_file(&d.join("no/such/dir/x"), b"x").unwrap_err();
        assert!(e.to_string().contains("cannot write"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Safety {
        v_limit: f64,
        #[serde(default)]
        x0: [f64; 2],
    }

    #[derive(Debug, Deserialize)]
    #[allow(dead_code)]
    struct Doc {
        name: String,
        device: Device,
    }

    #[derive(Debug, Deserialize)]
    #[allow(dead_code)]
    struct Device {
        safety: Safety,
    }

    #[test]
    fn toml_errors_name_line_and_key() {
        let e = from_toml::<Doc>("name = \"a\"\n[device.safety]\nv_limit = \"ten\"\n").unwrap_err();
        assert_eq!(e.line_col.map(|l| l.0), Some(3));
        assert_eq!(e.key.as_deref(), Some("device.safety.v_limit"));
        assert!(
            e.to_string()
                .starts_with("line 3, column 11: key `device.safety.v_limit`: invalid type"),
            "{e}"
        );
        let e =
            from_toml::<Doc>("name = \"a\"\n[device.safety]\nv_limit = 1.0\nx0 = [1.0, \"b\"]\n")
                .unwrap_err();
        assert_eq!(e.key.as_deref(), Some("device.safety.x0[1]"), "{e}");
        let e = from_toml::<Doc>("name = \"a\"\n[device.safety]\nv_limit = 1.0\nbogus = 2\n")
            .unwrap_err();
        assert!(e.to_string().contains("unknown field `bogus`"), "{e}");
        assert_eq!(e.key.as_deref(), Some("device.safety.bogus"), "{e}");
        let e = from_toml::<Doc>("name = [\n").unwrap_err();
        assert!(e.line_col.is_some(), "{e}");
    }

    #[test]
    fn output_names_stay_inside_their_directory() {
        for good in ["swingup", "run_3.v2", "a b", "ünï", "..x"] {
            assert_eq!(output_stem(good), Ok(good));
        }
        for bad in [
            "../../x", "/abs/x", "a/b", "..", ".", "", " ", "a\\b", "x\0y",
        ] {
            let e = output_stem(bad).unwrap_err();
            assert!(
                e.to_string().contains("not a plain file name"),
                "{bad}: {e}"
            );
        }
    }
}
