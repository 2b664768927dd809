//! The wire format: one JSON object per line each way (`docs/api.md`).
//!
//! A request line is `{"id": <optional u64>, "timeout_ms": <optional u64>,
//! "cmd": "<name>", ...args}`; `id` and `timeout_ms` are envelope fields,
//! taken out of the map while serde reads it, and the rest must be exactly
//! one [`Request`]. The line is deserialized into the typed [`Request`] in
//! one pass (no `serde_json::Value` in between). A reply echoes the `id` and
//! carries either `result` or `error`.

use std::fmt;
use std::io::{self, BufRead};

use serde::de::{self, DeserializeSeed, Deserializer, IntoDeserializer, MapAccess, Visitor};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::BackendError;
use crate::daemon::CommandError;

/// One client request (without its `id`). Unknown fields are refused.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Liveness check; never touches the loop.
    Ping {},
    /// The daemon's state ([`super::StatusView`]).
    Status {},
    /// Runtime statistics (loop timing, frame and error counters).
    Stats {},
    /// Start a grasp from idle, optionally overriding F_d [N] and D_pd [N·s].
    Grasp {
        /// F_d [N].
        #[serde(
            default,
            skip_serializing_if = "Option::is_none",
            deserialize_with = "de_f_d"
        )]
        f_d: Option<f64>,
        /// D_pd [N·s].
        #[serde(
            default,
            skip_serializing_if = "Option::is_none",
            deserialize_with = "de_d_pd"
        )]
        d_pd: Option<f64>,
    },
    /// Open the fingers, then idle.
    Release {},
    /// End the grasp and hold the fingers where they are.
    Stop {},
    /// Emergency stop: zero torque, latched until `clear`.
    Estop {},
    /// Clear a latched fault once its cause is gone.
    Clear {},
    /// Change the default F_d / D_pd (D_pd also applies to a running grasp).
    SetGains {
        /// F_d [N].
        #[serde(
            default,
            skip_serializing_if = "Option::is_none",
            deserialize_with = "de_f_d"
        )]
        f_d: Option<f64>,
        /// D_pd [N·s].
        #[serde(
            default,
            skip_serializing_if = "Option::is_none",
            deserialize_with = "de_d_pd"
        )]
        d_pd: Option<f64>,
    },
}

impl Request {
    /// The `cmd` name on the wire.
    pub fn name(&self) -> &'static str {
        match self {
            Request::Ping {} => "ping",
            Request::Status {} => "status",
            Request::Stats {} => "stats",
            Request::Grasp { .. } => "grasp",
            Request::Release {} => "release",
            Request::Stop {} => "stop",
            Request::Estop {} => "estop",
            Request::Clear {} => "clear",
            Request::SetGains { .. } => "set_gains",
        }
    }

    /// The request line (without the newline) with `id` attached.
    pub fn to_line(&self, id: Option<u64>) -> String {
        self.to_line_with(id, None)
    }

    /// The request line (without the newline) with `id` and `timeout_ms`
    /// attached.
    pub fn to_line_with(&self, id: Option<u64>, timeout_ms: Option<u64>) -> String {
        let mut v = serde_json::to_value(self).expect("a Request always serializes");
        if let Value::Object(m) = &mut v {
            if let Some(id) = id {
                m.insert("id".into(), id.into());
            }
            if let Some(t) = timeout_ms {
                m.insert("timeout_ms".into(), t.into());
            }
        }
        v.to_string()
    }

    /// Whether the loop executes it, so it honours `timeout_ms`: every
    /// command that changes state but the e-stop (which has no deadline).
    pub fn has_deadline(&self) -> bool {
        matches!(
            self,
            Request::Grasp { .. }
                | Request::Release {}
                | Request::Stop {}
                | Request::Clear {}
                | Request::SetGains { .. }
        )
    }
}

