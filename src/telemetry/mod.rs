//! Telemetry for Foxglove and PlotJuggler: MCAP recordings ([`mcap`]) and
//! the Foxglove WebSocket live view ([`live`]), both fed by the housekeeping
//! thread from the lock-free rings of the real-time loop (never on it).
//! Channels and schemas: [`schema`], `docs/telemetry.md`.
//!
//! [`Telemetry`] is the one sink the housekeeping thread calls: one
//! [`Telemetry::record`] per tick record, [`Telemetry::can`] per CAN frame,
//! [`Telemetry::maintain`] every round, [`Telemetry::finish`] at the end.

pub mod live;
pub mod mcap;
pub mod schema;

use crate::can::socket::monotonic_now_ns;
use crate::config::TelemetryConfig;
use crate::daemon::Record;
pub use live::{LiveCounters, LiveOptions, LiveServer};
pub use mcap::{McapError, McapOptions, McapRecorder, McapStats};
pub use schema::{CanLog, Topic};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Why telemetry could not start.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The MCAP file could not be created.
    #[error(transparent)]
    Mcap(#[from] McapError),
    /// The live view could not listen.
    #[error("live view: cannot listen on {listen}: {source}")]
    Listen {
        /// Configured address.
        listen: String,
        /// OS error.
        source: std::io::Error,
    },
}

/// What [`Telemetry::finish`] reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TelemetryReport {
    /// The recording's counters (if recording).
    pub mcap: Option<McapStats>,
    /// Tick records seen.
    pub records: u64,
    /// CAN frames seen.
    pub can_frames: u64,
}

/// `CLOCK_REALTIME − CLOCK_MONOTONIC` now [ns]: loop times become wall-clock
/// log times (Foxglove shows dates), taken once so the series stays monotonic.
fn wall_offset_ns() -> u64 {
    let wall = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos() as u64;
    wall.saturating_sub(monotonic_now_ns())
}

/// The sink: MCAP recorder and/or live server.
pub struct Telemetry {
    mcap: Option<McapRecorder>,
    live: Option<LiveServer>,
    offset_ns: u64,
    scene_every: u64,
    live_every: u64,
    records: u64,
    can_frames: u64,
    last: Option<(u8, u8)>,
    buf: Vec<u8>,
}

impl Telemetry {
    /// Starts what `cfg` asks for (`mcap` overrides `cfg.mcap`); `None` if nothing.
    /// `period` is the loop period (for the scene and live decimation).
    pub fn start(
        cfg: &TelemetryConfig,
        mcap: Option<PathBuf>,
        period: Duration,
    ) -> Result<Option<Telemetry>, TelemetryError> {
        let path = mcap.or_else(|| cfg.mcap.clone());
        if path.is_none() && !cfg.live.enabled {
            return Ok(None);
        }
        let mut topics = Topic::DAEMON.to_vec();
        if !cfg.can_frames {
            topics.retain(|&t| t != Topic::CanFrames);
        }
        let recorder = match path {
            Some(path) => Some(McapRecorder::create(
                McapOptions {
                    path,
                    rotate_bytes: cfg.mcap_rotate_mb << 20,
                    rotate_after: Duration::from_secs(cfg.mcap_rotate_s),
                    budget_bytes: cfg.mcap_budget_mb << 20,
                    compress: cfg.mcap_compress,
                },
                &topics,
            )?),
            None => None,
        };
        let live = if cfg.live.enabled {
            let listen = cfg
                .live
                .listen
                .parse()
                .map_err(|_| TelemetryError::Listen {
                    listen: cfg.live.listen.clone(),
                    source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not IP:PORT"),
                })?;
            let opts = LiveOptions {
                listen,
                max_clients: cfg.live.max_clients,
                client_buffer: cfg.live.client_buffer_kb << 10,
            };
            Some(
                LiveServer::start(&opts).map_err(|source| TelemetryError::Listen {
                    listen: cfg.live.listen.clone(),
                    source,
                })?,
            )
        } else {
            None
        };
        let every = |hz: f64| ((1.0 / (hz * period.as_secs_f64().max(1e-6))).round() as u64).max(1);
        Ok(Some(Telemetry {
            mcap: recorder,
            live,
            offset_ns: wall_offset_ns(),
            scene_every: every(cfg.scene_hz),
            live_every: every(cfg.live.rate_hz),
            records: 0,
            can_frames: 0,
            last: None,
            buf: Vec::with_capacity(1024),
        }))
    }

    /// The live server's address and counters, if serving.
    pub fn live(&self) -> Option<(std::net::SocketAddr, Arc<LiveCounters>)> {
        self.live.as_ref().map(|l| (l.local_addr(), l.counters()))
    }

    fn emit(&mut self, topic: Topic, wall: u64, to_live: bool) {
        if let Some(m) = &mut self.mcap {
            m.write(topic, wall, &self.buf);
        }
        if to_live {
            if let Some(l) = &self.live {
                l.send(topic, wall, self.buf.clone());
            }
        }
    }

    /// One tick's record.
    pub fn record(&mut self, r: &Record) {
        let wall = r.t_ns.wrapping_add(self.offset_ns);
        let live_tick = self.records.is_multiple_of(self.live_every);
        let scene_tick = self.records.is_multiple_of(self.scene_every);
        self.records += 1;
        for topic in [
            Topic::Fingers,
            Topic::Controller,
            Topic::State,
            Topic::Scene,
        ] {
            let to_live = live_tick && self.live.as_ref().is_some_and(|l| l.wants(topic));
            let to_mcap = self.mcap.is_some() && (topic != Topic::Scene || scene_tick);
            if !(to_live || to_mcap) {
                continue;
            }
            schema::encode_record(topic, r, wall, &mut self.buf);
            if to_mcap {
                if let Some(m) = &mut self.mcap {
                    m.write(topic, wall, &self.buf);
                }
            }
            if to_live {
                if let Some(l) = &self.live {
                    l.send(topic, wall, self.buf.clone());
                }
            }
        }
        let now = (r.state, r.fault);
        if self.last != Some(now) {
            let prev = self.last.replace(now);
            for (level, text) in change_lines(prev, r) {
                schema::encode_log(wall, level, &text, &mut self.buf);
                let live = self.live.as_ref().is_some_and(|l| l.wants(Topic::Log));
                self.emit(Topic::Log, wall, live);
            }
        }
    }

