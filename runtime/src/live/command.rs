//! Live steering commands: what a client may ask, how a request is validated against the
//! scenario's limits, and the event the loop answers with.
//!
//! A request arrives as JSON on the client channel `/live/command` or as a Foxglove parameter;
//! both become the same [`Request`] here ([`Steerable::parse`], [`Steerable::from_parameter`])
//! and are validated once ([`Steerable::validate`]) before they reach the loop. The loop applies
//! a [`Command`] at a tick boundary and answers with a [`LiveEvent`] (applied, or refused with a
//! reason when the loop's state does not allow it), which goes to the log and to the clients on
//! `/live/events`.

use serde::Deserialize;

/// One validated change. `Copy` and heap-free: it crosses the lock-free queue into the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Hold the arm reference at this angle \[rad\]; `None`: the scenario's reference again.
    ThetaRef(Option<f64>),
    /// Leave the start-up hold (`[live] wait_for_start`).
    Start,
    /// End the run as Ctrl-C does: 0 V on this tick, the loop stops at the next boundary and
    /// the log is finalised.
    Stop,
    /// Motor off and a new swing-up after the fall hold.
    Reswing,
    /// Re-plan the swing-up from the current estimate (a stack with `[replan]`, during a
    /// swing-up): the re-planning recovery takes over, as at a scenario's `request_at_s`.
    Replan,
    /// Switch the stabiliser to choice `index` (0 is the scenario's own).
    Stabiliser {
        /// Index of the choice (0: the scenario's own).
        index: u8,
        /// Its name.
        name: &'static str,
    },
    /// New MPC stage weights for the MPC named `controller` (every MPC when `None`); `None`
    /// keeps a weight.
    MpcWeights {
        /// The MPC to retune (`None`: every MPC).
        controller: Option<&'static str>,
        /// New weights on `[theta, alpha, theta_dot, alpha_dot]` (`None`: keep).
        q: Option<[f64; 4]>,
        /// New input weight (`None`: keep).
        r: Option<f64>,
    },
    /// The safety layer's voltage clamp \[V\], at most the file's.
    Vsat(f64),
    /// The safety layer's arm trip angle \[deg\], at most the file's.
    ThetaTrip(f64),
}

impl Command {
    /// The command's name, as in requests and events.
    pub fn name(&self) -> &'static str {
        match self {
            Command::ThetaRef(_) => "theta_ref_deg",
            Command::Start => "start",
            Command::Stop => "stop",
            Command::Reswing => "reswing",
            Command::Replan => "replan",
            Command::Stabiliser { .. } => "stabiliser",
            Command::MpcWeights { .. } => "mpc_weights",
            Command::Vsat(_) => "vsat",
            Command::ThetaTrip(_) => "theta_trip_deg",
        }
    }

    /// The command's value for the event (edge units: degrees).
    pub fn value_json(&self) -> serde_json::Value {
        use serde_json::json;
        match *self {
            Command::ThetaRef(v) => json!(v.map(f64::to_degrees)),
            Command::Start | Command::Stop | Command::Reswing | Command::Replan => {
                serde_json::Value::Null
            }
            Command::Stabiliser { name, .. } => json!(name),
            Command::MpcWeights { controller, q, r } => {
                json!({"controller": controller, "q": q, "r": r})
            }
            Command::Vsat(v) | Command::ThetaTrip(v) => json!(v),
        }
    }
}

/// A validated command with the number the server gave it (events answer by it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Request {
    /// The server's number for the request.
    pub seq: u32,
    /// The command.
    pub cmd: Command,
}

/// What the loop did with a request, at tick `k` (time `t`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveEvent {
    /// Time of the tick it was handled on \[s\].
    pub t: f64,
    /// Tick index.
    pub k: u64,
    /// The request's number.
    pub seq: u32,
    /// The command.
    pub command: Command,
    /// `Err(reason)`: refused by the loop (e.g. "a fault is latched").
    pub outcome: Result<(), &'static str>,
}

impl LiveEvent {
    /// The `/live/events` message (schema `qube.LiveEvent`).
    pub fn json(&self) -> serde_json::Value {
        event_json(
            self.t,
            Some(self.k),
            self.seq,
            self.command.name(),
            self.command.value_json(),
            match self.outcome {
                Ok(()) => "applied",
                Err(_) => "refused",
            },
            self.outcome.err().unwrap_or(""),
        )
    }
}