/// Machine-readable error class of a reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// Not JSON, not an object, not UTF-8, unknown `cmd`, unknown field or wrong type.
    BadRequest,
    /// The line exceeded `api.max_request_bytes`; the connection is closed.
    TooLarge,
    /// `api.max_clients` clients, or `api.max_clients_per_uid` of the
    /// peer's uid, are connected; the connection is closed.
    Busy,
    /// The peer's user is not allowed (SO_PEERCRED check); the connection is closed.
    Forbidden,
    /// Sensor and drive frames have not all arrived yet.
    NotReady,
    /// The command does not apply in the current state.
    WrongState,
    /// A parameter is outside its allowed range.
    OutOfRange,
    /// The controller could not start the grasp (e.g. no object in O-ToF range).
    StartFailed,
    /// `clear` refused: the fault's cause is still present.
    FaultPersists,
    /// The control loop did not answer in time.
    Timeout,
    /// The request's deadline passed before the loop took it: not executed.
    Expired,
    /// The daemon is shutting down.
    ShuttingDown,
    /// A kind this client does not know (a newer daemon).
    #[serde(other)]
    Unknown,
}

impl ErrorKind {
    /// The snake_case name on the wire.
    pub fn name(self) -> &'static str {
        match self {
            ErrorKind::BadRequest => "bad_request",
            ErrorKind::TooLarge => "too_large",
            ErrorKind::Busy => "busy",
            ErrorKind::Forbidden => "forbidden",
            ErrorKind::NotReady => "not_ready",
            ErrorKind::WrongState => "wrong_state",
            ErrorKind::OutOfRange => "out_of_range",
            ErrorKind::StartFailed => "start_failed",
            ErrorKind::FaultPersists => "fault_persists",
            ErrorKind::Timeout => "timeout",
            ErrorKind::Expired => "expired",
            ErrorKind::ShuttingDown => "shutting_down",
            ErrorKind::Unknown => "unknown",
        }
    }
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl From<&CommandError> for ErrorKind {
    fn from(e: &CommandError) -> Self {
        match e {
            CommandError::NotReady | CommandError::DriveNotReady { .. } => ErrorKind::NotReady,
            CommandError::WrongState { .. } => ErrorKind::WrongState,
            CommandError::OutOfRange { .. } | CommandError::Unstable { .. } => {
                ErrorKind::OutOfRange
            }
            CommandError::Start(_) | CommandError::NarrowObject { .. } => ErrorKind::StartFailed,
            CommandError::FaultPersists(_) => ErrorKind::FaultPersists,
        }
    }
}

impl From<&BackendError> for ErrorKind {
    fn from(e: &BackendError) -> Self {
        match e {
            BackendError::Rejected(c) => c.into(),
            BackendError::Timeout => ErrorKind::Timeout,
            BackendError::Expired => ErrorKind::Expired,
            BackendError::ShuttingDown => ErrorKind::ShuttingDown,
        }
    }
}

/// The `error` object of a failed reply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBody {
    /// Class.
    pub kind: ErrorKind,
    /// Human-readable reason.
    pub message: String,
}

/// One reply line: `ok` with `result`, or not `ok` with `error`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    /// The request's `id` (null if it had none or it could not be read).
    #[serde(default)]
    pub id: Option<u64>,
    /// Whether the request succeeded.
    pub ok: bool,
    /// The result when `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Value>,
    /// The error when not `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBody>,
}

impl Reply {
    /// A success.
    pub fn ok(id: Option<u64>, result: Value) -> Self {
        Self {
            id,
            ok: true,
            result: Some(result),
            error: None,
        }
    }

    /// A failure.
    pub fn err(id: Option<u64>, kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            id,
            ok: false,
            result: None,
            error: Some(ErrorBody {
                kind,
                message: message.into(),
            }),
        }
    }

    /// The reply line, newline included.
    pub fn to_line(&self) -> String {
        let mut s = serde_json::to_string(self).expect("a Reply always serializes");
        s.push('\n');
        s
    }
}

/// A request line that could not be turned into a [`Request`].
#[derive(Debug, Clone, PartialEq)]
pub struct BadRequest {
    /// The `id`, if it could be read.
    pub id: Option<u64>,
    /// What is wrong.
    pub message: String,
}

/// A request line read: the envelope fields and the request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parsed {
    /// `id`, echoed in the reply.
    pub id: Option<u64>,
    /// `timeout_ms`: how long the client waits for the reply to a command
    /// the loop executes ([`Request::has_deadline`]); the loop refuses it
    /// (`expired`) once that has passed since the line was read.
    pub timeout_ms: Option<u64>,
    /// The request.
    pub request: Request,
}

/// Parses one request line (UTF-8 checked, trailing whitespace allowed)
/// straight into a [`Request`]; the `id` is kept even when the rest is bad.
pub fn parse_request(line: &[u8]) -> Result<(Option<u64>, Request), BadRequest> {
    parse_request_line(line).map(|p| (p.id, p.request))
}

