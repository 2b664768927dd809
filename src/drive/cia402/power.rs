//! The CiA 402 power state machine (CiA 402-2 §8.1.3 / IEC 61800-7-201):
//! statusword decoding, controlword commands, and the master's side, which
//! commands one transition per cycle and supervises each with a timeout.

/// Controlword commands (bits 0–3 and 7; halt bit 8 always clear).
pub mod cw {
    /// Shutdown: → Ready to switch on (transitions 2, 6, 8).
    pub const SHUTDOWN: u16 = 0x0006;
    /// Switch on: → Switched on (transition 3); also "disable operation" (5).
    pub const SWITCH_ON: u16 = 0x0007;
    /// Enable operation: → Operation enabled (transition 4; 3+4 from RTSO).
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Disable voltage: → Switch on disabled (7, 9, 10, 12).
    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    /// Quick stop: → Quick stop active (11).
    pub const QUICK_STOP: u16 = 0x0002;
    /// Fault reset (rising edge of bit 7): Fault → Switch on disabled (15).
    pub const FAULT_RESET: u16 = 0x0080;
    /// Halt (bit 8).
    pub const HALT: u16 = 0x0100;
}

/// Statusword bits used here.
pub mod sw {
    /// Ready to switch on.
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    /// Switched on.
    pub const SWITCHED_ON: u16 = 1 << 1;
    /// Operation enabled.
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    /// Fault.
    pub const FAULT: u16 = 1 << 3;
    /// Voltage enabled (DC bus present).
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Quick stop (active low).
    pub const QUICK_STOP: u16 = 1 << 5;
    /// Switch on disabled.
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    /// Warning.
    pub const WARNING: u16 = 1 << 7;
    /// Remote (controlword processed).
    pub const REMOTE: u16 = 1 << 9;
}

/// A CiA 402 power state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PowerState {
    /// Not ready to switch on (drive initialising).
    NotReadyToSwitchOn,
    /// Switch on disabled.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on.
    SwitchedOn,
    /// Operation enabled.
    OperationEnabled,
    /// Quick stop active.
    QuickStopActive,
    /// Fault reaction active.
    FaultReactionActive,
    /// Fault.
    Fault,
    /// A bit pattern the profile does not define.
    Unknown,
}

impl PowerState {
    /// Decode the statusword (CiA 402 Table 30).
    pub fn from_statusword(s: u16) -> Self {
        match (s & 0x4F, s & 0x6F) {
            (0x00, _) => PowerState::NotReadyToSwitchOn,
            (0x40, _) => PowerState::SwitchOnDisabled,
            (0x0F, _) => PowerState::FaultReactionActive,
            (0x08, _) => PowerState::Fault,
            (_, 0x21) => PowerState::ReadyToSwitchOn,
            (_, 0x23) => PowerState::SwitchedOn,
            (_, 0x27) => PowerState::OperationEnabled,
            (_, 0x07) => PowerState::QuickStopActive,
            _ => PowerState::Unknown,
        }
    }

    /// A statusword for this state (the simulated drive's side), with the
    /// voltage-enabled bit as given.
    pub fn statusword(self, voltage: bool) -> u16 {
        let base = match self {
            PowerState::NotReadyToSwitchOn => 0x0000,
            PowerState::SwitchOnDisabled => 0x0040,
            PowerState::ReadyToSwitchOn => 0x0021,
            PowerState::SwitchedOn => 0x0023,
            PowerState::OperationEnabled => 0x0027,
            PowerState::QuickStopActive => 0x0007,
            PowerState::FaultReactionActive => 0x000F,
            PowerState::Fault => 0x0008,
            PowerState::Unknown => 0x0000,
        };
        // Quick stop bit (5) is set in every state but quick stop active
        // and the ones whose pattern fixes it.
        let qs = match self {
            PowerState::ReadyToSwitchOn
            | PowerState::SwitchedOn
            | PowerState::OperationEnabled
            | PowerState::QuickStopActive => 0,
            _ => sw::QUICK_STOP,
        };
        base | qs | sw::REMOTE | if voltage { sw::VOLTAGE_ENABLED } else { 0 }
    }
}