/// An event message: `result` is `applied`, `refused` (by the loop) or `rejected` (by the
/// server's validation; such requests never reach the loop).
pub fn event_json(
    t: f64,
    k: Option<u64>,
    seq: u32,
    command: &str,
    value: serde_json::Value,
    result: &str,
    reason: &str,
) -> serde_json::Value {
    serde_json::json!({
        "t": t, "k": k, "seq": seq, "command": command, "value": value,
        "result": result, "reason": reason,
    })
}

/// A request as a client writes it on `/live/command` (schema `qube.LiveCommand`):
/// `{"cmd": "theta_ref_deg", "value": 20}`, `{"cmd": "stop"}`,
/// `{"cmd": "mpc_weights", "controller": "mpc-balance", "q": [10, 40, 0.05, 0.5], "r": 0.1}`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRequest {
    /// The command's name (`theta_ref_deg`, `stop`, `reswing`, `stabiliser`, `mpc_weights`, ...).
    pub cmd: String,
    /// Its value (a number or a name, per command).
    #[serde(default)]
    pub value: serde_json::Value,
    /// The MPC to retune (`mpc_weights`).
    #[serde(default)]
    pub controller: Option<String>,
    /// New stage weights on the states (`mpc_weights`).
    #[serde(default)]
    pub q: Option<[f64; 4]>,
    /// New input weight (`mpc_weights`).
    #[serde(default)]
    pub r: Option<f64>,
}

/// The JSON schema of [`RawRequest`] (what a Foxglove publish panel shows).
pub fn request_schema() -> serde_json::Value {
    serde_json::json!({
        "title": "qube.LiveCommand",
        "type": "object",
        "properties": {
            "cmd": {"type": "string", "enum": [
                "theta_ref_deg", "start", "stop", "reswing", "replan", "stabiliser",
                "mpc_weights", "vsat", "theta_trip_deg"]},
            "value": {},
            "controller": {"type": "string"},
            "q": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
            "r": {"type": "number"}
        },
        "required": ["cmd"]
    })
}

/// What a client may change in this run, and within which limits (the scenario's).
#[derive(Debug, Clone, PartialEq)]
pub struct Steerable {
    /// Largest |theta_ref| a client may set \[deg\].
    pub theta_ref_max_deg: f64,
    /// The stabiliser choices by name; 0 is the scenario's own (`file`).
    pub stabilisers: Vec<&'static str>,
    /// The MPCs of the stack with their weights as built: (name, q, r).
    pub mpcs: Vec<super::MpcWeights>,
    /// The file's voltage clamp and arm trip: the ceilings of the live limits.
    pub vsat_max: f64,
    /// The file's arm trip \[deg\]: the ceiling of the live trip angle.
    pub theta_trip_max_deg: f64,
}