/// [`parse_request`] with every envelope field ([`Parsed`]).
pub fn parse_request_line(line: &[u8]) -> Result<Parsed, BadRequest> {
    let text = std::str::from_utf8(line).map_err(|e| BadRequest {
        id: None,
        message: format!("request is not valid UTF-8 (at byte {})", e.valid_up_to()),
    })?;
    let mut id = IdSlot::default();
    let mut de = serde_json::Deserializer::from_str(text);
    let parsed = Request::deserialize(Envelope {
        inner: &mut de,
        id: &mut id,
    })
    .and_then(|r| de.end().map(|()| r));
    match parsed {
        Ok(request) => Ok(Parsed {
            id: id.value,
            timeout_ms: id.timeout_ms,
            request,
        }),
        Err(e) => Err(BadRequest {
            // The error may have come before `id` was reached: read it alone.
            id: if id.seen { id.value } else { id_only(text) },
            message: match e.classify() {
                serde_json::error::Category::Syntax | serde_json::error::Category::Eof => {
                    format!("invalid JSON: {e}")
                }
                _ => format!("bad request: {e}"),
            },
        }),
    }
}

/// The `id` of a line whose request is bad (error path only).
fn id_only(text: &str) -> Option<u64> {
    #[derive(Deserialize)]
    struct IdOnly {
        #[serde(default, deserialize_with = "de_id")]
        id: Option<u64>,
    }
    serde_json::from_str::<IdOnly>(text).ok()?.id
}

/// The envelope fields found so far.
#[derive(Default)]
struct IdSlot {
    seen: bool,
    value: Option<u64>,
    timeout_seen: bool,
    timeout_ms: Option<u64>,
}

/// A deserializer that hands the request object to [`Request`]'s derived
/// (internally tagged) impl with the `id` and `timeout_ms` keys taken out
/// into an [`IdSlot`].
struct Envelope<'s, D> {
    inner: D,
    id: &'s mut IdSlot,
}

impl<'de, D: Deserializer<'de>> Deserializer<'de> for Envelope<'_, D> {
    type Error = D::Error;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, D::Error> {
        self.inner.deserialize_any(EnvelopeVisitor {
            inner: visitor,
            id: self.id,
        })
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf option unit unit_struct newtype_struct seq tuple
        tuple_struct map struct enum identifier ignored_any
    }
}

struct EnvelopeVisitor<'s, V> {
    inner: V,
    id: &'s mut IdSlot,
}

impl<'de, V: Visitor<'de>> Visitor<'de> for EnvelopeVisitor<'_, V> {
    type Value = V::Value;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a JSON object (the request)")
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<V::Value, A::Error> {
        self.inner.visit_map(WithoutId { map, id: self.id })
    }
}

/// The request's map minus its `id` and `timeout_ms` entries.
struct WithoutId<'s, A> {
    map: A,
    id: &'s mut IdSlot,
}

impl<'de, A: MapAccess<'de>> MapAccess<'de> for WithoutId<'_, A> {
    type Error = A::Error;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, A::Error> {
        loop {
            let Some(key) = self.map.next_key::<String>()? else {
                return Ok(None);
            };
            match key.as_str() {
                "id" => {
                    if self.id.seen {
                        return Err(de::Error::duplicate_field("id"));
                    }
                    self.id.seen = true;
                    self.id.value = self.map.next_value_seed(IdSeed)?;
                }
                "timeout_ms" => {
                    if self.id.timeout_seen {
                        return Err(de::Error::duplicate_field("timeout_ms"));
                    }
                    self.id.timeout_seen = true;
                    self.id.timeout_ms = self.map.next_value_seed(TimeoutSeed)?;
                }
                _ => return seed.deserialize(key.into_deserializer()).map(Some),
            }
        }
    }

    fn next_value_seed<S: DeserializeSeed<'de>>(&mut self, seed: S) -> Result<S::Value, A::Error> {
        self.map.next_value_seed(seed)
    }
}

/// `id`: an unsigned integer or null, named in the error.
struct IdSeed;

impl<'de> DeserializeSeed<'de> for IdSeed {
    type Value = Option<u64>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Option<u64>, D::Error> {
        de_id(d)
    }
}

/// `timeout_ms`: an unsigned integer or null, named in the error.
struct TimeoutSeed;

