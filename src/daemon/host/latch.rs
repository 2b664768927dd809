//! The e-stop latch file: an e-stop survives a restart. The API thread
//! writes it before answering an e-stop; housekeeping's `LatchKeeper`
//! keeps it in step with what the loop's records show.

use super::estop::EStopLine;
use crate::daemon::api::LatchStatus;
use std::fs::File;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Why the e-stop latch file could not be written or prepared.
#[derive(Debug, thiserror::Error)]
pub enum LatchError {
    /// Its directory is missing and could not be created.
    #[error("cannot create the directory {dir} of the e-stop latch file {path}: {source}")]
    CreateDir {
        /// The latch file.
        path: PathBuf,
        /// Its directory.
        dir: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The file could not be written and synced.
    #[error("cannot write the e-stop latch file {path}: {source}")]
    Write {
        /// The latch file.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// At start, a probe file beside it could not be written and synced
    /// (read-only or full file system).
    #[error("cannot write a file beside the e-stop latch file {path} ({probe}): {source}")]
    Probe {
        /// The latch file.
        path: PathBuf,
        /// The probe written (removed again).
        probe: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
}

/// The persisted e-stop latch. Created by the API thread before it answers
/// an e-stop (so an `ok` is persisted even if the loop hangs or the process
/// dies right after), and kept in step with the loop by housekeeping: created
/// when a record shows an e-stop (SIGUSR1, or a post whose write failed) or a
/// post is pending; removed only when the loop shows none and no post is
/// pending. A failed write is retried every second, logged once per second,
/// counted and kept for `status` ([`LatchStatus`]).
#[derive(Debug)]
pub struct LatchFile {
    path: PathBuf,
    /// Held across "is it there / write it" and "may it go / remove it", so
    /// the API's write and housekeeping's removal never interleave.
    io: Mutex<()>,
    last_error_log: Mutex<Option<Instant>>,
    write_failures: AtomicU64,
    last_error: Mutex<Option<String>>,
}

impl LatchFile {
    pub(super) fn new(path: PathBuf) -> Self {
        Self {
            path,
            io: Mutex::new(()),
            last_error_log: Mutex::new(None),
            write_failures: AtomicU64::new(0),
            last_error: Mutex::new(None),
        }
    }

    /// The file's path.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Whether the file exists now.
    pub fn present(&self) -> bool {
        self.path.exists()
    }

    /// At start: creates the directory if missing (0750, like the API
    /// socket's) and proves it takes a synced file (a probe beside the latch
    /// file, written and removed), so a read-only, full or impossible
    /// location is found before an e-stop depends on it.
    pub(super) fn prepare(&self) -> Result<(), LatchError> {
        let dir = match self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            Some(d) => d.to_path_buf(),
            None => PathBuf::from("."),
        };
        if !dir.is_dir() {
            use std::os::unix::fs::DirBuilderExt;
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o750)
                .create(&dir)
                .map_err(|source| LatchError::CreateDir {
                    path: self.path.clone(),
                    dir: dir.clone(),
                    source,
                })?;
        }
        let name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let probe = dir.join(format!(".{name}.probe.{}", std::process::id()));
        let written = write_latch(&probe, "start-up probe");
        let _ = std::fs::remove_file(&probe);
        written.map_err(|source| LatchError::Probe {
            path: self.path.clone(),
            probe,
            source,
        })
    }

    /// Creates the file (fsync'ed, with its directory) unless it exists.
    pub(super) fn ensure(&self, why: &str) -> Result<(), LatchError> {
        let _io = self.io.lock().unwrap_or_else(|p| p.into_inner());
        if self.present() {
            return Ok(());
        }
        match write_latch(&self.path, why) {
            Ok(()) => {
                tracing::info!(file = %self.path.display(), why, "e-stop latch file written");
                Ok(())
            }
            Err(source) => {
                let e = LatchError::Write {
                    path: self.path.clone(),
                    source,
                };
                self.write_failures.fetch_add(1, Ordering::Relaxed);
                self.note_error(&e, "a restart would not remember this e-stop (retrying)");
                Err(e)
            }
        }
    }

    /// Removes the file if it exists and `still` holds (checked under the
    /// lock [`Self::ensure`] takes).
    fn remove_if(&self, still: impl FnOnce() -> bool) {
        let _io = self.io.lock().unwrap_or_else(|p| p.into_inner());
        if !self.present() || !still() {
            return;
        }
        match std::fs::remove_file(&self.path) {
            Ok(()) => {
                tracing::info!(file = %self.path.display(), "e-stop latch file removed (cleared)")
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => self.note_error(
                &format!(
                    "cannot remove the e-stop latch file {}: {source}",
                    self.path.display()
                ),
                "a restart would start latched",
            ),
        }
    }

    /// What `status` shows.
    pub(super) fn status(&self) -> LatchStatus {
        LatchStatus {
            file: self.path.clone(),
            present: self.present(),
            write_failures: self.write_failures.load(Ordering::Relaxed),
            last_error: self
                .last_error
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        }
    }

    /// Keeps the error for `status`; logs it at most once a second.
    fn note_error(&self, e: &dyn std::fmt::Display, consequence: &'static str) {
        let text = e.to_string();
        let mut last = self
            .last_error_log
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            *last = Some(Instant::now());
            tracing::error!(file = %self.path.display(), error = %text, "{consequence}");
        }
        *self.last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(text);
    }
}

fn write_latch(path: &std::path::Path, why: &str) -> std::io::Result<()> {
    let mut f = File::create(path)?;
    writeln!(f, "e-stop latched ({why}); `proxgripctl clear` ends it")?;
    f.sync_all()?;
    // The directory entry too, so the file survives a power cut right after.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// Housekeeping's half of the latch file: kept in step with the e-stop the
/// loop's records show and the posts still pending on the line.
pub(super) struct LatchKeeper {
    file: Arc<LatchFile>,
    line: Arc<EStopLine>,
    /// Whether the newest record drained so far shows an e-stop (`None`
    /// before the first record).
    latched: Option<bool>,
    /// The last write attempt (retried once a second while it fails).
    last_try: Option<Instant>,
}

impl LatchKeeper {
    pub(super) fn new(file: Arc<LatchFile>, line: Arc<EStopLine>) -> Self {
        Self {
            file,
            line,
            latched: None,
            last_try: None,
        }
    }

    /// Runs `drain` (the telemetry drain: the newest record's e-stop bit,
    /// `None` without records), then creates or removes the file.
    ///
    /// The line is marked before the drain: an e-stop the loop takes after
    /// the drain (its record not drained) changes the mark, so it keeps the
    /// file until a later drain shows it. The removal re-checks under the
    /// file's lock, which the API's write takes too: a post after that check
    /// writes the file again after the removal.
    pub(super) fn sync(&mut self, drain: impl FnOnce() -> Option<bool>) {
        let mark = self.line.mark();
        if let Some(l) = drain() {
            self.latched = Some(l);
        }
        let Some(loop_latched) = self.latched else {
            return;
        };
        let pending = self.line.pending();
        if loop_latched || !self.line.quiet_since(mark) {
            if !self.file.present()
                && self
                    .last_try
                    .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
            {
                self.last_try = Some(Instant::now());
                let why = if pending {
                    "requested"
                } else {
                    "latched by the loop"
                };
                // Failures are counted and logged inside.
                let _ = self.file.ensure(why);
            }
        } else {
            let line = &self.line;
            self.file.remove_if(|| line.quiet_since(mark));
        }
    }
}
