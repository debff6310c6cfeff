//! The wire protocol: one JSON object per line, both ways.
//!
//! Parsing is hand-rolled over `serde_json::Value` so that every error names the command and the
//! field (`move_tip.position_mm: expected an array of 3 numbers, got 2`) and unknown fields are
//! refused. See the module documentation of [`crate::server`] for the shapes.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::control::vocabulary::{Command, Jog, MoveJoints, MoveTip};

/// Machine-readable error class of an error reply (`error.code`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The line is not valid UTF-8.
    BadUtf8,
    /// The line is not a JSON object.
    BadJson,
    /// The line is longer than `server.max_line_bytes`.
    LineTooLong,
    /// The request has no `id`.
    MissingId,
    /// The `id` is not a string, number or boolean.
    BadId,
    /// No `cmd`, or not a string.
    MissingCmd,
    /// `cmd` names no command.
    UnknownCommand,
    /// A required field is absent.
    MissingField,
    /// A field has the wrong type, length or value.
    BadField,
    /// A field the command does not know.
    UnknownField,
    /// TCP connections must send `auth` first.
    AuthRequired,
    /// The token does not match.
    AuthFailed,
    /// The controller refused the command (unreachable target, unsafe path, ...).
    Refused,
    /// The command is not possible in the current mode (e.g. `move_tip` while disabled).
    InvalidState,
    /// The controller is faulted.
    Fault,
    /// Too many connections.
    Busy,
    /// A bug or an unexpected failure inside the daemon.
    Internal,
}

/// The `error` object of an error reply.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{code:?}: {message}")]
pub struct ReplyError {
    /// Error class.
    pub code: ErrorCode,
    /// What went wrong, naming the command, field or state.
    pub message: String,
}

impl ReplyError {
    /// An error of the given class.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ReplyError {
            code,
            message: message.into(),
        }
    }
    /// The controller refuses (unreachable, unsafe).
    pub fn refused(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Refused, message)
    }
    /// Not possible in the current mode.
    pub fn invalid_state(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::InvalidState, message)
    }
    /// The controller is faulted.
    pub fn fault(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Fault, message)
    }
    /// Unexpected failure.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Internal, message)
    }
}

/// A reply line: `{"id":..,"ok":true,"result":{..}}` or `{"id":..,"ok":false,"error":{..}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    /// The request's `id`, or `null` when it could not be read.
    pub id: Value,
    /// Whether the command succeeded.
    pub ok: bool,
    /// The result, when `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Value>,
    /// The error, when not `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ReplyError>,
    /// Something the operator must know whatever they asked (the recording has failed), on
    /// every reply until acknowledged with `ack_recording`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warning: Option<String>,
}

impl Reply {
    /// A success reply.
    pub fn ok(id: Value, result: Value) -> Self {
        Reply {
            id,
            ok: true,
            result: Some(result),
            error: None,
            warning: None,
        }
    }
    /// An error reply.
    pub fn err(id: Value, error: ReplyError) -> Self {
        Reply {
            id,
            ok: false,
            result: None,
            error: Some(error),
            warning: None,
        }
    }
    /// The line to send, with its newline.
    pub fn to_line(&self) -> Vec<u8> {
        let mut line = serde_json::to_vec(self).unwrap_or_else(|_| {
            br#"{"id":null,"ok":false,"error":{"code":"internal","message":"reply not encodable"}}"#
                .to_vec()
        });
        line.push(b'\n');
        line
    }
}

/// A parsed request.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// `auth` (TCP): present the token.
    Auth {
        /// The token.
        token: String,
    },
    /// `status`: the latest snapshot.
    Status,
    /// `subscribe`: stream `state` events at `rate_hz`.
    Subscribe {
        /// Events per second.
        rate_hz: f64,
    },
    /// `unsubscribe`: stop the stream.
    Unsubscribe,
    /// `ack_recording`: the operator has seen that the recording failed; replies stop warning.
    AckRecording,
    /// A command for the controller.
    Command(Command),
}

/// `subscribe.rate_hz` when the field is absent.
pub const DEFAULT_SUBSCRIBE_HZ: f64 = 10.0;
/// Slowest `subscribe.rate_hz`: one event every 100 s (slower would not fit a timer period).
pub const MIN_SUBSCRIBE_HZ: f64 = 0.01;