    /// One CAN frame the loop received or sent.
    pub fn can(&mut self, f: &CanLog) {
        self.can_frames += 1;
        let live = self
            .live
            .as_ref()
            .is_some_and(|l| l.wants(Topic::CanFrames));
        if self.mcap.is_none() && !live {
            return;
        }
        let wall = f.t_ns().wrapping_add(self.offset_ns);
        schema::encode_can(f, wall, &mut self.buf);
        self.emit(Topic::CanFrames, wall, live);
    }

    /// Rotation, budget and retries; call every housekeeping round.
    pub fn maintain(&mut self) {
        if let Some(m) = &mut self.mcap {
            m.maintain();
        }
    }

    /// Finishes the recording and stops the live server.
    pub fn finish(self) -> TelemetryReport {
        if let Some(l) = self.live {
            l.stop();
        }
        TelemetryReport {
            mcap: self.mcap.map(McapRecorder::finish),
            records: self.records,
            can_frames: self.can_frames,
        }
    }
}

/// `foxglove.Log` lines for a state/fault change: `(level, text)`.
fn change_lines(prev: Option<(u8, u8)>, r: &Record) -> Vec<(u8, String)> {
    let (ps, pf) = prev.unwrap_or((u8::MAX, 0));
    let mut out = Vec::new();
    if r.fault != pf {
        if r.fault != 0 {
            out.push((
                4,
                format!(
                    "fault latched: {} (code {}), safe state commanded",
                    schema::fault_text(r.fault),
                    r.fault
                ),
            ));
        } else {
            out.push((3, format!("fault cleared ({})", schema::fault_text(pf))));
        }
    }
    if r.state != ps {
        out.push((
            2,
            format!(
                "state {} (K_i {:.1} N/m)",
                schema::state_text(r.state),
                r.c.k_i
            ),
        ));
    }
    out
}

/// Turns a `candump -l` log into MCAP (`proxgripctl decode --mcap`): every
/// data frame on `/can/frames` and, decoded with the DBC codec, on
/// `/can/decoded`; log times are the candump timestamps. Returns the number
/// of lines that did not parse and of frames written.
pub fn candump_to_mcap(
    reader: impl std::io::BufRead,
    out: &std::path::Path,
    can: &crate::can::CanConfig,
) -> Result<(u64, u64), String> {
    use crate::can::candump::{parse_line, LogEntry, LogRecord};
    use crate::can::spec::{COUNTER, CRC};
    use crate::can::{Codec, E2eMonitor};
    let mut rec = McapRecorder::create(
        McapOptions {
            path: out.to_path_buf(),
            rotate_bytes: 0,
            rotate_after: Duration::ZERO,
            budget_bytes: u64::MAX,
            compress: true,
        },
        &[Topic::CanFrames, Topic::CanDecoded],
    )
    .map_err(|e| e.to_string())?;
    let codec = Codec::from_config(can);
    let mut e2e = E2eMonitor::new();
    let (mut bad, mut frames) = (0u64, 0u64);
    let mut buf = Vec::new();
    for line in reader.lines() {
        let line = line.map_err(|e| e.to_string())?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let Ok(LogRecord {
            timestamp_us,
            entry: LogEntry::Data(frame),
            ..
        }) = parse_line(line)
        else {
            bad += u64::from(parse_line(line).is_err());
            continue;
        };
        let wall = timestamp_us.saturating_mul(1000);
        let log = CanLog {
            frame,
            tx: false,
            tick_ns: wall,
        };
        schema::encode_can(&log, wall, &mut buf);
        rec.write(Topic::CanFrames, wall, &buf);
        frames += 1;
        let ts = serde_json::json!({"sec": wall / 1_000_000_000, "nsec": wall % 1_000_000_000});
        let v = match codec.decode_checked(&frame, &mut e2e) {
            Ok(d) => {
                let kind = d.message.kind();
                let word = u64::from_le_bytes(*frame.data8());
                let signals: serde_json::Map<String, serde_json::Value> = kind
                    .spec()
                    .signals
                    .iter()
                    .filter(|s| **s != CRC && **s != COUNTER)
                    .map(|s| {
                        let raw = s.extract(word);
                        let v = match s.value_name(raw) {
                            Some(n) => serde_json::Value::from(n),
                            None => serde_json::Value::from(s.to_physical(raw)),
                        };
                        (s.name.to_string(), v)
                    })
                    .collect();
                serde_json::json!({"timestamp": ts, "id": frame.raw_id(), "message": kind.spec().name,
                    "counter": d.counter, "lost": d.lost, "error": "", "signals": signals})
            }
            Err(e) => serde_json::json!({"timestamp": ts, "id": frame.raw_id(), "message": "",
                "counter": 0, "lost": 0, "error": e.to_string(), "signals": {}}),
        };
        schema::encode_value(&v, &mut buf);
        rec.write(Topic::CanDecoded, wall, &buf);
    }
    let s = rec.finish();
    if s.write_errors > 0 {
        return Err(format!(
            "{} write errors writing {}",
            s.write_errors,
            out.display()
        ));
    }
    Ok((bad, frames))
}
