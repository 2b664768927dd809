//! Housekeeping, the `proxgrip-hk` thread (normal priority): drains the
//! loop's rings into the CSV file, the MCAP recording / live view and the
//! log, keeps the latest snapshot for the API, keeps the latch file in step
//! and speaks `sd_notify` (READY, STATUS, WATCHDOG only while the loop
//! advances).

use super::client::ControlHandle;
use super::latch::LatchKeeper;
use super::rings::LiveSnapshot;
use crate::daemon::core::{state_name, Record};
use crate::daemon::fault::{FaultCode, FaultSet};
use crate::drive::DriveEvent;
use crate::rt::{self, SERVICE_STACK};
use crate::telemetry::{CanLog, Telemetry, TelemetryReport};
use rtrb::Consumer;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

#[cfg(test)]
std::thread_local! {
    /// Makes [`spawn_housekeeping`] fail on this thread.
    pub(super) static FAIL_HOUSEKEEPING_SPAWN: std::cell::Cell<bool> =
        const { std::cell::Cell::new(false) };
}

/// Starts the housekeeping thread.
pub(super) fn spawn_housekeeping(
    hk: Housekeeping,
) -> std::io::Result<JoinHandle<HousekeepingReport>> {
    #[cfg(test)]
    if FAIL_HOUSEKEEPING_SPAWN.with(std::cell::Cell::get) {
        return Err(std::io::Error::other("spawn failure injected by a test"));
    }
    std::thread::Builder::new()
        .name("proxgrip-hk".into())
        .stack_size(SERVICE_STACK)
        .spawn(move || hk.run())
}

/// Header of the telemetry CSV.
pub const TELEMETRY_HEADER: &str =
    "t_s,state,fault,x1,x2,v1,v2,xi1,xi2,l1,l2,u1,u2,k_i,d_i,f_s,f_p1,f_p2,f_pd,gate,held,causes";

fn write_record(w: &mut impl Write, r: &Record) -> std::io::Result<()> {
    let c = &r.c;
    writeln!(
        w,
        "{:.6},{},{},{:.7},{:.7},{:.6},{:.6},{:.6e},{:.6e},{:.6},{:.6},{:.5},{:.5},{:.4},{:.4},{:.5},{:.5},{:.5},{:.4},{},{},{}",
        r.t_ns as f64 * 1e-9, r.state, r.fault, r.x[0], r.x[1], r.v[0], r.v[1], r.xi[0], r.xi[1],
        r.l[0], r.l[1], r.u[0], r.u[1], c.k_i, c.d_i, c.f_s, c.f_p[0], c.f_p[1], c.f_pd, u8::from(c.gate), c.held,
        r.causes
    )
}

/// What the housekeeping thread hands back at the end.
#[derive(Debug, Default)]
pub struct HousekeepingReport {
    /// Records written to the CSV.
    pub written: u64,
    /// Records kept in memory (with `capture`).
    pub captured: Vec<Record>,
    /// The MCAP recording / live view, if any.
    pub telemetry: Option<TelemetryReport>,
}

pub(super) struct Housekeeping {
    pub(super) telem_rx: Consumer<Record>,
    pub(super) snap_rx: Consumer<LiveSnapshot>,
    pub(super) csv: Option<BufWriter<File>>,
    pub(super) can_rx: Option<Consumer<CanLog>>,
    pub(super) sink: Option<Telemetry>,
    pub(super) capture: bool,
    pub(super) notify: bool,
    pub(super) heartbeat: rt::runner::Heartbeat,
    pub(super) latest: Arc<ControlHandle>,
    /// Set after the loop has ended: a final drain, then the thread ends.
    pub(super) stop: Arc<AtomicBool>,
    pub(super) latch: Option<LatchKeeper>,
    pub(super) drive_events_rx: Option<Consumer<(usize, DriveEvent)>>,
    pub(super) drive_events_dropped: Arc<AtomicU64>,
}

