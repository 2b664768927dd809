//! Who is at the other end of a connection (SO_PEERCRED, SO_PEERGROUPS) and
//! whether `[api]` lets them in.
//!
//! The socket's file mode is the first gate (only owner and group can
//! connect); this check is the second, per connection, and the one that
//! names the user in the log. Names are resolved once at bind, so a user
//! added later needs a daemon restart (as for the group of a running process).

use std::ffi::{CStr, CString};
use std::io;
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;

/// Credentials of the peer process, as the kernel recorded them at `connect`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Peer {
    /// Effective uid.
    pub uid: u32,
    /// Effective (primary) gid.
    pub gid: u32,
    /// Process id (0 if the peer is in another pid namespace).
    pub pid: i32,
    /// Supplementary groups (empty if the kernel cannot report them).
    pub groups: Vec<u32>,
}

impl Peer {
    /// Reads the credentials of `s`'s peer.
    pub fn of(s: &UnixStream) -> io::Result<Peer> {
        let fd = s.as_raw_fd();
        let mut cred = libc::ucred {
            pid: 0,
            uid: 0,
            gid: 0,
        };
        let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
        // SAFETY: `fd` is a live socket owned by `s`; `cred` and `len` are
        // valid for writes of the size passed.
        let r = unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                libc::SO_PEERCRED,
                (&mut cred as *mut libc::ucred).cast(),
                &mut len,
            )
        };
        if r != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(Peer {
            uid: cred.uid,
            gid: cred.gid,
            pid: cred.pid,
            groups: peer_groups(fd).unwrap_or_default(),
        })
    }
}

/// SO_PEERGROUPS (Linux ≥ 4.13): the supplementary groups of the peer.
fn peer_groups(fd: i32) -> io::Result<Vec<u32>> {
    let mut groups: Vec<libc::gid_t> = vec![0; 32];
    loop {
        let mut len = (groups.len() * std::mem::size_of::<libc::gid_t>()) as libc::socklen_t;
        // SAFETY: `groups` is valid for writes of `len` bytes; `fd` is a live socket.
        let r = unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                libc::SO_PEERGROUPS,
                groups.as_mut_ptr().cast(),
                &mut len,
            )
        };
        let n = len as usize / std::mem::size_of::<libc::gid_t>();
        if r == 0 {
            groups.truncate(n);
            return Ok(groups);
        }
        let e = io::Error::last_os_error();
        // ERANGE: `len` now holds the size needed (bounded by NGROUPS_MAX).
        if e.raw_os_error() == Some(libc::ERANGE) && n > groups.len() && n <= 65_536 {
            groups.resize(n, 0);
            continue;
        }
        return Err(e);
    }
}

/// Who may use the API: resolved `[api].allowed_users` / `allowed_groups`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerPolicy {
    /// (uid, name as configured).
    users: Vec<(u32, String)>,
    /// (gid, name).
    groups: Vec<(u32, String)>,
}

/// A user or group name that does not resolve.
#[derive(Debug, thiserror::Error)]
#[error("api.{key}: no {what} named `{name}` on this system")]
pub struct UnknownName {
    /// Config key (`allowed_users`, `allowed_groups`, `socket_group`).
    pub key: &'static str,
    /// "user" or "group".
    pub what: &'static str,
    /// The name.
    pub name: String,
}

impl PeerPolicy {
    /// Resolves the configured names; `socket_gid` is the socket's group,
    /// allowed when `allowed_groups` is unset.
    pub fn resolve(
        users: &[String],
        groups: Option<&[String]>,
        socket_gid: u32,
    ) -> Result<Self, UnknownName> {
        let users = users
            .iter()
            .map(|n| {
                uid_of(n).map(|u| (u, n.clone())).ok_or(UnknownName {
                    key: "allowed_users",
                    what: "user",
                    name: n.clone(),
                })
            })
            .collect::<Result<_, _>>()?;
        let groups = match groups {
            None => vec![(
                socket_gid,
                group_name(socket_gid).unwrap_or_else(|| socket_gid.to_string()),
            )],
            Some(g) => g
                .iter()
                .map(|n| {
                    gid_of(n).map(|g| (g, n.clone())).ok_or(UnknownName {
                        key: "allowed_groups",
                        what: "group",
                        name: n.clone(),
                    })
                })
                .collect::<Result<_, _>>()?,
        };
        Ok(Self { users, groups })
    }

    /// Whether `p` may use the API: its uid is allowed, or its primary or a
    /// supplementary group is.
    pub fn allows(&self, p: &Peer) -> bool {
        self.users.iter().any(|(u, _)| *u == p.uid)
            || self
                .groups
                .iter()
                .any(|(g, _)| *g == p.gid || p.groups.contains(g))
    }