/// What the master wants the power stage to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PowerTarget {
    /// Operation enabled.
    Enabled,
    /// Ready to switch on (power stage off, drive ready).
    Disabled,
    /// Quick stop, then power off.
    QuickStop,
}

/// One hop of the master towards a [`PowerTarget`]: the CiA 402
/// transition it commands (CiA 402-2 Figure 6, numbered as there) and its
/// controlword; `transition: None` is a hold (at the target already, or in
/// a state the drive leaves by itself: 0, 1, 13, 14).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hop {
    /// The spec's transition number, `None` for a hold.
    pub transition: Option<u8>,
    /// Controlword to send ([`cw`]).
    pub controlword: u16,
}

const fn go(transition: u8, controlword: u16) -> Hop {
    Hop {
        transition: Some(transition),
        controlword,
    }
}

const fn hold(controlword: u16) -> Hop {
    Hop {
        transition: None,
        controlword,
    }
}

/// Fault reset, rising edge of bit 7: Fault → Switch on disabled (15).
/// Not in [`TRANSITIONS`]: [`PowerMachine`] runs it as an edge held over
/// several cycles when asked to ([`PowerMachine::request_fault_reset`]).
pub const FAULT_RESET_HOP: Hop = go(15, cw::FAULT_RESET);

/// The power machine as one table: state × target → the one hop towards
/// the target, one transition per cycle (like ros2_canopen's
/// `command.cpp`). Targets in the order `Enabled`, `Disabled`, `QuickStop`.
///
/// - Enabled walks 2 → 3 → 4; a quick stop active goes out through 12
///   rather than back through 16, so a stop is never undone by itself.
/// - Disabled ends in Ready to switch on (2, 6, 8, 12).
/// - QuickStop is 11 from Operation enabled; from a state with the power
///   stage off it disables voltage (7, 10) rather than switching on.
/// - Fault, fault reaction, not ready and undefined patterns are held with
///   Disable voltage: the drive leaves them by itself or by a fault reset.
#[rustfmt::skip]
pub const TRANSITIONS: [(PowerState, [Hop; 3]); 9] = {
    use cw::*;
    use PowerState as S;
    [
        //                     Enabled                  Disabled               QuickStop
        (S::NotReadyToSwitchOn, [hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE)]),
        (S::SwitchOnDisabled, [go(2, SHUTDOWN), go(2, SHUTDOWN), hold(DISABLE_VOLTAGE)]),
        (S::ReadyToSwitchOn, [go(3, SWITCH_ON), hold(SHUTDOWN), go(7, DISABLE_VOLTAGE)]),
        (S::SwitchedOn, [go(4, ENABLE_OPERATION), go(6, SHUTDOWN), go(10, DISABLE_VOLTAGE)]),
        (S::OperationEnabled, [hold(ENABLE_OPERATION), go(8, SHUTDOWN), go(11, QUICK_STOP)]),
        (S::QuickStopActive, [go(12, DISABLE_VOLTAGE), go(12, DISABLE_VOLTAGE), hold(QUICK_STOP)]),
        (S::FaultReactionActive, [hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE)]),
        (S::Fault, [hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE)]),
        (S::Unknown, [hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE), hold(DISABLE_VOLTAGE)]),
    ]
};

/// The row of [`TRANSITIONS`] for `state` and `target`.
pub fn hop(state: PowerState, target: PowerTarget) -> Hop {
    let col = match target {
        PowerTarget::Enabled => 0,
        PowerTarget::Disabled => 1,
        PowerTarget::QuickStop => 2,
    };
    // Every state has its row; the fallback is the table's own hold.
    TRANSITIONS
        .iter()
        .find(|(s, _)| *s == state)
        .map_or(hold(cw::DISABLE_VOLTAGE), |(_, hops)| hops[col])
}

