//! The Stretch link's message layer (docs/devices.md): commands as the
//! reference's JSON dictionaries (ViPER: `x`/`theta` relative, the rest
//! absolute), status as the 14-key `pos_dict`, Python-JSON reading (bare
//! `NaN`/`Infinity` tokens), and the 0.2 s staleness rule. The ZeroMQ
//! transport is `stretch_link`.

use std::time::{Duration, Instant};

use serde_json::{Map, Value};

#[derive(Debug, thiserror::Error)]
pub enum StretchError {
    #[error("robot message is not JSON: {0}")]
    Json(String),
    #[error("robot status lacks {0}")]
    Missing(String),
    #[error("command field {key} is {value}: only finite numbers may be sent")]
    NonFinite { key: &'static str, value: f64 },
    #[error("robot status is {age:?} old (limit {limit:?}): motion blocked")]
    Stale { age: Duration, limit: Duration },
    #[error("no robot status received yet")]
    NoStatus,
}

/// Replaces Python's bare `NaN`, `Infinity` and `-Infinity` (outside strings) by `null`.
pub fn sanitize_python_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let (mut in_str, mut escaped) = (false, false);
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_str {
            out.push(c);
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_str = false;
            }
            rest = &rest[c.len_utf8()..];
            continue;
        }
        if c == '"' {
            in_str = true;
        }
        let token = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t));
        if let Some(t) = token {
            out.push_str("null");
            rest = &rest[t.len()..];
        } else {
            out.push(c);
            rest = &rest[c.len_utf8()..];
        }
    }
    out
}

/// Parses a message as Python's `json.loads` would (non-finite numbers become `null`).
pub fn parse_python_json(text: &str) -> Result<Value, StretchError> {
    serde_json::from_str(&sanitize_python_json(text)).map_err(|e| StretchError::Json(e.to_string()))
}

/// A motion command; unset fields are not sent. ViPER protocol: `x` and
/// `theta` are relative base motions, the rest absolute joint targets.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Command {
    pub x: Option<f64>,
    pub theta: Option<f64>,
    pub y: Option<f64>,
    pub z: Option<f64>,
    pub roll: Option<f64>,
    pub pitch: Option<f64>,
    pub yaw: Option<f64>,
    pub gripper: Option<f64>,
}

impl Command {
    fn fields(&self) -> [(&'static str, Option<f64>); 8] {
        [
            ("x", self.x),
            ("theta", self.theta),
            ("y", self.y),
            ("z", self.z),
            ("roll", self.roll),
            ("pitch", self.pitch),
            ("yaw", self.yaw),
            ("gripper", self.gripper),
        ]
    }
    /// The JSON body with `message_id`; refuses non-finite values.
    pub fn to_json(&self, message_id: u64) -> Result<String, StretchError> {
        let mut m = Map::new();
        for (k, v) in self.fields() {
            if let Some(v) = v {
                if !v.is_finite() {
                    return Err(StretchError::NonFinite { key: k, value: v });
                }
                m.insert(k.into(), Value::from(v));
            }
        }
        m.insert("message_id".into(), Value::from(message_id));
        Ok(Value::Object(m).to_string())
    }
    /// Reads a command dictionary (unknown keys ignored, as the ViPER robot does).
    pub fn from_json(text: &str) -> Result<Command, StretchError> {
        let v = parse_python_json(text)?;
        let g = |k: &str| v.get(k).and_then(Value::as_f64);
        Ok(Command {
            x: g("x"),
            theta: g("theta"),
            y: g("y"),
            z: g("z"),
            roll: g("roll"),
            pitch: g("pitch"),
            yaw: g("yaw"),
            gripper: g("gripper"),
        })
    }
}

/// The flat robot state the reference saves per frame (`pos_dict`, in this order).
#[derive(Clone, Debug, PartialEq)]
pub struct PosDict {
    pub lift_effort: f64,
    pub arm_effort: f64,
    pub roll_effort: Option<f64>,
    pub pitch_effort: Option<f64>,
    pub yaw_effort: f64,
    pub gripper_effort: f64,
    pub x: f64,
    pub theta: f64,
    pub z: f64,
    pub y: f64,
    /// `None` on a robot without the dex wrist
    pub roll: Option<f64>,
    pub pitch: Option<f64>,
    pub yaw: f64,
    pub gripper: f64,
}

fn at(v: &Value, path: &[&str]) -> Option<f64> {
    let mut c = v;
    for p in path {
        c = c.get(*p)?;
    }
    c.as_f64()
        .or(if c.is_null() { Some(f64::NAN) } else { None })
}

impl PosDict {
    /// From the robot's full status dictionary (`robot.get_status()`).
    pub fn from_status(v: &Value) -> Result<PosDict, StretchError> {
        let req = |path: &[&str]| at(v, path).ok_or_else(|| StretchError::Missing(path.join(".")));
        Ok(PosDict {
            lift_effort: req(&["lift", "force"])?,
            arm_effort: req(&["arm", "force"])?,
            roll_effort: at(v, &["end_of_arm", "wrist_roll", "effort"]),
            pitch_effort: at(v, &["end_of_arm", "wrist_pitch", "effort"]),
            yaw_effort: req(&["end_of_arm", "wrist_yaw", "effort"])?,
            gripper_effort: req(&["end_of_arm", "stretch_gripper", "effort"])?,
            x: req(&["base", "x"])?,
            theta: req(&["base", "theta"])?,
            z: req(&["lift", "pos"])?,
            y: req(&["arm", "pos"])?,
            roll: at(v, &["end_of_arm", "wrist_roll", "pos"]),
            pitch: at(v, &["end_of_arm", "wrist_pitch", "pos"]),
            yaw: req(&["end_of_arm", "wrist_yaw", "pos"])?,
            gripper: req(&["end_of_arm", "stretch_gripper", "pos_pct"])?,
        })
    }
    /// `(key, value)` in the reference's order; absent wrist joints are 0.
    pub fn entries(&self) -> [(&'static str, f64); 14] {
        let o = |v: Option<f64>| v.unwrap_or(0.0);
        [
            ("lift_effort", self.lift_effort),
            ("arm_effort", self.arm_effort),
            ("roll_effort", o(self.roll_effort)),
            ("pitch_effort", o(self.pitch_effort)),
            ("yaw_effort", self.yaw_effort),
            ("gripper_effort", self.gripper_effort),
            ("x", self.x),
            ("theta", self.theta),
            ("z", self.z),
            ("y", self.y),
            ("roll", o(self.roll)),
            ("pitch", o(self.pitch)),
            ("yaw", self.yaw),
            ("gripper", self.gripper),
        ]
    }
}

/// The last status and when it arrived; motion is refused when it is older than `limit`.
pub struct StatusCache {
    pub limit: Duration,
    last: Option<(PosDict, Instant)>,
}

impl StatusCache {
    pub fn new(limit: Duration) -> Self {
        StatusCache { limit, last: None }
    }
    pub fn update(&mut self, p: PosDict, at: Instant) {
        self.last = Some((p, at));
    }
    /// The status if fresh at `now`.
    pub fn fresh(&self, now: Instant) -> Result<&PosDict, StretchError> {
        let (p, t) = self.last.as_ref().ok_or(StretchError::NoStatus)?;
        let age = now.saturating_duration_since(*t);
        if age > self.limit {
            return Err(StretchError::Stale {
                age,
                limit: self.limit,
            });
        }
        Ok(p)
    }
}