/// Every command name the server accepts, for `unknown_command` messages.
pub const COMMAND_NAMES: &[&str] = &[
    "auth",
    "status",
    "enable",
    "disable",
    "home",
    "move_tip",
    "move_joints",
    "jog",
    "stop",
    "estop",
    "reset_fault",
    "subscribe",
    "unsubscribe",
    "mark",
    "ack_recording",
];

/// A request that failed to parse: the id to echo (`null` if unknown) and the error.
#[derive(Debug, Clone, PartialEq)]
pub struct ParseFailure {
    /// The id to echo.
    pub id: Value,
    /// What is wrong.
    pub error: ReplyError,
}

/// Limits the parser checks that depend on the robot and the configuration.
#[derive(Debug, Clone, Copy)]
pub struct ParseLimits {
    /// Length of joint arrays.
    pub tube_count: usize,
    /// Highest `subscribe.rate_hz`.
    pub max_subscribe_hz: f64,
}

/// Parses one line (without its newline) into the id and the request.
pub fn parse_request(line: &[u8], limits: ParseLimits) -> Result<(Value, Request), ParseFailure> {
    let fail = |id: Value, code, message: String| ParseFailure {
        id,
        error: ReplyError::new(code, message),
    };
    let text = std::str::from_utf8(line).map_err(|e| {
        fail(
            Value::Null,
            ErrorCode::BadUtf8,
            format!(
                "request is not valid UTF-8 (invalid byte at offset {})",
                e.valid_up_to()
            ),
        )
    })?;
    let value: Value = serde_json::from_str(text).map_err(|e| {
        fail(
            Value::Null,
            ErrorCode::BadJson,
            format!("request is not JSON: {e}"),
        )
    })?;
    let Value::Object(mut map) = value else {
        return Err(fail(
            Value::Null,
            ErrorCode::BadJson,
            format!("request must be a JSON object, got {}", type_name(&value)),
        ));
    };
    let id = match map.remove("id") {
        None | Some(Value::Null) => {
            return Err(fail(
                Value::Null,
                ErrorCode::MissingId,
                "request has no \"id\" (any string, number or boolean, echoed in the reply)".into(),
            ))
        }
        Some(v @ (Value::String(_) | Value::Number(_) | Value::Bool(_))) => v,
        Some(other) => {
            return Err(fail(
                Value::Null,
                ErrorCode::BadId,
                format!(
                    "\"id\" must be a string, number or boolean, got {}",
                    type_name(&other)
                ),
            ))
        }
    };
    let cmd = match map.remove("cmd") {
        Some(Value::String(s)) => s,
        None => {
            return Err(fail(
                id,
                ErrorCode::MissingCmd,
                "request has no \"cmd\"".into(),
            ))
        }
        Some(other) => {
            return Err(fail(
                id,
                ErrorCode::MissingCmd,
                format!("\"cmd\" must be a string, got {}", type_name(&other)),
            ))
        }
    };
    match parse_command(&cmd, map, limits) {
        Ok(request) => Ok((id, request)),
        Err(error) => Err(ParseFailure { id, error }),
    }
}

