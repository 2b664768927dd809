//! Unit tests of the host side that need its private parts: the latch
//! keeper against the loop's e-stop line, and the failed-start path.

use super::daemon::{Daemon, RuntimeError, StartOptions};
use super::housekeeping::FAIL_HOUSEKEEPING_SPAWN;
use super::latch::{LatchFile, LatchKeeper};
use super::task::{RtTask, SAFE_STOP_TICKS};
use super::testing::test_task;
use crate::can::ringbus::{self, RingEndpoint};
use crate::can::CanTransport;
use crate::config::Config;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

/// A loop body (for its e-stop line) and a latch keeper on `dir`.
fn rig(dir: &std::path::Path) -> (RtTask<RingEndpoint>, Arc<LatchFile>, LatchKeeper) {
    let (d, _g) = ringbus::link(16);
    let (task, _ends) = test_task(&Config::default(), d);
    let file = Arc::new(LatchFile::new(dir.join("estop.latch")));
    let keeper = LatchKeeper::new(file.clone(), task.estop_line());
    (task, file, keeper)
}

/// What the loop does with an e-stop in one tick: take it, publish the
/// record (into a ring housekeeping has already drained), acknowledge.
fn loop_takes(task: &mut RtTask<RingEndpoint>) {
    let taken = task.take_estop(1_000_000);
    assert!(taken.is_some());
    task.ack_estop(taken);
}

/// Housekeeping drains records without an e-stop (a `clear`) while an API
/// e-stop is posted, written and taken by the loop: by the time it looks
/// at the line nothing is pending, so only the mark taken before the drain
/// keeps it from removing the file the API answered "persisted" for.
#[test]
fn an_estop_taken_during_the_drain_keeps_the_latch_file() {
    let dir = tempfile::tempdir().unwrap();
    let (mut task, file, mut keeper) = rig(dir.path());
    let line = task.estop_line();
    keeper.sync(|| Some(false));
    keeper.sync(|| {
        line.post();
        file.ensure("requested through the API").unwrap();
        loop_takes(&mut task);
        Some(false)
    });
    assert!(
        file.present(),
        "removed a file an acknowledged e-stop needs"
    );

    // The same for SIGUSR1 (no post: only the signal flag), with the
    // file still there from an e-stop whose clear is in the drain.
    keeper.sync(|| {
        line.signal_flag().store(true, Ordering::Release);
        loop_takes(&mut task);
        Some(false)
    });
    assert!(file.present(), "removed the file under a SIGUSR1 e-stop");

    // A clear with nothing taken since: removed.
    keeper.sync(|| Some(false));
    assert!(!file.present());
}

/// A SIGUSR1 e-stop taken by the loop (flag cleared) but not yet
/// acknowledged while housekeeping checks the line: still pending, so
/// the file an earlier e-stop left stays.
#[test]
fn sigusr1_between_take_and_ack_keeps_the_latch_file() {
    let dir = tempfile::tempdir().unwrap();
    let (mut task, file, mut keeper) = rig(dir.path());
    let line = task.estop_line();
    line.post();
    file.ensure("api").unwrap();
    loop_takes(&mut task);
    keeper.sync(|| Some(true));
    let mut taken = None;
    keeper.sync(|| {
        // Drains a clear's record; SIGUSR1 taken meanwhile, not acknowledged.
        line.signal_flag().store(true, Ordering::Release);
        taken = task.take_estop(2_000_000);
        Some(false)
    });
    let present = file.present();
    task.ack_estop(taken);
    assert!(taken.is_some());
    assert!(
        present,
        "latch file removed under a just-taken SIGUSR1 e-stop"
    );
}

/// Housekeeping fails to spawn after the loop has started: the loop must
/// not run on detached, commanding the drives with nobody to stop it. It
/// stops as in an orderly exit (the safe-stop periods) and the error names
/// the thread.
#[test]
fn a_failed_housekeeping_spawn_stops_the_loop_safely() {
    use crate::can::codec::MotorCommand;
    use crate::can::{Codec, Message};
    let mut cfg = Config::default();
    cfg.rt.require_realtime = false;
    cfg.rt.lock_memory = false;
    let (d, mut g) = ringbus::link(4096);
    FAIL_HOUSEKEEPING_SPAWN.with(|f| f.set(true));
    let r = Daemon::start(&cfg, d, StartOptions::default());
    FAIL_HOUSEKEEPING_SPAWN.with(|f| f.set(false));
    let e = r.err().expect("started without housekeeping");
    let codec = Codec::from_config(&cfg.can);
    let mut cmds = Vec::new();
    let mut drain = |cmds: &mut Vec<MotorCommand>| {
        let mut n = 0;
        while let Ok(Some(f)) = g.try_recv() {
            n += 1;
            if let Ok(Message::MotorCommand(_, c)) = codec.decode(&f).map(|d| d.message) {
                cmds.push(c);
            }
        }
        n
    };
    drain(&mut cmds);
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(drain(&mut cmds), 0, "the loop still runs");
    // The core was not ready yet (nothing answers on the ring), so every
    // command was zero; what this shows is that the safe-stop periods
    // went out and then nothing: the loop ended.
    let last = &cmds[cmds.len().saturating_sub(2 * SAFE_STOP_TICKS as usize)..];
    assert_eq!(last.len(), 2 * SAFE_STOP_TICKS as usize, "{cmds:?}");
    assert!(last.iter().all(MotorCommand::is_disabled_zero), "{last:?}");
    assert!(
        matches!(
            &e,
            RuntimeError::Spawn {
                thread: "proxgrip-hk",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("proxgrip-hk"), "{e}");
}