/// One cycle's output of the power machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PowerStep {
    /// Controlword to send.
    pub controlword: u16,
    /// The commanded transition has not happened within its timeout (STO
    /// low, DC bus off, …); still being retried.
    pub stuck: bool,
}

/// The master's side of the power state machine: one transition per cycle,
/// each with a timeout after which it reports `stuck` and keeps trying.
#[derive(Debug, Clone, Copy)]
pub struct PowerMachine {
    timeout_ns: u64,
    /// (state the transition starts from, controlword, since)
    pending: Option<(PowerState, u16, u64)>,
    stuck: bool,
    reset: Reset,
}

/// The fault reset's progress (transition 15 as an edge of bit 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reset {
    Idle,
    /// Asked for: bit 7 low goes out first.
    Requested,
    /// Bit 7 high, held since this time [ns].
    Held {
        since_ns: u64,
    },
}

impl PowerMachine {
    /// A machine whose transitions time out after `timeout_ns`.
    pub fn new(timeout_ns: u64) -> Self {
        Self {
            timeout_ns,
            pending: None,
            stuck: false,
            reset: Reset::Idle,
        }
    }

    /// Start a fault reset: a 0 → 1 edge of bit 7 over two cycles, bit 7
    /// then held high while the drive stays in Fault, for at most the
    /// transition timeout. Held, not pulsed: a drive applies the RPDO at
    /// SYNC, and one that falls behind by a cycle keeps only the newer of
    /// two RPDOs, so a one-cycle pulse can be missed. A new request during a
    /// reset starts a new edge.
    pub fn request_fault_reset(&mut self) {
        self.reset = Reset::Requested;
    }

    /// The first instant at which the pending transition's timeout (it
    /// reports `stuck` then) or the held fault reset's runs out.
    pub fn next_deadline(&self) -> Option<u64> {
        let after = |since: u64| since.saturating_add(self.timeout_ns).saturating_add(1);
        let transition = self.pending.map(|(_, _, since)| after(since));
        let reset = match self.reset {
            Reset::Held { since_ns } => Some(after(since_ns)),
            Reset::Idle | Reset::Requested => None,
        };
        transition.into_iter().chain(reset).min()
    }

    /// A fault reset is in progress.
    pub fn resetting(&self) -> bool {
        self.reset != Reset::Idle
    }

