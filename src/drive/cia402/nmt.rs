//! NMT master commands (COB-ID 0x000), heartbeat (0x700 + node) frames and
//! a heartbeat consumer (CiA 301 §7.2.8).

use crate::can::Frame;
use embedded_can::Frame as _;

/// NMT command specifiers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// Start remote node → Operational.
    Start = 0x01,
    /// Stop remote node → Stopped.
    Stop = 0x02,
    /// Enter Pre-operational.
    EnterPreOperational = 0x80,
    /// Reset node (application and communication).
    ResetNode = 0x81,
    /// Reset communication.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// The command from its specifier.
    pub fn from_cs(cs: u8) -> Option<Self> {
        use NmtCommand::*;
        [
            Start,
            Stop,
            EnterPreOperational,
            ResetNode,
            ResetCommunication,
        ]
        .into_iter()
        .find(|c| *c as u8 == cs)
    }

    /// The NMT frame for `node` (0 = all nodes).
    pub fn frame(self, node: u8) -> Option<Frame> {
        Frame::new_standard(0x000, &[self as u8, node])
    }

    /// Parse an NMT frame: (command, addressed node).
    pub fn parse(f: &Frame) -> Option<(Self, u8)> {
        if f.raw_id() != 0 || f.is_extended() || f.is_remote_frame() || f.dlc() != 2 {
            return None;
        }
        let d = f.data();
        Some((Self::from_cs(*d.first()?)?, *d.get(1)?))
    }
}

/// NMT state as a heartbeat reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtState {
    /// Boot-up message (after a reset).
    BootUp = 0x00,
    /// Stopped.
    Stopped = 0x04,
    /// Operational.
    Operational = 0x05,
    /// Pre-operational.
    PreOperational = 0x7F,
}

impl NmtState {
    /// From the heartbeat byte (the toggle bit 7 of node guarding masked off).
    pub fn from_byte(b: u8) -> Option<Self> {
        match b & 0x7F {
            0x00 => Some(NmtState::BootUp),
            0x04 => Some(NmtState::Stopped),
            0x05 => Some(NmtState::Operational),
            0x7F => Some(NmtState::PreOperational),
            _ => None,
        }
    }
}

/// COB-ID of node `node`'s heartbeat.
pub const fn heartbeat_cob(node: u8) -> u16 {
    0x700 + node as u16
}

/// A heartbeat frame of `node` in `state`.
pub fn heartbeat(node: u8, state: NmtState) -> Option<Frame> {
    Frame::new_standard(heartbeat_cob(node), &[state as u8])
}

/// What the heartbeat consumer concluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeartbeatStatus {
    /// Not supervising (disabled, or no heartbeat seen yet).
    Idle,
    /// Heartbeats arrive in time.
    Alive(NmtState),
    /// None within the timeout since the last one.
    Lost,
}

/// Supervises one producer: a heartbeat within `timeout_ns` of the last,
/// counted from the first one seen (CiA 301 starts the consumer at the
/// first heartbeat, too).
#[derive(Debug, Clone, Copy)]
pub struct HeartbeatConsumer {
    node: u8,
    timeout_ns: u64,
    last_ns: Option<u64>,
    state: Option<NmtState>,
}

impl HeartbeatConsumer {
    /// A consumer of `node`'s heartbeat; `timeout_ns` 0 disables it.
    pub fn new(node: u8, timeout_ns: u64) -> Self {
        Self {
            node,
            timeout_ns,
            last_ns: None,
            state: None,
        }
    }

    /// Change the timeout (0 disables) and forget the history.
    pub fn reset(&mut self, timeout_ns: u64) {
        self.timeout_ns = timeout_ns;
        self.last_ns = None;
        self.state = None;
    }

    /// Start supervising at `now_ns` with `timeout_ns` (0 disables): a first
    /// heartbeat is due within the timeout, too, so a producer that never
    /// starts is noticed.
    pub fn start(&mut self, timeout_ns: u64, now_ns: u64) {
        self.timeout_ns = timeout_ns;
        self.last_ns = Some(now_ns);
        self.state = None;
    }