impl<'de> DeserializeSeed<'de> for TimeoutSeed {
    type Value = Option<u64>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Option<u64>, D::Error> {
        d.deserialize_any(NamedU64("`timeout_ms` as an unsigned integer [ms] or null"))
    }
}

fn de_id<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
    d.deserialize_any(NamedU64("`id` as an unsigned integer or null"))
}

/// An optional unsigned integer whose type error says what it is.
struct NamedU64(&'static str);

impl<'de> Visitor<'de> for NamedU64 {
    type Value = Option<u64>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.0)
    }
    fn visit_unit<E>(self) -> Result<Option<u64>, E> {
        Ok(None)
    }
    fn visit_none<E>(self) -> Result<Option<u64>, E> {
        Ok(None)
    }
    fn visit_u64<E>(self, v: u64) -> Result<Option<u64>, E> {
        Ok(Some(v))
    }
}

/// An optional number argument whose type error names it.
struct NamedNumber(&'static str);

impl<'de> Visitor<'de> for NamedNumber {
    type Value = Option<f64>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "`{}` as a number", self.0)
    }
    fn visit_unit<E>(self) -> Result<Option<f64>, E> {
        Ok(None)
    }
    fn visit_none<E>(self) -> Result<Option<f64>, E> {
        Ok(None)
    }
    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Option<f64>, D::Error> {
        d.deserialize_any(self)
    }
    fn visit_f64<E>(self, v: f64) -> Result<Option<f64>, E> {
        Ok(Some(v))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Option<f64>, E> {
        Ok(Some(v as f64))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Option<f64>, E> {
        Ok(Some(v as f64))
    }
}

fn de_f_d<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    d.deserialize_any(NamedNumber("f_d"))
}

fn de_d_pd<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    d.deserialize_any(NamedNumber("d_pd"))
}

/// The `result` of commands that change state: they take effect at the next
/// tick, so the reply only confirms acceptance.
pub fn accepted() -> Value {
    Value::Object(Map::new())
}

/// Outcome of [`read_line_bounded`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineRead {
    /// A complete line is in the buffer (newline stripped).
    Line,
    /// The peer closed; any unterminated partial line was discarded.
    Eof,
    /// More than `max` bytes before a newline; the rest was not read.
    TooLong,
}

/// Reads one `\n`-terminated line into `buf` (cleared first), never holding
/// more than `max` bytes plus one read chunk.
pub fn read_line_bounded(
    r: &mut impl BufRead,
    buf: &mut Vec<u8>,
    max: usize,
) -> io::Result<LineRead> {
    read_line_bounded_with(r, buf, max, |_| Ok(()))
}

