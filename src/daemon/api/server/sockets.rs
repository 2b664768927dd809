//! The socket files: their directory, the atomic bind, stale removal, and
//! removal at shutdown only of the file this server created.

use std::fs;
use std::io;
use std::os::unix::fs::{DirBuilderExt, FileTypeExt, MetadataExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};

use tracing::{info, warn};

use super::limits::ApiError;

/// A socket file this server created: removed at shutdown only if the
/// path still holds that file.
pub(super) struct Bound {
    pub(super) path: PathBuf,
    /// (device, inode).
    ident: (u64, u64),
}

impl Bound {
    pub(super) fn remove(&self) {
        let ours = fs::symlink_metadata(&self.path)
            .map(|m| (m.dev(), m.ino()) == self.ident)
            .unwrap_or(false);
        if ours {
            if let Err(e) = fs::remove_file(&self.path) {
                warn!(socket = %self.path.display(), error = %e, "cannot remove API socket");
            }
        }
    }
}

/// Creates the directory of `path` if missing, mode 0750 (owner rwx, group
/// may traverse to reach the socket, others nothing).
pub(super) fn create_parent(path: &Path) -> Result<PathBuf, ApiError> {
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(d) => d.to_path_buf(),
        None => PathBuf::from("."),
    };
    if !dir.exists() {
        fs::DirBuilder::new()
            .recursive(true)
            .mode(0o750)
            .create(&dir)
            .map_err(|source| ApiError::CreateDir {
                path: dir.clone(),
                source,
            })?;
    }
    Ok(dir)
}

/// Binds a listening socket at `path` that has mode `mode` (and group
/// `gid`) from the instant it appears there.
///
/// `bind(2)` creates the socket file with the process umask, so a chmod
/// after it leaves a window with a wider mode; umask is process-wide and
/// other threads (the loop, telemetry) already run, so it is not changed.
/// Instead the socket is bound inside a fresh private directory (0700,
/// reachable by nobody else) next to `path`, given its mode and group
/// there, then hard-linked to `path` (link fails if anything appeared at
/// `path` meanwhile, so nothing is ever replaced) and the private name
/// removed. The listener stays bound to the inode, whichever name it has.
pub(super) fn bind_atomic(
    path: &Path,
    mode: u32,
    gid: Option<u32>,
) -> Result<(UnixListener, Bound), ApiError> {
    let dir = create_parent(path)?;
    remove_stale(path)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let bind_err = |source| ApiError::Bind {
        path: path.to_path_buf(),
        source,
    };
    let mut private = None;
    for n in 0..100u32 {
        let d = dir.join(format!(".{name}.{}.{n}.tmp", std::process::id()));
        match fs::DirBuilder::new().mode(0o700).create(&d) {
            Ok(()) => {
                private = Some(d);
                break;
            }
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(bind_err(e)),
        }
    }
    let private = private.ok_or_else(|| bind_err(io::ErrorKind::AlreadyExists.into()))?;
    let tmp = private.join("s");
    let made = (|| {
        let l = UnixListener::bind(&tmp).map_err(bind_err)?;
        if let Some(g) = gid {
            std::os::unix::fs::chown(&tmp, None, Some(g)).map_err(|source| ApiError::SetGroup {
                path: path.to_path_buf(),
                gid: g,
                source,
            })?;
        }
        fs::set_permissions(&tmp, fs::Permissions::from_mode(mode)).map_err(|source| {
            ApiError::SetMode {
                path: path.to_path_buf(),
                mode,
                source,
            }
        })?;
        fs::hard_link(&tmp, path).map_err(bind_err)?;
        let m = fs::symlink_metadata(path).map_err(bind_err)?;
        Ok((
            l,
            Bound {
                path: path.to_path_buf(),
                ident: (m.dev(), m.ino()),
            },
        ))
    })();
    let _ = fs::remove_file(&tmp);
    let _ = fs::remove_dir(&private);
    made
}

/// Removes a socket at `path` that nobody listens on; refuses anything else.
pub(super) fn remove_stale(path: &Path) -> Result<(), ApiError> {
    let meta = match fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(ApiError::Stale {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    if !meta.file_type().is_socket() {
        return Err(ApiError::NotASocket {
            path: path.to_path_buf(),
        });
    }
    if UnixStream::connect(path).is_ok() {
        return Err(ApiError::InUse {
            path: path.to_path_buf(),
        });
    }
    fs::remove_file(path).map_err(|source| ApiError::Stale {
        path: path.to_path_buf(),
        source,
    })?;
    info!(socket = %path.display(), "removed stale API socket");
    Ok(())
}
