//! Append-only JSONL files (the audit log, the record log) that hold whole lines only.
//!
//! A write that fails part-way (a full disk) leaves a fragment, and a crash or a power cut can
//! leave one at the end of the file. Two rules keep every line whole:
//! - [`JsonlFile::append`] writes whole lines or nothing: when a write fails, the file is cut
//!   back to its length before it, so a retry never lands on a fragment;
//! - [`JsonlFile::open`] repairs a file whose last line has no newline (written before a crash):
//!   it ends the fragment with a newline, so the next record starts on a line of its own, and
//!   returns the fragment ([`Torn`]) for the caller to report.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

/// The unterminated last line a log had when it was opened.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Torn {
    /// Its bytes (lossy UTF-8).
    pub fragment: String,
}

/// An append-only JSONL file.
#[derive(Debug)]
pub struct JsonlFile {
    file: File,
}

/// At most this much of a torn tail is read back (a record line is a few hundred bytes).
const MAX_FRAGMENT: u64 = 1 << 20;

impl JsonlFile {
    /// Opens `path` for appending (created when missing). A file that does not end in a
    /// newline gets one, and its unterminated last line comes back as [`Torn`].
    ///
    /// # Errors
    /// The file cannot be opened, read or written.
    pub fn open(path: &Path) -> std::io::Result<(Self, Option<Torn>)> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .read(true)
            .append(true)
            .open(path)?;
        let mut log = Self { file };
        let torn = log.repair_tail()?;
        Ok((log, torn))
    }

    fn repair_tail(&mut self) -> std::io::Result<Option<Torn>> {
        let len = self.file.metadata()?.len();
        if len == 0 {
            return Ok(None);
        }
        let start = len.saturating_sub(MAX_FRAGMENT);
        self.file.seek(SeekFrom::Start(start))?;
        let mut tail = Vec::with_capacity((len - start) as usize);
        (&mut self.file).take(len - start).read_to_end(&mut tail)?;
        if tail.last() == Some(&b'\n') {
            return Ok(None);
        }
        let from = tail.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        let fragment = String::from_utf8_lossy(&tail[from..]).into_owned();
        self.append(b"\n", true)?;
        Ok(Some(Torn { fragment }))
    }

    /// Appends `lines` (whole lines, each ending in `\n`), and with `sync` waits until they are
    /// on disk (`fdatasync`). On failure the file is cut back to its length before the call, so
    /// it holds no part of them.
    ///
    /// # Errors
    /// The write or the sync failed (a full disk, an I/O error); nothing of `lines` is kept.
    pub fn append(&mut self, lines: &[u8], sync: bool) -> std::io::Result<()> {
        debug_assert!(lines.is_empty() || lines.ends_with(b"\n"));
        // The length now, not a remembered one: another writer (a rotation) may have changed it.
        let before = self.file.metadata()?.len();
        let written = self
            .file
            .write_all(lines)
            .and_then(|()| if sync { self.file.sync_data() } else { Ok(()) });
        if written.is_err() {
            // Cutting back can fail too (the disk is gone); the next open repairs the tail.
            let _ = self.file.set_len(before);
        }
        written
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `name` in a fresh folder, removed with the returned guard.
    fn temp(name: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(name);
        (dir, p)
    }

    #[test]
    fn a_torn_tail_is_ended_and_reported_and_the_next_line_stands_alone() {
        let (_dir, p) = temp("torn.jsonl");
        std::fs::write(&p, b"{\"a\":1}\n{\"event\":\"iss").unwrap();
        let (mut log, torn) = JsonlFile::open(&p).unwrap();
        assert_eq!(
            torn,
            Some(Torn {
                fragment: "{\"event\":\"iss".into()
            })
        );
        log.append(b"{\"b\":2}\n", false).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text, "{\"a\":1}\n{\"event\":\"iss\n{\"b\":2}\n");
        // Whole again: a second open finds nothing to repair.
        let (_, torn) = JsonlFile::open(&p).unwrap();
        assert_eq!(torn, None);
    }

    #[test]
    fn a_file_of_one_fragment_and_an_empty_file() {
        let (_dir, p) = temp("fragment.jsonl");
        std::fs::write(&p, b"{\"x\"").unwrap();
        let (_, torn) = JsonlFile::open(&p).unwrap();
        assert_eq!(torn.unwrap().fragment, "{\"x\"");
        assert_eq!(std::fs::read(&p).unwrap(), b"{\"x\"\n");
        std::fs::write(&p, b"").unwrap();
        let (_, torn) = JsonlFile::open(&p).unwrap();
        assert_eq!(torn, None);
    }

    #[test]
    fn a_failed_append_leaves_nothing_of_itself() {
        // /dev/full takes no byte: every write fails with ENOSPC.
        let Ok(file) = std::fs::OpenOptions::new().append(true).open("/dev/full") else {
            return;
        };
        let mut log = JsonlFile { file };
        let err = log.append(b"{\"a\":1}\n", true).unwrap_err();
        assert_eq!(err.raw_os_error(), Some(28), "{err}");
    }
}