    /// Offer a frame; `Some(state)` if it was this node's heartbeat.
    pub fn on_frame(&mut self, f: &Frame) -> Option<NmtState> {
        // A remote frame's DLC promises bytes it does not carry (a node
        // guarding request on 0x700 + node has DLC 1 and no data): read
        // what is there, never what the DLC says.
        if f.raw_id() != u32::from(heartbeat_cob(self.node))
            || f.is_extended()
            || f.is_remote_frame()
            || f.data().len() != 1
        {
            return None;
        }
        let s = NmtState::from_byte(*f.data().first()?)?;
        self.last_ns = Some(f.timestamp_ns());
        self.state = Some(s);
        Some(s)
    }

    /// The first instant at which the heartbeat counts as lost if none
    /// arrives before; `None` while not supervising.
    pub fn next_deadline(&self) -> Option<u64> {
        match (self.timeout_ns, self.last_ns) {
            (0, _) | (_, None) => None,
            (t, Some(last)) => Some(last.saturating_add(t).saturating_add(1)),
        }
    }

    /// The NMT state of the last heartbeat, if one arrived since the start.
    pub fn last_state(&self) -> Option<NmtState> {
        self.state
    }

    /// The status at `now_ns`.
    pub fn status(&self, now_ns: u64) -> HeartbeatStatus {
        match (self.timeout_ns, self.last_ns, self.state) {
            (0, _, _) | (_, None, _) => HeartbeatStatus::Idle,
            (t, Some(last), _) if now_ns.saturating_sub(last) > t => HeartbeatStatus::Lost,
            (_, _, Some(s)) => HeartbeatStatus::Alive(s),
            (_, _, None) => HeartbeatStatus::Idle,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nmt_and_heartbeat_frames() {
        let f = NmtCommand::ResetCommunication.frame(3).unwrap();
        assert_eq!((f.raw_id(), f.data()), (0, &[0x82u8, 3][..]));
        assert_eq!(
            NmtCommand::parse(&f),
            Some((NmtCommand::ResetCommunication, 3))
        );
        assert_eq!(
            NmtCommand::parse(&Frame::new_standard(0, &[0x33, 3]).unwrap()),
            None
        );
        let mut c = HeartbeatConsumer::new(3, 100);
        assert_eq!(c.status(0), HeartbeatStatus::Idle);
        let hb = heartbeat(3, NmtState::Operational)
            .unwrap()
            .with_timestamp(50);
        assert_eq!(c.on_frame(&hb), Some(NmtState::Operational));
        assert_eq!(c.status(150), HeartbeatStatus::Alive(NmtState::Operational));
        assert_eq!(c.status(151), HeartbeatStatus::Lost);
        assert_eq!(
            c.on_frame(&heartbeat(4, NmtState::Operational).unwrap()),
            None
        );
        assert_eq!(NmtState::from_byte(0x85), Some(NmtState::Operational));
        // Started but no heartbeat ever: lost after the timeout.
        c.start(100, 1000);
        assert_eq!(c.status(1100), HeartbeatStatus::Idle);
        assert_eq!(c.status(1101), HeartbeatStatus::Lost);
        assert_eq!(NmtState::from_byte(0x01), None);
        // A node guarding request: remote, DLC 1, no data byte.
        let guard = <Frame as embedded_can::Frame>::new_remote(
            embedded_can::StandardId::new(0x703).unwrap(),
            1,
        )
        .unwrap();
        assert_eq!(c.on_frame(&guard), None);
        let nmt_rtr = <Frame as embedded_can::Frame>::new_remote(
            embedded_can::StandardId::new(0).unwrap(),
            2,
        )
        .unwrap();
        assert_eq!(NmtCommand::parse(&nmt_rtr), None);
    }
}
