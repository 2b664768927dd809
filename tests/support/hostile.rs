//! Hostile clients of the control API: slow senders, half-open connections,
//! request flooders and squatters on the e-stop socket, each reconnecting
//! as soon as the daemon drops it. For tests (`tests/api/`) and for an
//! end-to-end e-stop latency benchmark; include it with
//! `#[path = "support/hostile.rs"] mod hostile;` from `tests/`, or
//! `#[path = "../tests/support/hostile.rs"] mod hostile;` from `benches/`.
//! Only std: it talks raw bytes, as an attacker would.

#![allow(dead_code)]

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// How many hostile clients of each kind.
#[derive(Debug, Clone, Copy)]
pub struct Mix {
    /// Send one byte of a request per `slow_interval`, never a whole line in time.
    pub slow: usize,
    /// Connect and send nothing.
    pub half_open: usize,
    /// Write pipelined garbage and `status`/`ping` lines as fast as the
    /// socket takes them, draining the replies on a second thread.
    pub flooders: usize,
    /// Connect to the e-stop socket and send nothing (the daemon drops them
    /// after its e-stop deadline; they come straight back).
    pub estop_squatters: usize,
    /// Pause between the bytes of a slow sender.
    pub slow_interval: Duration,
}

impl Mix {
    /// The mix: 16 clients on the main socket (6 slow senders at one
    /// byte a second, 6 half-open, 4 flooders) and 4 e-stop squatters.
    pub fn sixteen() -> Mix {
        Mix {
            slow: 6,
            half_open: 6,
            flooders: 4,
            estop_squatters: 4,
            slow_interval: Duration::from_secs(1),
        }
    }

    /// Clients on the main socket.
    pub fn main_clients(&self) -> usize {
        self.slow + self.half_open + self.flooders
    }
}

/// What the hostile clients did (all relaxed counters).
#[derive(Debug, Default)]
pub struct Counts {
    /// Connections made (main and e-stop socket).
    pub connects: AtomicU64,
    /// Connections the daemon closed (EOF, reset or a refusal).
    pub dropped: AtomicU64,
    /// Lines written by the flooders.
    pub flood_lines: AtomicU64,
    /// Reply bytes the flooders read back.
    pub reply_bytes: AtomicU64,
}

/// A running set of hostile clients; [`Hostile::stop`] ends them.
pub struct Hostile {
    stop: Arc<AtomicBool>,
    counts: Arc<Counts>,
    threads: Vec<JoinHandle<()>>,
}

/// The lines a flooder cycles through: garbage, bad requests and valid ones.
const FLOOD: &[u8] = b"garbage\n{\"cmd\":\"status\"}\n{\"cmd\":\"fly\"}\n\
{\"id\":1,\"cmd\":\"ping\"}\n[1,2,3]\n{\"cmd\":\"status\",\"x\":1}\n";

impl Hostile {
    /// Starts `mix` against the main socket `main` and the e-stop socket `estop`.
    pub fn start(main: &Path, estop: &Path, mix: Mix) -> Hostile {
        let stop = Arc::new(AtomicBool::new(false));
        let counts = Arc::new(Counts::default());
        let mut threads = Vec::new();
        let mut spawn = |path: &Path, kind: Kind| {
            let (path, stop, counts) = (path.to_path_buf(), Arc::clone(&stop), Arc::clone(&counts));
            threads.push(
                std::thread::Builder::new()
                    .name(format!("hostile-{kind:?}"))
                    .spawn(move || run(&path, kind, mix.slow_interval, &stop, &counts))
                    .expect("spawn a hostile client"),
            );
        };
        for _ in 0..mix.slow {
            spawn(main, Kind::Slow);
        }
        for _ in 0..mix.half_open {
            spawn(main, Kind::HalfOpen);
        }
        for _ in 0..mix.flooders {
            spawn(main, Kind::Flooder);
        }
        for _ in 0..mix.estop_squatters {
            spawn(estop, Kind::HalfOpen);
        }
        Hostile {
            stop,
            counts,
            threads,
        }
    }

    /// What they did so far.
    pub fn counts(&self) -> &Counts {
        &self.counts
    }

    /// Stops every client and joins its thread (within about 100 ms).
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Hostile {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Slow,
    HalfOpen,
    Flooder,
}

/// Step of every wait, so `stop` is seen promptly.
const TICK: Duration = Duration::from_millis(20);

fn run(path: &PathBuf, kind: Kind, slow_interval: Duration, stop: &AtomicBool, counts: &Counts) {
    while !stop.load(Ordering::Relaxed) {
        let Ok(s) = UnixStream::connect(path) else {
            std::thread::sleep(TICK);
            continue;
        };
        counts.connects.fetch_add(1, Ordering::Relaxed);
        let _ = s.set_read_timeout(Some(TICK));
        let _ = s.set_write_timeout(Some(TICK));
        match kind {
            Kind::Slow => slow(&s, slow_interval, stop),
            Kind::HalfOpen => half_open(&s, stop),
            Kind::Flooder => flood(&s, stop, counts),
        }
        counts.dropped.fetch_add(1, Ordering::Relaxed);
        // Do not spin on refusals (busy) while the slots are held.
        std::thread::sleep(TICK);
    }
}

/// True once the daemon closed `s` (EOF, reset or a reply that refused us).
fn closed(mut s: &UnixStream) -> bool {
    let mut b = [0u8; 512];
    match s.read(&mut b) {
        Ok(0) => true,
        Ok(_) => false,
        Err(e) => !retryable(&e),
    }
}

fn slow(mut s: &UnixStream, interval: Duration, stop: &AtomicBool) {
    let line = b"{\"cmd\":\"status\"}";
    let mut i = 0;
    while !stop.load(Ordering::Relaxed) {
        if s.write_all(&line[i % line.len()..][..1]).is_err() {
            return;
        }
        i += 1;
        let mut waited = Duration::ZERO;
        while waited < interval {
            if stop.load(Ordering::Relaxed) || closed(s) {
                return;
            }
            waited += TICK;
        }
    }
}

fn half_open(s: &UnixStream, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        if closed(s) {
            return;
        }
    }
}

fn flood(s: &UnixStream, stop: &AtomicBool, counts: &Counts) {
    let Ok(mut r) = s.try_clone() else { return };
    let done = AtomicBool::new(false);
    std::thread::scope(|sc| {
        sc.spawn(|| {
            let mut b = [0u8; 64 * 1024];
            while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
                match r.read(&mut b) {
                    Ok(0) => break,
                    Ok(n) => {
                        counts.reply_bytes.fetch_add(n as u64, Ordering::Relaxed);
                    }
                    Err(e) if retryable(&e) => {}
                    Err(_) => break,
                }
            }
            done.store(true, Ordering::Relaxed);
        });
        let mut w = s;
        let lines = FLOOD.iter().filter(|&&b| b == b'\n').count() as u64;
        while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
            match w.write_all(FLOOD) {
                Ok(()) => {
                    counts.flood_lines.fetch_add(lines, Ordering::Relaxed);
                }
                Err(e) if retryable(&e) => {}
                Err(_) => break,
            }
        }
        done.store(true, Ordering::Relaxed);
    });
}

/// A read or write that timed out or would block: the peer is slow, not gone.
fn retryable(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}