    /// One cycle: the drive's current state and the target → controlword.
    pub fn step(&mut self, now_ns: u64, state: PowerState, target: PowerTarget) -> PowerStep {
        use PowerState as S;
        if state == S::Fault && self.resetting() {
            let cw = match self.reset {
                Reset::Requested => {
                    self.reset = Reset::Held { since_ns: now_ns };
                    cw::DISABLE_VOLTAGE
                }
                Reset::Held { since_ns } if now_ns.saturating_sub(since_ns) > self.timeout_ns => {
                    // The drive stayed in Fault (its cause persists): give up.
                    self.reset = Reset::Idle;
                    cw::DISABLE_VOLTAGE
                }
                Reset::Held { .. } | Reset::Idle => FAULT_RESET_HOP.controlword,
            };
            return PowerStep {
                controlword: cw,
                stuck: false,
            };
        }
        if state != S::Fault {
            self.reset = Reset::Idle;
        }
        let hop = hop(state, target);
        let cw = hop.controlword;
        if hop.transition.is_none() {
            self.pending = None;
            self.stuck = false;
        } else {
            match self.pending {
                Some((from, c, since)) if from == state && c == cw => {
                    if now_ns.saturating_sub(since) > self.timeout_ns {
                        // Report it and start the next timeout window: keep trying.
                        self.stuck = true;
                        self.pending = Some((state, cw, now_ns));
                    }
                }
                _ => {
                    // A new transition (the last one happened): not stuck any more.
                    if self.pending.is_some_and(|(from, _, _)| from != state) {
                        self.stuck = false;
                    }
                    self.pending = Some((state, cw, now_ns));
                }
            }
        }
        PowerStep {
            controlword: cw,
            stuck: self.stuck,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CiA 402-2 Figure 6 (IEC 61800-7-201), as the Python `canopen`
    /// package's `profiles/p402.py` `TRANSITIONTABLE` writes it: transition
    /// number → (from, to, controlword). An independent copy of the
    /// standard, not derived from [`TRANSITIONS`].
    const SPEC: [(u8, PowerState, PowerState, u16); 14] = {
        use PowerState::*;
        [
            (2, SwitchOnDisabled, ReadyToSwitchOn, 0x0006),
            (3, ReadyToSwitchOn, SwitchedOn, 0x0007),
            (4, SwitchedOn, OperationEnabled, 0x000F),
            (5, OperationEnabled, SwitchedOn, 0x0007),
            (6, SwitchedOn, ReadyToSwitchOn, 0x0006),
            (7, ReadyToSwitchOn, SwitchOnDisabled, 0x0000),
            (8, OperationEnabled, ReadyToSwitchOn, 0x0006),
            (9, OperationEnabled, SwitchOnDisabled, 0x0000),
            (10, SwitchedOn, SwitchOnDisabled, 0x0000),
            (11, OperationEnabled, QuickStopActive, 0x0002),
            (12, QuickStopActive, SwitchOnDisabled, 0x0000),
            (15, Fault, SwitchOnDisabled, 0x0080),
            (16, QuickStopActive, OperationEnabled, 0x000F),
            // 0, 1, 13, 14 are the drive's own: no controlword.
            (14, FaultReactionActive, Fault, 0x0000),
        ]
    };

    fn spec(n: u8) -> (PowerState, PowerState, u16) {
        let (_, from, to, cw) = SPEC.iter().find(|r| r.0 == n).copied().unwrap();
        (from, to, cw)
    }

    #[test]
    fn every_row_is_the_standards_transition_from_its_state() {
        let targets = [
            PowerTarget::Enabled,
            PowerTarget::Disabled,
            PowerTarget::QuickStop,
        ];
        let mut seen = 0;
        for (state, hops) in TRANSITIONS {
            for (target, h) in targets.into_iter().zip(hops) {
                assert_eq!(hop(state, target), h);
                let Some(n) = h.transition else { continue };
                seen += 1;
                let (from, to, bits) = spec(n);
                assert_eq!(from, state, "{state:?} → {target:?}: transition {n}");
                assert_eq!(
                    h.controlword, bits,
                    "{state:?} → {target:?}: transition {n}"
                );
                // The transition leads towards the target: from where it
                // ends, the walk goes on or holds, never straight back.
                let next = hop(to, target);
                if let Some(m) = next.transition {
                    assert_ne!(
                        spec(m).1,
                        state,
                        "{state:?} → {target:?}: {n} then {m} loops"
                    );
                }
            }
        }
        assert_eq!(seen, 11);
        let (from, _, bits) = spec(15);
        assert_eq!(
            (from, FAULT_RESET_HOP.controlword),
            (PowerState::Fault, bits)
        );
        // Where the walk ends is the target's state.
        for (state, target) in [
            (PowerState::OperationEnabled, PowerTarget::Enabled),
            (PowerState::ReadyToSwitchOn, PowerTarget::Disabled),
            (PowerState::QuickStopActive, PowerTarget::QuickStop),
        ] {
            assert_eq!(hop(state, target).transition, None, "{state:?}");
        }
    }

    #[test]
    fn statusword_patterns_round_trip() {
        use PowerState::*;
        for s in [
            NotReadyToSwitchOn,
            SwitchOnDisabled,
            ReadyToSwitchOn,
            SwitchedOn,
            OperationEnabled,
            QuickStopActive,
            FaultReactionActive,
            Fault,
        ] {
            for v in [false, true] {
                assert_eq!(PowerState::from_statusword(s.statusword(v)), s, "{s:?}");
            }
        }
        // EPOS4 "operation enabled" with warning and target reached bits.
        assert_eq!(PowerState::from_statusword(0x04B7), OperationEnabled);
        assert_eq!(PowerState::from_statusword(0x0001), Unknown);
    }

    #[test]
    fn enable_walks_one_transition_per_cycle() {
        let mut m = PowerMachine::new(10);
        use PowerState::*;
        assert_eq!(
            m.step(0, SwitchOnDisabled, PowerTarget::Enabled)
                .controlword,
            cw::SHUTDOWN
        );
        assert_eq!(
            m.step(1, ReadyToSwitchOn, PowerTarget::Enabled).controlword,
            cw::SWITCH_ON
        );
        assert_eq!(
            m.step(2, SwitchedOn, PowerTarget::Enabled).controlword,
            cw::ENABLE_OPERATION
        );
        let s = m.step(3, OperationEnabled, PowerTarget::Enabled);
        assert_eq!((s.controlword, s.stuck), (cw::ENABLE_OPERATION, false));
        assert_eq!(
            m.step(4, OperationEnabled, PowerTarget::QuickStop)
                .controlword,
            cw::QUICK_STOP
        );
        assert_eq!(
            m.step(5, OperationEnabled, PowerTarget::Disabled)
                .controlword,
            cw::SHUTDOWN
        );
    }

    #[test]
    fn a_stuck_transition_is_reported_and_retried() {
        let mut m = PowerMachine::new(10);
        use PowerState::*;
        m.step(0, ReadyToSwitchOn, PowerTarget::Enabled);
        // Transition 3 pending since 0: its timeout runs out at 11.
        assert_eq!(m.next_deadline(), Some(11));
        assert!(!m.step(10, ReadyToSwitchOn, PowerTarget::Enabled).stuck);
        let s = m.step(11, ReadyToSwitchOn, PowerTarget::Enabled);
        assert_eq!((s.controlword, s.stuck), (cw::SWITCH_ON, true));
        // Retried: the next window ends at 22.
        assert_eq!(m.next_deadline(), Some(22));
        // STO released: the transition happens, stuck clears.
        assert!(!m.step(12, SwitchedOn, PowerTarget::Enabled).stuck);
    }

    #[test]
    fn fault_reset_is_an_edge_held_until_the_drive_leaves_fault_or_times_out() {
        let mut m = PowerMachine::new(10);
        use PowerState::*;
        assert_eq!(
            m.step(0, Fault, PowerTarget::Enabled).controlword,
            cw::DISABLE_VOLTAGE
        );
        m.request_fault_reset();
        assert_eq!(
            m.step(1, Fault, PowerTarget::Enabled).controlword,
            cw::DISABLE_VOLTAGE
        );
        // High from t = 2 on, held while the drive is in Fault ...
        for t in 2..=11 {
            assert_eq!(
                m.step(t, Fault, PowerTarget::Enabled).controlword,
                cw::FAULT_RESET,
                "t = {t}"
            );
            assert!(m.resetting());
        }
        // ... for at most the timeout.
        assert_eq!(
            m.step(12, Fault, PowerTarget::Enabled).controlword,
            cw::DISABLE_VOLTAGE
        );
        assert!(!m.resetting());
        // A new request: a new edge; the drive leaves Fault: done.
        m.request_fault_reset();
        assert_eq!(
            m.step(14, Fault, PowerTarget::Enabled).controlword,
            cw::DISABLE_VOLTAGE
        );
        assert_eq!(
            m.step(15, Fault, PowerTarget::Enabled).controlword,
            cw::FAULT_RESET
        );
        m.request_fault_reset();
        assert_eq!(
            m.step(16, Fault, PowerTarget::Enabled).controlword,
            cw::DISABLE_VOLTAGE,
            "a request while held starts a new edge"
        );
        assert_eq!(
            m.step(17, Fault, PowerTarget::Enabled).controlword,
            cw::FAULT_RESET
        );
        assert_eq!(
            m.step(18, SwitchOnDisabled, PowerTarget::Enabled)
                .controlword,
            cw::SHUTDOWN
        );
        assert!(!m.resetting());
    }
}
