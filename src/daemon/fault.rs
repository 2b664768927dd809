//! Fault codes: what the supervisor detected. Sent in `DaemonStatus.FaultCode`,
//! reported by the API, listed with cause and remedy in `docs/faults.md`.

use serde::Serialize;

/// A latched fault. The discriminant is the code on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum FaultCode {
    /// No fingertip sensor frame within `can.sensor_timeout_ms`.
    SensorTimeout = 1,
    /// No drive feedback frame within `can.feedback_timeout_ms`.
    FeedbackTimeout = 2,
    /// The CAN controller went bus-off.
    BusOff = 3,
    /// More than `safety.e2e_error_threshold` bad frames in one window.
    E2eErrors = 4,
    /// A finger left its travel limits.
    TravelLimit = 5,
    /// A non-finite value appeared in the control path, or a command the bus cannot carry.
    NonFinite = 6,
    /// A drive reported a fault, overcurrent or its command watchdog.
    DriveFault = 7,
    /// A sensor reported an internal fault.
    SensorFault = 8,
    /// Emergency stop requested by a client.
    EStop = 9,
    /// A sensor's readings contradict the other measurements (stuck or
    /// drifting: `control::plausibility`), or a reading was implausible for
    /// longer than `control.plausibility.max_hold_ms` during a grasp.
    SensorImplausible = 10,
}

impl FaultCode {
    /// All codes, in order.
    pub const ALL: [FaultCode; 10] = [
        FaultCode::SensorTimeout,
        FaultCode::FeedbackTimeout,
        FaultCode::BusOff,
        FaultCode::E2eErrors,
        FaultCode::TravelLimit,
        FaultCode::NonFinite,
        FaultCode::DriveFault,
        FaultCode::SensorFault,
        FaultCode::EStop,
        FaultCode::SensorImplausible,
    ];

    /// The code on the bus.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The fault with bus code `code`, if any (0 is "no fault").
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.code() == code)
    }

    /// Index into per-code counters.
    pub fn index(self) -> usize {
        self as usize - 1
    }

    /// Short machine name.
    pub fn name(self) -> &'static str {
        match self {
            FaultCode::SensorTimeout => "sensor_timeout",
            FaultCode::FeedbackTimeout => "feedback_timeout",
            FaultCode::BusOff => "bus_off",
            FaultCode::E2eErrors => "e2e_errors",
            FaultCode::TravelLimit => "travel_limit",
            FaultCode::NonFinite => "non_finite",
            FaultCode::DriveFault => "drive_fault",
            FaultCode::SensorFault => "sensor_fault",
            FaultCode::EStop => "estop",
            FaultCode::SensorImplausible => "sensor_implausible",
        }
    }
}

/// A fault with where and when it happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Fault {
    /// What.
    pub code: FaultCode,
    /// Finger index (0, 1) where it applies.
    pub finger: Option<u8>,
    /// Loop time of detection [ns].
    pub at_ns: u64,
}
