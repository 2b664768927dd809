//! MCAP recording with size/time rotation and a bounded disk budget, on the
//! `mcap` crate (the format is not written by hand here).
//!
//! - Without rotation the recording is exactly the configured path; when it
//!   would outgrow the budget the file is closed and recording stops.
//! - With rotation (`mcap_rotate_mb` and/or `mcap_rotate_s`) segments are
//!   `STEM-000001.EXT`, `STEM-000002.EXT`, … beside the path, numbered on
//!   from the highest already there; the oldest segments are deleted while
//!   all of them together exceed the budget.
//! - A write error (full disk, I/O error) is counted and logged, never
//!   retried in a loop: the file is abandoned; with rotation a new segment is
//!   tried after [`RETRY_AFTER`]. Only the housekeeping thread ever waits on
//!   the disk; the real-time loop sees at most a full telemetry ring (counted).

use super::schema::Topic;
use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions, Writer};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Pause before a new segment is tried after a write error.
pub const RETRY_AFTER: Duration = Duration::from_secs(5);
/// How often the file size is looked at for rotation and the budget.
const CHECK_EVERY: Duration = Duration::from_millis(500);

/// Where and how to record.
#[derive(Debug, Clone, PartialEq)]
pub struct McapOptions {
    /// The recording (or the name the segments are derived from).
    pub path: PathBuf,
    /// Start a new segment at this size [bytes]; 0 = never.
    pub rotate_bytes: u64,
    /// Start a new segment after this long; zero = never.
    pub rotate_after: Duration,
    /// All segments together stay below this [bytes].
    pub budget_bytes: u64,
    /// LZ4-compress the chunks.
    pub compress: bool,
}

impl McapOptions {
    fn rotating(&self) -> bool {
        self.rotate_bytes > 0 || !self.rotate_after.is_zero()
    }
}

/// Why a recording could not be started.
#[derive(Debug, thiserror::Error)]
#[error("MCAP recording {path}: {message}")]
pub struct McapError {
    /// The file.
    pub path: PathBuf,
    /// What failed.
    pub message: String,
}

/// Counters of a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct McapStats {
    /// Messages written.
    pub messages: u64,
    /// Messages not written (no open file after an error or at the budget).
    pub dropped: u64,
    /// Write errors (each abandons the current file).
    pub write_errors: u64,
    /// Files opened.
    pub files: u64,
    /// Old segments deleted to keep within the budget.
    pub deleted: u64,
    /// Whether recording stopped at the budget (single-file mode).
    pub budget_reached: bool,
}

enum Opening {
    Create(String),
    Write(String),
}

struct Open {
    writer: Writer<BufWriter<File>>,
    path: PathBuf,
    channels: BTreeMap<Topic, u16>,
    seq: u32,
    since: Instant,
}

/// An MCAP recorder: one open file (or none after an error).
pub struct McapRecorder {
    opts: McapOptions,
    topics: Vec<Topic>,
    open: Option<Open>,
    next_index: u64,
    retry_at: Option<Instant>,
    last_check: Instant,
    stats: McapStats,
}

/// Segment file name `STEM-NNNNNN.EXT` of `path`.
pub fn segment_path(path: &Path, index: u64) -> PathBuf {
    let (stem, ext) = stem_ext(path);
    path.with_file_name(format!("{stem}-{index:06}.{ext}"))
}

/// The stem and extension segment names are built from (defaults
/// `telemetry`, `mcap`).
fn stem_ext(path: &Path) -> (std::borrow::Cow<'_, str>, std::borrow::Cow<'_, str>) {
    let stem = path
        .file_stem()
        .map_or("telemetry".into(), |s| s.to_string_lossy());
    let ext = path
        .extension()
        .map_or("mcap".into(), |s| s.to_string_lossy());
    (stem, ext)
}

/// Existing segments of `path`: `(index, file, size)`, oldest first.
pub fn segments(path: &Path) -> Vec<(u64, PathBuf, u64)> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let (stem, ext) = stem_ext(path);
    let (pre, post) = (format!("{stem}-"), format!(".{ext}"));
    let mut out: Vec<_> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let mid = name.strip_prefix(&pre)?.strip_suffix(&post)?;
            if mid.len() != 6 {
                return None;
            }
            let idx = mid.parse::<u64>().ok()?;
            Some((idx, e.path(), e.metadata().ok()?.len()))
        })
        .collect();
    out.sort();
    out
}