fn parse_command(
    cmd: &str,
    map: Map<String, Value>,
    limits: ParseLimits,
) -> Result<Request, ReplyError> {
    let n = limits.tube_count;
    let no_fields = |name: &'static str, map: Map<String, Value>, request: Request| {
        Fields::new(name, map, &[])?;
        Ok(request)
    };
    match cmd {
        "status" => no_fields("status", map, Request::Status),
        "enable" => no_fields("enable", map, Request::Command(Command::Enable)),
        "disable" => no_fields("disable", map, Request::Command(Command::Disable)),
        "home" => no_fields("home", map, Request::Command(Command::Home)),
        "stop" => no_fields("stop", map, Request::Command(Command::Stop)),
        "estop" => no_fields("estop", map, Request::Command(Command::Estop)),
        "reset_fault" => no_fields("reset_fault", map, Request::Command(Command::ResetFault)),
        "unsubscribe" => no_fields("unsubscribe", map, Request::Unsubscribe),
        "ack_recording" => no_fields("ack_recording", map, Request::AckRecording),
        "auth" => {
            let mut f = Fields::new("auth", map, &["token"])?;
            let token = f.required("token", Fields::string)?;
            Ok(Request::Auth { token })
        }
        "mark" => {
            let mut f = Fields::new("mark", map, &["text"])?;
            let text = f.required("text", Fields::string)?;
            if text.trim().is_empty() {
                return Err(f.bad("text", "must not be empty".into()));
            }
            Ok(Request::Command(Command::Mark { text }))
        }
        "subscribe" => {
            let mut f = Fields::new("subscribe", map, &["rate_hz"])?;
            let rate_hz = f
                .optional("rate_hz", Fields::number)?
                .unwrap_or(DEFAULT_SUBSCRIBE_HZ);
            if !(MIN_SUBSCRIBE_HZ..=limits.max_subscribe_hz).contains(&rate_hz) {
                return Err(f.bad(
                    "rate_hz",
                    format!(
                        "{rate_hz:e} Hz is outside [{MIN_SUBSCRIBE_HZ}, {}] Hz",
                        limits.max_subscribe_hz
                    ),
                ));
            }
            Ok(Request::Subscribe { rate_hz })
        }
        "move_tip" => {
            let mut f = Fields::new(
                "move_tip",
                map,
                &["position_mm", "direction", "roll_rad", "speed_mm_s"],
            )?;
            let position_mm = f.required("position_mm", Fields::vec3)?;
            let direction = match f.optional("direction", Fields::vec3)? {
                None => None,
                Some(d) => {
                    let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    if (norm - 1.0).abs() > 1e-3 {
                        return Err(f.bad(
                            "direction",
                            format!("must be a unit vector, its length is {norm}"),
                        ));
                    }
                    Some([d[0] / norm, d[1] / norm, d[2] / norm])
                }
            };
            let roll_rad = f.optional("roll_rad", Fields::number)?;
            let speed_mm_s = f.optional("speed_mm_s", Fields::number)?;
            if let Some(s) = speed_mm_s {
                if s <= 0.0 {
                    return Err(f.bad("speed_mm_s", format!("must be positive, got {s}")));
                }
            }
            Ok(Request::Command(Command::MoveTip(MoveTip {
                position_mm,
                direction,
                roll_rad,
                speed_mm_s,
            })))
        }
        "move_joints" => {
            let mut f = Fields::new("move_joints", map, &["beta_mm", "alpha_rad", "duration_s"])?;
            let beta_mm = f.required("beta_mm", |f, k, v| f.numbers(k, v, n))?;
            let alpha_rad = f.required("alpha_rad", |f, k, v| f.numbers(k, v, n))?;
            let duration_s = f.optional("duration_s", Fields::number)?;
            if let Some(d) = duration_s {
                if d <= 0.0 {
                    return Err(f.bad("duration_s", format!("must be positive, got {d}")));
                }
            }
            Ok(Request::Command(Command::MoveJoints(MoveJoints {
                beta_mm,
                alpha_rad,
                duration_s,
            })))
        }
        "jog" => {
            let mut f = Fields::new(
                "jog",
                map,
                &["tip_velocity_mm_s", "beta_mm_s", "alpha_rad_s"],
            )?;
            let tip = f.optional("tip_velocity_mm_s", Fields::vec3)?;
            let beta = f.optional("beta_mm_s", |f, k, v| f.numbers(k, v, n))?;
            let alpha = f.optional("alpha_rad_s", |f, k, v| f.numbers(k, v, n))?;
            let jog =
                match (tip, beta, alpha) {
                    (Some(velocity_mm_s), None, None) => Jog::Tip { velocity_mm_s },
                    (None, Some(beta_mm_s), Some(alpha_rad_s)) => Jog::Joints {
                        beta_mm_s,
                        alpha_rad_s,
                    },
                    (None, None, None) => return Err(ReplyError::new(
                        ErrorCode::MissingField,
                        "jog: give either tip_velocity_mm_s [3] or both beta_mm_s and alpha_rad_s",
                    )),
                    (None, Some(_), None) => return Err(f.missing("alpha_rad_s")),
                    (None, None, Some(_)) => return Err(f.missing("beta_mm_s")),
                    (Some(_), _, _) => {
                        return Err(ReplyError::new(
                            ErrorCode::BadField,
                            "jog: tip_velocity_mm_s cannot be combined with beta_mm_s/alpha_rad_s",
                        ))
                    }
                };
            Ok(Request::Command(Command::Jog(jog)))
        }
        other => Err(ReplyError::new(
            ErrorCode::UnknownCommand,
            format!(
                "unknown command {other:?} (known: {})",
                COMMAND_NAMES.join(", ")
            ),
        )),
    }
}

/// The fields of one command, taken one by one; whatever is left over is an unknown field.
struct Fields {
    cmd: &'static str,
    map: Map<String, Value>,
}