/// Why a request was not accepted (sent back to the client as an error status, and logged on
/// `/live/events`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The message is not a `qube.LiveCommand`.
    #[error("not a qube.LiveCommand: {0}")]
    NotACommand(String),
    /// A command's value is not a finite number.
    #[error("{command}: expected a finite number, got {got}")]
    NotANumber {
        /// The command.
        command: &'static str,
        /// The value as JSON text.
        got: String,
    },
    /// A command that takes `value` only was given more.
    #[error("{0}: only `value` goes with this command")]
    ValueOnly(&'static str),
    /// An arm reference beyond the live limit \[deg\].
    #[error(
        "theta_ref_deg = {value}: beyond the live limit +-{max} deg ([live] theta_ref_max_deg)"
    )]
    ThetaRefLimit {
        /// The reference asked for.
        value: f64,
        /// The limit.
        max: f64,
    },
    /// A stabiliser not among the live ones.
    #[error("stabiliser `{name}`: not one of {known:?} ([live] stabilisers)")]
    UnknownStabiliser {
        /// The name asked for.
        name: String,
        /// The stabilisers to choose from.
        known: Vec<&'static str>,
    },
    /// MPC weights for a stack without an MPC.
    #[error("mpc_weights: this stack has no MPC")]
    NoMpc,
    /// MPC weights for an MPC the stack does not have.
    #[error("mpc_weights: no MPC named `{name}` (this stack has {known:?})")]
    UnknownMpc {
        /// The name asked for.
        name: String,
        /// The stack's MPCs.
        known: Vec<&'static str>,
    },
    /// MPC weights without `q` or `r`.
    #[error("mpc_weights: give `q` (4 numbers) and/or `r`")]
    NoWeights,
    /// A state weight that is negative or not finite.
    #[error("mpc_weights: q = {0:?}: must be finite and >= 0")]
    StateWeight([f64; 4]),
    /// An input weight that is not positive and finite.
    #[error("mpc_weights: r = {0}: must be finite and > 0")]
    InputWeight(f64),
    /// MPC weights given as `value`.
    #[error("mpc_weights: give `q` and `r`, not `value`")]
    WeightsAsValue,
    /// A voltage clamp out of range (never above the file's) \[V\].
    #[error("vsat = {value}: must be in (0, {max}] V (never above the file's)")]
    Vsat {
        /// The clamp asked for.
        value: f64,
        /// The file's.
        max: f64,
    },
    /// An arm trip angle out of range (never above the file's) \[deg\].
    #[error("theta_trip_deg = {value}: must be in (0, {max}] deg (never above the file's)")]
    ThetaTrip {
        /// The angle asked for.
        value: f64,
        /// The file's.
        max: f64,
    },
    /// `theta_ref_source` set to anything but `file`.
    #[error(
        "theta_ref_source: set it to `file` to follow the scenario's reference \
         (theta_ref_deg holds an angle)"
    )]
    ThetaRefSource,
    /// A command the loop does not know.
    #[error(
        "unknown command `{0}` (theta_ref_deg, start, stop, reswing, replan, \
         stabiliser, mpc_weights, vsat, theta_trip_deg)"
    )]
    UnknownCommand(String),
    /// A parameter that steers nothing.
    #[error("{0}: not a qube parameter")]
    NotAParameter(String),
    /// The loop's command queue has no room.
    #[error("the loop's command queue is full; try again")]
    QueueFull,
}

impl Steerable {
    /// Parse a `/live/command` message.
    pub fn parse(payload: &[u8]) -> Result<RawRequest, Rejection> {
        serde_json::from_slice(payload).map_err(|e| Rejection::NotACommand(e.to_string()))
    }

    /// The request a parameter change stands for (`None`: not a steering parameter).
    pub fn from_parameter(&self, name: &str, value: serde_json::Value) -> Option<RawRequest> {
        let req = |cmd: &str, value| RawRequest {
            cmd: cmd.into(),
            value,
            ..Default::default()
        };
        match name {
            "theta_ref_deg" | "stabiliser" | "vsat" | "theta_trip_deg" => Some(req(name, value)),
            // `file` gives the arm reference back to the scenario
            "theta_ref_source" => Some(match value.as_str() {
                Some("file") => req("theta_ref_deg", serde_json::Value::Null),
                _ => req("theta_ref_source", value),
            }),
            // shows the run's state; set to start, stop, reswing or replan
            "run" => Some(req(
                value.as_str().unwrap_or("(not a string)"),
                serde_json::Value::Null,
            )),
            _ => {
                let (mpc, key) = name.rsplit_once('.')?;
                let mpc = self.mpcs.iter().find(|m| m.0 == mpc)?.0;
                let mut r = req("mpc_weights", serde_json::Value::Null);
                r.controller = Some(mpc.to_string());
                match key {
                    "q" => r.q = Some(serde_json::from_value(value).ok()?),
                    "r" => r.r = Some(value.as_f64()?),
                    _ => return None,
                }
                Some(r)
            }
        }
    }