impl McapRecorder {
    /// Opens the first file; `topics` are the channels every file carries.
    pub fn create(opts: McapOptions, topics: &[Topic]) -> Result<Self, McapError> {
        let next_index = if opts.rotating() {
            segments(&opts.path).last().map_or(1, |s| s.0 + 1)
        } else {
            0
        };
        let mut r = McapRecorder {
            opts,
            topics: topics.to_vec(),
            open: None,
            next_index,
            retry_at: None,
            last_check: Instant::now(),
            stats: McapStats::default(),
        };
        r.enforce_budget();
        match r.open_next() {
            Ok(first) => r.open = Some(first),
            // A path that cannot be created is a configuration error...
            Err(Opening::Create(message)) => {
                return Err(McapError {
                    path: r.opts.path.clone(),
                    message,
                })
            }
            // ...a disk that takes no data is a counted runtime condition.
            Err(Opening::Write(e)) => r.fail(&e),
        }
        Ok(r)
    }

    /// The file being written, if any.
    pub fn current(&self) -> Option<&Path> {
        self.open.as_ref().map(|o| o.path.as_path())
    }

    /// Counters.
    pub fn stats(&self) -> McapStats {
        self.stats
    }

    fn open_next(&mut self) -> Result<Open, Opening> {
        let path = if self.opts.rotating() {
            let p = segment_path(&self.opts.path, self.next_index);
            self.next_index += 1;
            p
        } else {
            self.opts.path.clone()
        };
        let f = File::create(&path)
            .map_err(|e| Opening::Create(format!("cannot create {}: {e}", path.display())))?;
        let werr = |e: mcap::McapError| Opening::Write(format!("{}: {e}", path.display()));
        let compression = self.opts.compress.then_some(Compression::Lz4);
        let mut writer = WriteOptions::new()
            .compression(compression)
            .profile("")
            .library(concat!("proxgrip ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 16, f))
            .map_err(werr)?;
        let mut channels = BTreeMap::new();
        for &t in &self.topics {
            let schema = writer
                .add_schema(t.schema_name(), "jsonschema", t.schema().as_bytes())
                .map_err(werr)?;
            let id = writer
                .add_channel(schema, t.topic(), "json", &BTreeMap::new())
                .map_err(werr)?;
            channels.insert(t, id);
        }
        self.stats.files += 1;
        tracing::info!(file = %path.display(), "MCAP recording");
        Ok(Open {
            writer,
            path,
            channels,
            seq: 0,
            since: Instant::now(),
        })
    }

    /// Writes one message (log time = publish time, ns since the epoch).
    pub fn write(&mut self, topic: Topic, log_time: u64, data: &[u8]) {
        let Some(o) = &mut self.open else {
            self.stats.dropped += 1;
            return;
        };
        let Some(&channel_id) = o.channels.get(&topic) else {
            return;
        };
        o.seq = o.seq.wrapping_add(1);
        let h = MessageHeader {
            channel_id,
            sequence: o.seq,
            log_time,
            publish_time: log_time,
        };
        match o.writer.write_to_known_channel(&h, data) {
            Ok(()) => self.stats.messages += 1,
            Err(e) => self.fail(&e.to_string()),
        }
    }

    fn fail(&mut self, what: &str) {
        self.stats.write_errors += 1;
        self.stats.dropped += 1;
        let path = self.open.take().map(|o| {
            // The writer's Drop tries to finish the file; that may fail too.
            let p = o.path.clone();
            drop(o);
            p
        });
        let retry = self.opts.rotating();
        tracing::error!(
            file = %path.unwrap_or_default().display(),
            error = what,
            errors = self.stats.write_errors,
            retry_s = if retry { RETRY_AFTER.as_secs() } else { 0 },
            "MCAP write failed: file abandoned{}",
            if retry { ", a new segment will be tried" } else { ", recording stopped" }
        );
        self.retry_at = retry.then(|| Instant::now() + RETRY_AFTER);
    }

    /// Rotation, budget and retry; call every housekeeping round.
    pub fn maintain(&mut self) {
        let now = Instant::now();
        if self.open.is_none() {
            if self.retry_at.is_some_and(|t| now >= t) {
                self.retry_at = None;
                self.enforce_budget();
                match self.open_next() {
                    Ok(o) => self.open = Some(o),
                    Err(Opening::Create(e) | Opening::Write(e)) => self.fail(&e),
                }
            }
            return;
        }
        if now.duration_since(self.last_check) < CHECK_EVERY {
            return;
        }
        self.last_check = now;
        let Some(o) = &self.open else { return };
        let size = std::fs::metadata(&o.path).map_or(0, |m| m.len());
        if !self.opts.rotating() {
            if size >= self.opts.budget_bytes {
                self.stats.budget_reached = true;
                tracing::warn!(file = %o.path.display(), bytes = size, "MCAP budget reached: recording stopped");
                self.close();
            }
            return;
        }
        let by_size = self.opts.rotate_bytes > 0 && size >= self.opts.rotate_bytes;
        let by_time =
            !self.opts.rotate_after.is_zero() && o.since.elapsed() >= self.opts.rotate_after;
        if by_size || by_time {
            self.close();
            self.enforce_budget();
            match self.open_next() {
                Ok(o) => self.open = Some(o),
                Err(Opening::Create(e) | Opening::Write(e)) => self.fail(&e),
            }
        } else {
            self.enforce_budget();
        }
    }

    /// Deletes the oldest segments (never the open one) while all exceed the budget.
    fn enforce_budget(&mut self) {
        if !self.opts.rotating() {
            return;
        }
        let segs = segments(&self.opts.path);
        let mut total: u64 = segs.iter().map(|s| s.2).sum();
        for (_, p, size) in &segs {
            if total <= self.opts.budget_bytes {
                break;
            }
            if self.current() == Some(p.as_path()) {
                continue;
            }
            match std::fs::remove_file(p) {
                Ok(()) => {
                    total -= size;
                    self.stats.deleted += 1;
                    tracing::info!(file = %p.display(), "MCAP budget: oldest segment deleted");
                }
                Err(e) => {
                    tracing::warn!(file = %p.display(), error = %e, "MCAP budget: cannot delete")
                }
            }
        }
    }

    fn close(&mut self) {
        if let Some(mut o) = self.open.take() {
            let r = o.writer.finish();
            if let Err(e) = r {
                self.stats.write_errors += 1;
                tracing::error!(file = %o.path.display(), error = %e, "MCAP: cannot finish file");
            }
        }
    }

    /// Finishes the open file (summary and footer) and returns the counters.
    pub fn finish(mut self) -> McapStats {
        self.close();
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(dir: &Path) -> McapOptions {
        McapOptions {
            path: dir.join("t.mcap"),
            rotate_bytes: 0,
            rotate_after: Duration::ZERO,
            budget_bytes: 1 << 30,
            compress: true,
        }
    }

    #[test]
    fn segments_are_numbered_on_and_old_ones_deleted_at_the_budget() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(segment_path(&dir.path().join("t.mcap"), 7), vec![0u8; 4000]).unwrap();
        let mut o = opts(dir.path());
        o.rotate_bytes = 1;
        o.budget_bytes = 3000;
        let mut r = McapRecorder::create(o, &[Topic::Fingers]).unwrap();
        assert_eq!(
            r.current().unwrap(),
            segment_path(&dir.path().join("t.mcap"), 8)
        );
        // The 4000-byte segment 7 alone exceeds the budget: deleted at start.
        assert!(!segment_path(&dir.path().join("t.mcap"), 7).exists());
        r.write(Topic::Fingers, 1, br#"{"x":[0,0]}"#);
        r.last_check -= CHECK_EVERY;
        r.maintain();
        assert_eq!(
            r.current().unwrap(),
            segment_path(&dir.path().join("t.mcap"), 9)
        );
        let s = r.finish();
        assert_eq!(
            (s.files, s.deleted, s.messages, s.write_errors),
            (2, 1, 1, 0)
        );
    }

    #[test]
    fn a_full_disk_is_counted_not_fatal() {
        // /dev/full: every write fails with ENOSPC.
        let mut o = opts(Path::new("/dev"));
        o.path = PathBuf::from("/dev/full");
        o.compress = false;
        // Creating the file works; its first flush fails: counted, not fatal.
        let mut r = McapRecorder::create(o, &[Topic::Fingers]).expect("/dev/full opens");
        let payload = vec![b' '; 1 << 17];
        for i in 0..50 {
            r.write(Topic::Fingers, i, &payload);
        }
        let s = r.finish();
        assert!(s.write_errors >= 1, "{s:?}");
        assert!(s.dropped >= 1 && s.messages < 50, "{s:?}");
    }
}