impl Fields {
    fn new(
        cmd: &'static str,
        map: Map<String, Value>,
        known: &[&str],
    ) -> Result<Fields, ReplyError> {
        if let Some(unknown) = map.keys().find(|k| !known.contains(&k.as_str())) {
            let expected = if known.is_empty() {
                "it takes no fields".to_string()
            } else {
                format!("expected: id, cmd, {}", known.join(", "))
            };
            return Err(ReplyError::new(
                ErrorCode::UnknownField,
                format!("{cmd}: unknown field {unknown:?} ({expected})"),
            ));
        }
        Ok(Fields { cmd, map })
    }

    fn bad(&self, key: &str, what: String) -> ReplyError {
        ReplyError::new(ErrorCode::BadField, format!("{}.{key}: {what}", self.cmd))
    }

    fn missing(&self, key: &str) -> ReplyError {
        ReplyError::new(
            ErrorCode::MissingField,
            format!("{}.{key}: required field is missing", self.cmd),
        )
    }

    fn optional<T>(
        &mut self,
        key: &str,
        parse: impl FnOnce(&Fields, &str, Value) -> Result<T, ReplyError>,
    ) -> Result<Option<T>, ReplyError> {
        match self.map.remove(key) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => parse(self, key, v).map(Some),
        }
    }

    fn required<T>(
        &mut self,
        key: &str,
        parse: impl FnOnce(&Fields, &str, Value) -> Result<T, ReplyError>,
    ) -> Result<T, ReplyError> {
        self.optional(key, parse)?.ok_or_else(|| self.missing(key))
    }

    fn string(&self, key: &str, v: Value) -> Result<String, ReplyError> {
        match v {
            Value::String(s) => Ok(s),
            other => Err(self.bad(key, format!("expected a string, got {}", type_name(&other)))),
        }
    }

    fn number(&self, key: &str, v: Value) -> Result<f64, ReplyError> {
        match v.as_f64() {
            Some(x) if x.is_finite() => Ok(x),
            Some(x) => Err(self.bad(key, format!("expected a finite number, got {x}"))),
            None => Err(self.bad(key, format!("expected a number, got {}", type_name(&v)))),
        }
    }

    fn numbers(&self, key: &str, v: Value, len: usize) -> Result<Vec<f64>, ReplyError> {
        let Value::Array(items) = v else {
            return Err(self.bad(
                key,
                format!("expected an array of {len} numbers, got {}", type_name(&v)),
            ));
        };
        if items.len() != len {
            return Err(self.bad(
                key,
                format!("expected an array of {len} numbers, got {}", items.len()),
            ));
        }
        items
            .iter()
            .enumerate()
            .map(|(i, item)| match item.as_f64() {
                Some(x) if x.is_finite() => Ok(x),
                _ => Err(self.bad(
                    &format!("{key}[{i}]"),
                    format!("expected a finite number, got {}", type_name(item)),
                )),
            })
            .collect()
    }

    fn vec3(&self, key: &str, v: Value) -> Result<[f64; 3], ReplyError> {
        let n = self.numbers(key, v, 3)?;
        Ok([n[0], n[1], n[2]])
    }
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    const LIMITS: ParseLimits = ParseLimits {
        tube_count: 3,
        max_subscribe_hz: 100.0,
    };

    fn parse(v: Value) -> Result<(Value, Request), ParseFailure> {
        parse_request(v.to_string().as_bytes(), LIMITS)
    }

    fn error_of(v: Value) -> (Value, ErrorCode, String) {
        let f = parse(v).unwrap_err();
        (f.id, f.error.code, f.error.message)
    }

    #[test]
    fn move_tip_full_and_minimal() {
        let (id, req) = parse(
            json!({"id": 7, "cmd": "move_tip", "position_mm": [5, 0, 120],
            "direction": [0, 0, 1.0000001], "roll_rad": 0.5, "speed_mm_s": 10}),
        )
        .unwrap();
        assert_eq!(id, json!(7));
        let Request::Command(Command::MoveTip(m)) = req else {
            panic!("{req:?}")
        };
        assert_eq!(m.position_mm, [5.0, 0.0, 120.0]);
        assert!((m.direction.unwrap()[2] - 1.0).abs() < 1e-12);
        assert_eq!(m.roll_rad, Some(0.5));
        assert_eq!(m.speed_mm_s, Some(10.0));
        let (_, req) =
            parse(json!({"id": "a", "cmd": "move_tip", "position_mm": [1, 2, 3]})).unwrap();
        assert_eq!(
            req,
            Request::Command(Command::MoveTip(MoveTip {
                position_mm: [1.0, 2.0, 3.0],
                direction: None,
                roll_rad: None,
                speed_mm_s: None
            }))
        );
        let (_, _, msg) = error_of(
            json!({"id": 7, "cmd": "move_tip", "position_mm": [5, 0, 120], "direction": [0, 0, 2]}),
        );
        assert_eq!(
            msg,
            "move_tip.direction: must be a unit vector, its length is 2"
        );
    }

    #[test]
    fn wrong_length_names_command_field_and_counts() {
        let (id, code, msg) = error_of(json!({"id": 1, "cmd": "move_tip", "position_mm": [1, 2]}));
        assert_eq!(id, json!(1));
        assert_eq!(code, ErrorCode::BadField);
        assert_eq!(
            msg,
            "move_tip.position_mm: expected an array of 3 numbers, got 2"
        );
        let (_, _, msg) = error_of(
            json!({"id": 1, "cmd": "move_joints", "beta_mm": [1, 2, 3], "alpha_rad": [0, "x", 0]}),
        );
        assert_eq!(
            msg,
            "move_joints.alpha_rad[1]: expected a finite number, got a string"
        );
    }

    #[test]
    fn envelope_errors() {
        assert_eq!(error_of(json!({"cmd": "status"})).1, ErrorCode::MissingId);
        assert_eq!(
            error_of(json!({"id": null, "cmd": "status"})).1,
            ErrorCode::MissingId
        );
        assert_eq!(
            error_of(json!({"id": [1], "cmd": "status"})).1,
            ErrorCode::BadId
        );
        assert_eq!(error_of(json!({"id": 3})).1, ErrorCode::MissingCmd);
        let (id, code, msg) = error_of(json!({"id": true, "cmd": "fly"}));
        assert_eq!((id, code), (json!(true), ErrorCode::UnknownCommand));
        assert!(msg.contains("\"fly\""), "{msg}");
        assert_eq!(error_of(json!([1, 2])).1, ErrorCode::BadJson);
        let f = parse_request(b"{\"id\":1,", LIMITS).unwrap_err();
        assert_eq!(f.error.code, ErrorCode::BadJson);
        let f = parse_request(b"{\"id\":1e999,\"cmd\":\"status\"}", LIMITS).unwrap_err();
        assert_eq!(f.error.code, ErrorCode::BadJson);
        let f = parse_request(b"{\"id\":\"\xff\"}", LIMITS).unwrap_err();
        assert_eq!(f.error.code, ErrorCode::BadUtf8);
    }

    #[test]
    fn unknown_fields_are_refused_with_the_expected_list() {
        let (_, code, msg) = error_of(json!({"id": 1, "cmd": "move_tip", "positon_mm": [1, 2, 3]}));
        assert_eq!(code, ErrorCode::UnknownField);
        assert!(
            msg.starts_with("move_tip: unknown field \"positon_mm\""),
            "{msg}"
        );
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "stop", "now": true})).1,
            ErrorCode::UnknownField
        );
    }

    #[test]
    fn jog_forms() {
        let (_, req) =
            parse(json!({"id": 1, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0]})).unwrap();
        assert_eq!(
            req,
            Request::Command(Command::Jog(Jog::Tip {
                velocity_mm_s: [1.0, 0.0, 0.0]
            }))
        );
        let (_, req) = parse(
            json!({"id": 1, "cmd": "jog", "beta_mm_s": [1, 0, 0], "alpha_rad_s": [0, 0, 0.1]}),
        )
        .unwrap();
        assert!(matches!(
            req,
            Request::Command(Command::Jog(Jog::Joints { .. }))
        ));
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "jog"})).1,
            ErrorCode::MissingField
        );
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "jog", "beta_mm_s": [1, 0, 0]})).1,
            ErrorCode::MissingField
        );
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0], "beta_mm_s": [1, 0, 0]})).1,
            ErrorCode::BadField
        );
    }

    #[test]
    fn value_rules() {
        assert_eq!(
            error_of(
                json!({"id": 1, "cmd": "move_tip", "position_mm": [1, 2, 3], "speed_mm_s": 0})
            )
            .1,
            ErrorCode::BadField
        );
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "subscribe", "rate_hz": 1000})).1,
            ErrorCode::BadField
        );
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "mark", "text": " "})).1,
            ErrorCode::BadField
        );
        assert_eq!(
            error_of(json!({"id": 1, "cmd": "mark"})).2,
            "mark.text: required field is missing"
        );
        // 1e-20 Hz would be a 1e20 s timer period: a Duration overflow in the connection.
        let (_, code, msg) = error_of(json!({"id": 1, "cmd": "subscribe", "rate_hz": 1e-20}));
        assert_eq!(code, ErrorCode::BadField);
        assert_eq!(msg, "subscribe.rate_hz: 1e-20 Hz is outside [0.01, 100] Hz");
        let (_, req) = parse(json!({"id": 1, "cmd": "subscribe"})).unwrap();
        assert_eq!(
            req,
            Request::Subscribe {
                rate_hz: DEFAULT_SUBSCRIBE_HZ
            }
        );
    }

    #[test]
    fn reply_lines_are_one_json_object() {
        let line = Reply::err(json!("x"), ReplyError::refused("no")).to_line();
        assert_eq!(
            std::str::from_utf8(&line).unwrap(),
            "{\"id\":\"x\",\"ok\":false,\"error\":{\"code\":\"refused\",\"message\":\"no\"}}\n"
        );
        let line = Reply::ok(json!(2), json!({})).to_line();
        assert_eq!(
            std::str::from_utf8(&line).unwrap(),
            "{\"id\":2,\"ok\":true,\"result\":{}}\n"
        );
    }
}

