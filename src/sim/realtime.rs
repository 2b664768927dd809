//! The simulated gripper in real time on its own loop thread, on any
//! transport: the in-process ring link (`proxgripd --sim`) or vcan0
//! (`proxgrip-sim run`).

use super::node::SimGripper;
use crate::can::CanTransport;
use crate::config::Config;
use crate::rt::{self, LoopControl, LoopHandle, RtConfig, RtError};
use std::sync::{Arc, Mutex};

/// Frames read per tick at most.
const MAX_RX: usize = 64;

/// A running simulated gripper.
pub struct GripperThread {
    /// The loop (stats, stop, join).
    pub handle: LoopHandle,
    /// The nodes; locked once per tick by the gripper thread only, and by
    /// callers that inspect or fault it (never by the daemon's loop).
    pub gripper: Arc<Mutex<SimGripper>>,
}

/// Starts the simulated gripper at the control period on its own thread,
/// SCHED_FIFO at `priority` where permitted (normal priority otherwise).
pub fn spawn<T>(cfg: &Config, mut transport: T, priority: i32) -> Result<GripperThread, RtError>
where
    T: CanTransport + Send + 'static,
{
    let rtc = RtConfig {
        priority,
        cpu: None,
        period_ns: (cfg.control.period * 1e9).round() as u64,
        require_realtime: false,
        lock_memory: false,
        ..cfg.rt
    };
    let gripper = Arc::new(Mutex::new(SimGripper::new(cfg)));
    let g = gripper.clone();
    let handle = rt::spawn_named("proxgrip-sim", &rtc, move |t| {
        let mut s = g.lock().unwrap_or_else(|p| p.into_inner());
        for _ in 0..MAX_RX {
            match transport.try_recv() {
                Ok(Some(f)) => s.handle_frame(t.wake_ns, &f),
                _ => break,
            }
        }
        for f in s.tick(t.wake_ns).iter().flatten() {
            let _ = transport.try_send(f);
        }
        LoopControl::Continue
    })?;
    Ok(GripperThread { handle, gripper })
}
