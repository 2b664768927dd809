//! The RT loop body's start-up: frames queued between opening the bus and
//! the first tick (a restart on a live bus) must not fault the daemon.

use proxgrip::can::{ringbus, CanTransport};
use proxgrip::config::Config;
use proxgrip::daemon::runtime::{test_task, MAX_RX_PER_TICK};
use proxgrip::sim::node::SimGripper;

#[test]
fn startup_backlog_is_drained_before_timeouts_apply() {
    let cfg = Config::default(); // 5 ms sensor timeout
    let (d, g) = ringbus::link(2048);
    let (d, mut g) = (d.keep_timestamps(), g.keep_timestamps());
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut sim = SimGripper::new(&cfg);
    // 250 ms of gripper traffic (4 frames a tick) before the daemon's first tick.
    let t0 = 1_000_000_000u64;
    for k in 0..=250u64 {
        let now = t0 + k * 1_000_000;
        for f in sim.tick(now).iter().flatten() {
            g.try_send(&f.with_timestamp(now)).unwrap();
        }
    }
    // The backlog (1004 frames) exceeds one steady-state tick's budget.
    const _: () = assert!(1004 > MAX_RX_PER_TICK);
    let now = t0 + 250_500_000;
    task.tick(0, now);
    ends.drain();
    assert!(task.core().ready());
    assert!(task.core().fault().is_none(), "{:?}", task.core().fault());
    assert_eq!(task.core().counters().rx_frames, 1004);
}