    /// The one-line reason given to a refused peer, with what to do.
    pub fn refusal(&self, p: &Peer) -> String {
        let users: Vec<&str> = self.users.iter().map(|(_, n)| n.as_str()).collect();
        let groups: Vec<&str> = self.groups.iter().map(|(_, n)| n.as_str()).collect();
        let hint = match groups.first() {
            Some(g) => format!(
                "join group `{g}` (e.g. `usermod -aG {g} USER`, then log in again) or add the user to api.allowed_users"
            ),
            None => "add the user to api.allowed_users or its group to api.allowed_groups".into(),
        };
        format!(
            "uid {} is not allowed to use this socket (allowed users: [{}], groups: [{}]); {hint}",
            p.uid,
            users.join(", "),
            groups.join(", ")
        )
    }
}

/// A user name or numeric uid.
pub fn uid_of(name: &str) -> Option<u32> {
    if let Ok(n) = name.parse() {
        return Some(n);
    }
    let c = CString::new(name).ok()?;
    lookup(|pwd: &mut libc::passwd, buf, len, out| {
        // SAFETY: `c` is NUL-terminated; `pwd`, `buf[..len]` and `out` are
        // valid for writes; the result points into `pwd`/`buf` only.
        unsafe { libc::getpwnam_r(c.as_ptr(), pwd, buf, len, out) }
    })
    .map(|p| p.pw_uid)
}

/// A group name or numeric gid.
pub fn gid_of(name: &str) -> Option<u32> {
    if let Ok(n) = name.parse() {
        return Some(n);
    }
    let c = CString::new(name).ok()?;
    lookup(|grp: &mut libc::group, buf, len, out| {
        // SAFETY: as in `uid_of`, for getgrnam_r.
        unsafe { libc::getgrnam_r(c.as_ptr(), grp, buf, len, out) }
    })
    .map(|g| g.gr_gid)
}

/// The name of a gid, if it has one.
pub fn group_name(gid: u32) -> Option<String> {
    let mut name = None;
    lookup(|grp: &mut libc::group, buf, len, out| {
        // SAFETY: as in `uid_of`, for getgrgid_r.
        let r = unsafe { libc::getgrgid_r(gid, grp, buf, len, out) };
        if r == 0 && !(*out).is_null() {
            // SAFETY: on success `gr_name` is a NUL-terminated string in `buf`,
            // alive for this closure.
            name = Some(
                unsafe { CStr::from_ptr(grp.gr_name) }
                    .to_string_lossy()
                    .into_owned(),
            );
        }
        r
    })?;
    name
}

/// Runs a reentrant NSS lookup (`get*_r`) with a growing buffer; `None` if
/// not found or on error.
fn lookup<T: Copy>(
    mut f: impl FnMut(&mut T, *mut libc::c_char, libc::size_t, &mut *mut T) -> libc::c_int,
) -> Option<T> {
    let mut len = 1024;
    loop {
        let mut buf = vec![0 as libc::c_char; len];
        // SAFETY: `T` is a plain C struct (passwd, group); all-zero is a
        // valid value (null pointers) that the call overwrites.
        let mut val: T = unsafe { std::mem::zeroed() };
        let mut out: *mut T = std::ptr::null_mut();
        let r = f(&mut val, buf.as_mut_ptr(), len, &mut out);
        if r == libc::ERANGE && len < 1 << 20 {
            len *= 4;
            continue;
        }
        // Only plain ids are used from `val`: its pointers into `buf` are
        // not read after `buf` is dropped.
        return (r == 0 && !out.is_null()).then_some(val);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn root_resolves_and_numbers_pass_through() {
        assert_eq!(uid_of("root"), Some(0));
        assert_eq!(gid_of("root"), Some(0));
        assert_eq!(uid_of("4242"), Some(4242));
        assert_eq!(uid_of("no-such-user-proxgrip"), None);
        assert_eq!(group_name(0).as_deref(), Some("root"));
    }

    #[test]
    fn policy_checks_uid_primary_and_supplementary_groups() {
        let p = PeerPolicy::resolve(&["root".into()], Some(&["4000".into()]), 0).unwrap();
        let peer = |uid, gid, groups: &[u32]| Peer {
            uid,
            gid,
            pid: 1,
            groups: groups.to_vec(),
        };
        assert!(p.allows(&peer(0, 0, &[])));
        assert!(p.allows(&peer(1000, 4000, &[])));
        assert!(p.allows(&peer(1000, 1000, &[27, 4000])));
        assert!(!p.allows(&peer(1000, 1000, &[27])));
        let msg = p.refusal(&peer(1000, 1000, &[]));
        assert!(
            msg.contains("uid 1000") && msg.contains("join group `4000`"),
            "{msg}"
        );
        // Unset groups: the socket's group.
        let p = PeerPolicy::resolve(&[], None, 4001).unwrap();
        assert!(p.allows(&peer(1000, 1000, &[4001])));
        assert!(PeerPolicy::resolve(&["no-such-user-proxgrip".into()], None, 0).is_err());
    }

    #[test]
    fn peer_of_a_socketpair_is_this_process() {
        let (a, _b) = UnixStream::pair().unwrap();
        let p = Peer::of(&a).unwrap();
        assert_eq!(p.pid as u32, std::process::id());
        // /proc/self is owned by the process's effective uid.
        use std::os::unix::fs::MetadataExt;
        assert_eq!(p.uid, std::fs::metadata("/proc/self").unwrap().uid());
    }
}