/// [`read_line_bounded`] that calls `before_fill(started)` before every
/// refill of `r` (`started`: the line has at least one byte), so the caller
/// can set the socket's timeout to what is left of its deadlines or fail
/// with `TimedOut`.
pub fn read_line_bounded_with(
    r: &mut impl BufRead,
    buf: &mut Vec<u8>,
    max: usize,
    mut before_fill: impl FnMut(bool) -> io::Result<()>,
) -> io::Result<LineRead> {
    buf.clear();
    loop {
        before_fill(!buf.is_empty())?;
        let chunk = match r.fill_buf() {
            Ok(c) => c,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if chunk.is_empty() {
            return Ok(LineRead::Eof);
        }
        let (take, done) = match chunk.iter().position(|&b| b == b'\n') {
            Some(i) => (i, true),
            None => (chunk.len(), false),
        };
        if buf.len() + take > max {
            return Ok(LineRead::TooLong);
        }
        buf.extend_from_slice(&chunk[..take]);
        r.consume(take + usize::from(done));
        if done {
            if buf.last() == Some(&b'\r') {
                buf.pop();
            }
            return Ok(LineRead::Line);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kind_of(line: &str) -> String {
        parse_request(line.as_bytes()).unwrap_err().message
    }

    #[test]
    fn parses_commands_with_and_without_id() {
        assert_eq!(
            parse_request(br#"{"cmd":"ping"}"#).unwrap(),
            (None, Request::Ping {})
        );
        assert_eq!(
            parse_request(br#"{"id":7,"cmd":"grasp","f_d":2.5}"#).unwrap(),
            (
                Some(7),
                Request::Grasp {
                    f_d: Some(2.5),
                    d_pd: None
                }
            )
        );
        assert_eq!(
            parse_request(br#"{"cmd":"set_gains","d_pd":900}"#)
                .unwrap()
                .1,
            Request::SetGains {
                f_d: None,
                d_pd: Some(900.0)
            }
        );
    }

    #[test]
    fn names_the_problem() {
        assert!(kind_of(r#"{"cmd":"fly"}"#).contains("unknown variant `fly`"));
        assert!(kind_of(r#"{"cmd":"ping","x":1}"#).contains("unknown field `x`"));
        assert!(kind_of(r#"{"cmd":"grasp","f_d":"a"}"#).contains("invalid type"));
        assert!(kind_of(r#"{"id":1}"#).contains("missing field `cmd`"));
        assert!(kind_of(r#"{"id":-1,"cmd":"ping"}"#).contains("`id`"));
        assert!(kind_of("[1]").contains("object"));
        assert!(kind_of("{").contains("invalid JSON"));
        assert!(parse_request(b"{\"cmd\":\"p\xffng\"}")
            .unwrap_err()
            .message
            .contains("UTF-8"));
        assert_eq!(
            parse_request(br#"{"id":3,"cmd":"fly"}"#).unwrap_err().id,
            Some(3)
        );
        // The id is found also after the error and in any key order.
        assert_eq!(
            parse_request(br#"{"cmd":"fly","id":4}"#).unwrap_err().id,
            Some(4)
        );
        assert_eq!(
            parse_request(br#"{"f_d":1,"cmd":"grasp","id":5}"#).unwrap(),
            (
                Some(5),
                Request::Grasp {
                    f_d: Some(1.0),
                    d_pd: None
                }
            )
        );
        assert!(kind_of(r#"{"cmd":"grasp","d_pd":"a"}"#).contains("`d_pd`"));
        assert!(kind_of(r#"{"id":1,"id":2,"cmd":"ping"}"#).contains("duplicate field `id`"));
        assert!(kind_of(r#"{"cmd":"ping"} x"#).contains("invalid JSON"));
        assert_eq!(
            parse_request(br#"{"id":null,"cmd":"grasp","f_d":null}"#).unwrap(),
            (
                None,
                Request::Grasp {
                    f_d: None,
                    d_pd: None
                }
            )
        );
    }

    #[test]
    fn timeout_ms_is_an_envelope_field() {
        let p = parse_request_line(br#"{"timeout_ms":250,"cmd":"stop","id":2}"#).unwrap();
        assert_eq!(
            p,
            Parsed {
                id: Some(2),
                timeout_ms: Some(250),
                request: Request::Stop {}
            }
        );
        assert_eq!(
            parse_request_line(br#"{"cmd":"ping"}"#).unwrap().timeout_ms,
            None
        );
        assert!(kind_of(r#"{"cmd":"stop","timeout_ms":1.5}"#).contains("`timeout_ms`"));
        assert!(kind_of(r#"{"cmd":"stop","timeout_ms":1,"timeout_ms":2}"#)
            .contains("duplicate field `timeout_ms`"));
        let line = Request::Clear {}.to_line_with(Some(3), Some(40));
        let p = parse_request_line(line.as_bytes()).unwrap();
        assert_eq!((p.id, p.timeout_ms), (Some(3), Some(40)));
        assert!(Request::Clear {}.has_deadline());
        assert!(!Request::Estop {}.has_deadline() && !Request::Status {}.has_deadline());
    }

    #[test]
    fn request_round_trips_through_its_line() {
        for r in [
            Request::Ping {},
            Request::Estop {},
            Request::Grasp {
                f_d: Some(1.0),
                d_pd: None,
            },
        ] {
            assert_eq!(
                parse_request(r.to_line(Some(9)).as_bytes()).unwrap(),
                (Some(9), r)
            );
        }
    }

    #[test]
    fn bounded_reader_splits_limits_and_discards_partial() {
        let mut r = io::BufReader::with_capacity(4, &b"ab\r\n\nabcdef\nxy"[..]);
        let mut buf = Vec::new();
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 5).unwrap(),
            LineRead::Line
        );
        assert_eq!(buf, b"ab");
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 5).unwrap(),
            LineRead::Line
        );
        assert!(buf.is_empty());
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 5).unwrap(),
            LineRead::TooLong
        );
        let mut r = io::BufReader::new(&b"xy"[..]);
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 5).unwrap(),
            LineRead::Eof
        );
    }
}