    /// Check a request against the limits; the command the loop will apply.
    pub fn validate(&self, r: &RawRequest) -> Result<Command, Rejection> {
        let number = |command: &'static str| {
            r.value
                .as_f64()
                .filter(|v| v.is_finite())
                .ok_or_else(|| Rejection::NotANumber {
                    command,
                    got: r.value.to_string(),
                })
        };
        let none_else = |c: Command| {
            if r.controller.is_some() || r.q.is_some() || r.r.is_some() {
                Err(Rejection::ValueOnly(c.name()))
            } else {
                Ok(c)
            }
        };
        match r.cmd.as_str() {
            "theta_ref_deg" => {
                if r.value.is_null() {
                    return none_else(Command::ThetaRef(None));
                }
                let v = number("theta_ref_deg")?;
                if v.abs() > self.theta_ref_max_deg {
                    return Err(Rejection::ThetaRefLimit {
                        value: v,
                        max: self.theta_ref_max_deg,
                    });
                }
                none_else(Command::ThetaRef(Some(v.to_radians())))
            }
            "start" => none_else(Command::Start),
            "stop" => none_else(Command::Stop),
            "reswing" => none_else(Command::Reswing),
            "replan" => none_else(Command::Replan),
            "stabiliser" => {
                let name = r.value.as_str().unwrap_or("");
                let index = self
                    .stabilisers
                    .iter()
                    .position(|s| *s == name)
                    .ok_or_else(|| Rejection::UnknownStabiliser {
                        name: name.to_string(),
                        known: self.stabilisers.clone(),
                    })?;
                none_else(Command::Stabiliser {
                    index: index as u8,
                    name: self.stabilisers[index],
                })
            }
            "mpc_weights" => {
                if self.mpcs.is_empty() {
                    return Err(Rejection::NoMpc);
                }
                let controller = match r.controller.as_deref() {
                    None => None,
                    Some(c) => Some(
                        self.mpcs
                            .iter()
                            .find(|m| m.0 == c)
                            .ok_or_else(|| Rejection::UnknownMpc {
                                name: c.to_string(),
                                known: self.mpcs.iter().map(|m| m.0).collect(),
                            })?
                            .0,
                    ),
                };
                if r.q.is_none() && r.r.is_none() {
                    return Err(Rejection::NoWeights);
                }
                if let Some(q) = r.q {
                    if q.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
                        return Err(Rejection::StateWeight(q));
                    }
                }
                if let Some(x) = r.r {
                    if !(x.is_finite() && x > 0.0) {
                        return Err(Rejection::InputWeight(x));
                    }
                }
                if !r.value.is_null() {
                    return Err(Rejection::WeightsAsValue);
                }
                Ok(Command::MpcWeights {
                    controller,
                    q: r.q,
                    r: r.r,
                })
            }
            "vsat" => {
                let v = number("vsat")?;
                if !(v > 0.0 && v <= self.vsat_max) {
                    return Err(Rejection::Vsat {
                        value: v,
                        max: self.vsat_max,
                    });
                }
                none_else(Command::Vsat(v))
            }
            "theta_trip_deg" => {
                let v = number("theta_trip_deg")?;
                if !(v > 0.0 && v <= self.theta_trip_max_deg) {
                    return Err(Rejection::ThetaTrip {
                        value: v,
                        max: self.theta_trip_max_deg,
                    });
                }
                none_else(Command::ThetaTrip(v))
            }
            "theta_ref_source" => Err(Rejection::ThetaRefSource),
            other => Err(Rejection::UnknownCommand(other.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn steerable() -> Steerable {
        Steerable {
            theta_ref_max_deg: 45.0,
            stabilisers: vec!["file", "lqr", "pp"],
            mpcs: vec![("mpc-swingup", [10.0, 40.0, 0.05, 0.5], 0.1)],
            vsat_max: 10.0,
            theta_trip_max_deg: 120.0,
        }
    }

    fn v(s: &Steerable, text: &str) -> Result<Command, Rejection> {
        s.validate(&Steerable::parse(text.as_bytes())?)
    }

    #[test]
    fn requests_become_commands_within_the_files_limits() {
        let s = steerable();
        let c = v(&s, r#"{"cmd": "theta_ref_deg", "value": 20}"#).unwrap();
        assert_eq!(c, Command::ThetaRef(Some(20f64.to_radians())));
        assert_eq!(
            v(&s, r#"{"cmd": "theta_ref_deg", "value": null}"#),
            Ok(Command::ThetaRef(None))
        );
        let e = v(&s, r#"{"cmd": "theta_ref_deg", "value": 50}"#).unwrap_err();
        assert!(e.to_string().contains("theta_ref_max_deg"), "{e}");
        assert_eq!(v(&s, r#"{"cmd": "stop"}"#), Ok(Command::Stop));
        assert_eq!(v(&s, r#"{"cmd": "replan"}"#), Ok(Command::Replan));
        assert!(v(&s, r#"{"cmd": "replan", "r": 1}"#).is_err());
        assert!(v(&s, r#"{"cmd": "stop", "q": [1,1,1,1]}"#).is_err());
        assert_eq!(
            v(&s, r#"{"cmd": "stabiliser", "value": "pp"}"#),
            Ok(Command::Stabiliser {
                index: 2,
                name: "pp"
            })
        );
        assert!(v(&s, r#"{"cmd": "stabiliser", "value": "pid"}"#)
            .unwrap_err()
            .to_string()
            .contains("[live] stabilisers"));
        // limits: lower only
        assert_eq!(
            v(&s, r#"{"cmd": "vsat", "value": 6}"#),
            Ok(Command::Vsat(6.0))
        );
        assert!(v(&s, r#"{"cmd": "vsat", "value": 10.5}"#)
            .unwrap_err()
            .to_string()
            .contains("never above"));
        assert!(v(&s, r#"{"cmd": "vsat", "value": 0}"#).is_err());
        assert!(v(&s, r#"{"cmd": "theta_trip_deg", "value": 121}"#).is_err());
        assert_eq!(
            v(&s, r#"{"cmd": "theta_trip_deg", "value": 90}"#),
            Ok(Command::ThetaTrip(90.0))
        );
        // MPC weights: named or all, validated like the settings
        assert_eq!(
            v(&s, r#"{"cmd": "mpc_weights", "r": 0.2}"#),
            Ok(Command::MpcWeights {
                controller: None,
                q: None,
                r: Some(0.2)
            })
        );
        assert!(v(
            &s,
            r#"{"cmd": "mpc_weights", "controller": "mpc-balance", "r": 0.2}"#
        )
        .unwrap_err()
        .to_string()
        .contains("no MPC named"));
        assert!(v(&s, r#"{"cmd": "mpc_weights", "q": [1, -1, 0, 0]}"#).is_err());
        assert!(v(&s, r#"{"cmd": "mpc_weights", "r": 0}"#).is_err());
        assert!(v(&s, r#"{"cmd": "mpc_weights"}"#).is_err());
        assert!(v(&s, r#"{"cmd": "jump"}"#)
            .unwrap_err()
            .to_string()
            .contains("unknown command"));
        assert!(v(&s, r#"{"cmd": "stop", "extra": 1}"#).is_err());
        assert!(v(&s, "not json").is_err());
    }

    #[test]
    fn parameters_map_to_the_same_requests() {
        let s = steerable();
        let p = |n: &str, x| s.from_parameter(n, x).and_then(|r| s.validate(&r).ok());
        assert_eq!(
            p("theta_ref_deg", json!(-10.0)),
            Some(Command::ThetaRef(Some(-(10f64.to_radians()))))
        );
        assert_eq!(p("run", json!("reswing")), Some(Command::Reswing));
        assert_eq!(p("run", json!("replan")), Some(Command::Replan));
        assert_eq!(
            p("theta_ref_source", json!("file")),
            Some(Command::ThetaRef(None))
        );
        assert_eq!(p("theta_ref_source", json!("live")), None);
        assert_eq!(
            p("mpc-swingup.q", json!([1.0, 2.0, 3.0, 4.0])),
            Some(Command::MpcWeights {
                controller: Some("mpc-swingup"),
                q: Some([1.0, 2.0, 3.0, 4.0]),
                r: None
            })
        );
        assert!(p("mpc-swingup.r", json!(0.5)).is_some());
        assert!(s.from_parameter("mpc-other.r", json!(0.5)).is_none());
        assert!(s.from_parameter("unrelated", json!(1)).is_none());
        assert_eq!(p("run", json!(3)), None);
    }

    #[test]
    fn events_say_what_happened() {
        let e = LiveEvent {
            t: 1.5,
            k: 750,
            seq: 3,
            command: Command::ThetaRef(Some(0.25)),
            outcome: Err("a fault is latched"),
        };
        let j = e.json();
        assert_eq!(j["result"], "refused");
        assert_eq!(j["reason"], "a fault is latched");
        assert_eq!(j["command"], "theta_ref_deg");
        assert!((j["value"].as_f64().unwrap() - 0.25f64.to_degrees()).abs() < 1e-12);
        assert_eq!(j["k"], 750);
    }
}