#[cfg(test)]
mod prop {
    use super::*;
    use proptest::prelude::*;

    const LIMITS: ParseLimits = ParseLimits {
        tube_count: 3,
        max_subscribe_hz: 100.0,
    };

    fn json_leaf() -> impl Strategy<Value = Value> {
        prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::Bool),
            any::<f64>()
                .prop_filter("finite", |x| x.is_finite())
                .prop_map(|x| serde_json::json!(x)),
            proptest::sample::select(vec![
                0.0,
                -0.0,
                1e-300,
                -1e-300,
                1e-20,
                1e300,
                -1e300,
                f64::MAX,
                f64::MIN,
                f64::MIN_POSITIVE
            ])
            .prop_map(|x| serde_json::json!(x)),
            any::<i64>().prop_map(|x| serde_json::json!(x)),
            any::<u64>().prop_map(|x| serde_json::json!(x)),
            "[a-z_]{0,12}".prop_map(Value::String),
        ]
    }

    fn json_value() -> impl Strategy<Value = Value> {
        json_leaf().prop_recursive(3, 24, 4, |inner| {
            prop_oneof![
                proptest::collection::vec(inner.clone(), 0..4).prop_map(Value::Array),
                proptest::collection::btree_map("[a-z_]{1,12}", inner, 0..4)
                    .prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = parse_request(&bytes, LIMITS);
        }

        #[test]
        fn every_known_command_with_arbitrary_fields_parses_or_names_an_error(
            cmd in proptest::sample::select(COMMAND_NAMES),
            fields in proptest::collection::btree_map(
                proptest::sample::select(&["position_mm", "direction", "roll_rad", "speed_mm_s",
                    "beta_mm", "alpha_rad", "duration_s", "tip_velocity_mm_s", "beta_mm_s",
                    "alpha_rad_s", "rate_hz", "text", "token", "bogus"][..]),
                json_value(), 0..4),
        ) {
            let mut obj = serde_json::Map::new();
            obj.insert("id".into(), serde_json::json!(1));
            obj.insert("cmd".into(), Value::String(cmd.to_string()));
            for (k, v) in fields {
                obj.insert(k.to_string(), v);
            }
            let line = Value::Object(obj).to_string();
            match parse_request(line.as_bytes(), LIMITS) {
                Ok((id, request)) => {
                    prop_assert_eq!(id, serde_json::json!(1));
                    // Whatever parses is usable downstream without a panic.
                    if let Request::Subscribe { rate_hz } = request {
                        let period = std::time::Duration::try_from_secs_f64(1.0 / rate_hz);
                        prop_assert!(period.is_ok(), "rate_hz {} has no timer period", rate_hz);
                    }
                }
                Err(f) => {
                    prop_assert_eq!(f.id, serde_json::json!(1));
                    prop_assert!(f.error.message.starts_with(cmd), "{:?} does not name {}", f.error.message, cmd);
                }
            }
        }
    }
}