impl Housekeeping {
    /// Drains the telemetry ring into the log, CSV, sink and capture;
    /// returns whether the newest record shows an e-stop (`None`: no record).
    fn drain_telemetry(
        &mut self,
        rep: &mut HousekeepingReport,
        last: &mut (u8, u8, u32),
    ) -> Option<bool> {
        let mut newest_causes = None;
        while let Ok(r) = self.telem_rx.pop() {
            newest_causes = Some(r.causes);
            if (r.state, r.fault, r.causes) != *last {
                log_change(*last, &r);
                *last = (r.state, r.fault, r.causes);
                if self.notify {
                    let text = status_text(&r);
                    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Status(&text)]);
                }
            }
            if let Some(w) = &mut self.csv {
                if write_record(w, &r).is_ok() {
                    rep.written += 1;
                }
            }
            if let Some(t) = &mut self.sink {
                t.record(&r);
            }
            if self.capture {
                rep.captured.push(r);
            }
        }
        newest_causes.map(|c| FaultSet::from_bits(c).contains(FaultCode::EStop))
    }

    fn run(mut self) -> HousekeepingReport {
        let mut rep = HousekeepingReport::default();
        let mut last = (u8::MAX, u8::MAX, u32::MAX);
        let mut keeper = self.latch.take();
        let mut ready_sent = false;
        let mut last_bus = None;
        let mut beat = (self.heartbeat.ticks(), Instant::now());
        let watchdog = if self.notify {
            let mut usec = 0;
            sd_notify::watchdog_enabled(false, &mut usec).then(|| Duration::from_micros(usec / 2))
        } else {
            None
        };
        let mut last_watchdog = Instant::now();
        let mut drive_text: [Option<&'static str>; 2] = [None; 2];
        let mut drive_events_lost = 0;
        let mut drive_bad = (
            0u64,
            Instant::now()
                .checked_sub(Duration::from_secs(1))
                .unwrap_or_else(Instant::now),
        );
        loop {
            let stopping = self.stop.load(Ordering::Acquire);
            // Drive configuration steps, faults, EMCYs: one line each, here.
            while let Some(Ok((finger, e))) = self.drive_events_rx.as_mut().map(|r| r.pop()) {
                e.log(finger);
            }
            let lost = self.drive_events_dropped.load(Ordering::Relaxed);
            if lost != drive_events_lost {
                tracing::warn!(
                    dropped = lost - drive_events_lost,
                    "drive events dropped (ring to housekeeping full)"
                );
                drive_events_lost = lost;
            }
            match &mut keeper {
                Some(k) => k.sync(|| self.drain_telemetry(&mut rep, &mut last)),
                None => {
                    self.drain_telemetry(&mut rep, &mut last);
                }
            }
            while let Some(Ok(f)) = self.can_rx.as_mut().map(|c| c.pop()) {
                if let Some(t) = &mut self.sink {
                    t.can(&f);
                }
            }
            if let Some(t) = &mut self.sink {
                t.maintain();
            }
            let mut newest = None;
            while let Ok(s) = self.snap_rx.pop() {
                newest = Some(s);
            }
            if let Some(s) = newest {
                if last_bus != Some(s.core.bus) {
                    if last_bus.is_some() || s.core.bus != crate::can::BusState::ErrorActive {
                        tracing::warn!(bus = ?s.core.bus, error_frames = s.transport.error_frames, "CAN bus state");
                    }
                    last_bus = Some(s.core.bus);
                }
                if s.core.ready && !ready_sent {
                    ready_sent = true;
                    tracing::info!("bus up and first valid frames received: ready");
                    if self.notify {
                        let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Ready]);
                    }
                }
                let bad = s.core.counters.drive_bad_frames;
                if bad != drive_bad.0 && drive_bad.1.elapsed() >= Duration::from_secs(1) {
                    tracing::warn!(
                        new = bad - drive_bad.0,
                        total = bad,
                        "unusable frames on the drives' COB-IDs (counted, ignored)"
                    );
                    drive_bad = (bad, Instant::now());
                }
                for (j, view) in s.core.drives.iter().enumerate() {
                    let text = view.text();
                    if text != drive_text[j] {
                        let starting = matches!(
                            view.state,
                            Some(crate::drive::DriveState::NotReady(
                                crate::drive::NotReady::Configuring { .. }
                                    | crate::drive::NotReady::NoResponse
                            ))
                        ) && view.latched.is_none();
                        match text {
                            Some(t) if starting => {
                                tracing::info!(finger = j, state = ?view.state, "{t}")
                            }
                            Some(t) => tracing::warn!(finger = j, state = ?view.state, "{t}"),
                            None if drive_text[j].is_some() => {
                                tracing::info!(finger = j, state = ?view.state, "drive ready")
                            }
                            None => {}
                        }
                        drive_text[j] = text;
                        if self.notify {
                            let status = match text {
                                Some(t) => format!("finger {j}: {t}"),
                                None => "drives ready".to_string(),
                            };
                            let _ = sd_notify::notify(
                                false,
                                &[sd_notify::NotifyState::Status(&status)],
                            );
                        }
                    }
                }
                *self.latest.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some(s);
            }
            // WATCHDOG=1 only while the loop advances: a hung loop lets systemd act.
            let ticks = self.heartbeat.ticks();
            if ticks != beat.0 {
                beat = (ticks, Instant::now());
            }
            if let Some(half) = watchdog {
                if beat.1.elapsed() < half && last_watchdog.elapsed() >= half / 2 {
                    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Watchdog]);
                    last_watchdog = Instant::now();
                }
            }
            if stopping {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if let Some(w) = &mut self.csv {
            let _ = w.flush();
        }
        rep.telemetry = self.sink.take().map(Telemetry::finish);
        rep
    }
}

fn status_text(r: &Record) -> String {
    match r.fault {
        0 => format!("{}, K_i {:.1} N/m", state_name_u8(r.state), r.c.k_i),
        f => format!("fault {f} ({})", fault_name(f)),
    }
}

fn fault_name(code: u8) -> &'static str {
    FaultCode::from_code(code).map_or("unknown", |c| c.name())
}

fn state_name_u8(s: u8) -> &'static str {
    crate::can::codec::DaemonState::from_raw(s).map_or("unknown", state_name)
}

fn log_change(prev: (u8, u8, u32), r: &Record) {
    let (was, now) = (FaultSet::from_bits(prev.2), FaultSet::from_bits(r.causes));
    if prev.2 != u32::MAX {
        for c in now.iter().filter(|c| !was.contains(*c)) {
            tracing::error!(
                cause = c.name(),
                code = c.code(),
                t_s = r.t_ns as f64 * 1e-9,
                "fault cause latched"
            );
        }
    }
    if r.fault != prev.1 && r.fault != 0 {
        tracing::error!(
            fault = fault_name(r.fault),
            code = r.fault,
            t_s = r.t_ns as f64 * 1e-9,
            "fault latched: safe state commanded"
        );
    } else if r.fault == 0 && prev.1 != 0 && prev.1 != u8::MAX {
        tracing::warn!("fault cleared");
    }
    if r.state != prev.0 {
        tracing::info!(
            state = state_name_u8(r.state),
            k_i = r.c.k_i,
            "state change"
        );
    }
}
