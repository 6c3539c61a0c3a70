//! The log's channels, defined once: topic, schema and encodings of each, and the [`Encoder`]
//! that turns the loop's records into their messages. The MCAP writer and the live server
//! both build their channels from [`channel_defs`] and their messages with an [`Encoder`], so
//! a Foxglove layout made on a log works live and vice versa.
//!
//! The qube channels are JSON with JSON schemas; the 3D scene (`/scene`, `foxglove.SceneUpdate`)
//! and its transforms (`/tf`, `foxglove.FrameTransforms`) are the Foxglove SDK's protobuf
//! messages with their schemas ([`super::scene`]).

use super::scene::{SceneBuilder, SceneGeometry};
use super::Record;
use crate::types::Mode;
use foxglove::Encode;
use serde_json::{json, Value};

/// The channels, in the order their definitions are listed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// `/true_state`: the simulator's state.
    TrueState,
    /// `/measurement`: encoder counts and angles.
    Measurement,
    /// `/estimate`: the estimator's state.
    Estimate,
    /// `/command`: requested and applied voltage, reference, controller.
    Command,
    /// `/mode`: the supervisor's mode changes.
    Mode,
    /// `/transition`: transitions with their reason.
    Transition,
    /// `/timing`: per-tick phase timings.
    Timing,
    /// `/fault`: latched faults.
    Fault,
    /// `/stats`: end-of-run statistics.
    Stats,
    /// `/solver`: the optimisation-based controllers' tick reports.
    Solver,
    /// `/deadline_miss`: deadline misses by phase.
    DeadlineMiss,
    /// `/validation`: measurement-validation events.
    Validation,
    /// `/live/events`: what the loop did with live requests.
    LiveEvents,
    /// `/replan`: the online re-planner's plans.
    Replan,
    /// `/scene`: the 3D scene (Foxglove `SceneUpdate`).
    Scene,
    /// `/tf`: frame transforms for the 3D scene.
    Transforms,
}

impl Topic {
    /// Every channel, in definition order (`Topic::ALL[t.index()] == t`).
    pub const ALL: [Topic; 16] = [
        Topic::TrueState,
        Topic::Measurement,
        Topic::Estimate,
        Topic::Command,
        Topic::Mode,
        Topic::Transition,
        Topic::Timing,
        Topic::Fault,
        Topic::Stats,
        Topic::Solver,
        Topic::DeadlineMiss,
        Topic::Validation,
        Topic::LiveEvents,
        Topic::Replan,
        Topic::Scene,
        Topic::Transforms,
    ];

    /// Position in [`Topic::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The topic's name in the log and on the live server ([`qube_plant::log::topic`], which
    /// the log's readers use).
    pub fn name(self) -> &'static str {
        use qube_plant::log::topic;
        match self {
            Topic::TrueState => topic::TRUE_STATE,
            Topic::Measurement => topic::MEASUREMENT,
            Topic::Estimate => topic::ESTIMATE,
            Topic::Command => topic::COMMAND,
            Topic::Mode => topic::MODE,
            Topic::Transition => topic::TRANSITION,
            Topic::Timing => topic::TIMING,
            Topic::Fault => topic::FAULT,
            Topic::Stats => topic::STATS,
            Topic::Solver => topic::SOLVER,
            Topic::DeadlineMiss => topic::DEADLINE_MISS,
            Topic::Validation => topic::VALIDATION,
            Topic::LiveEvents => topic::LIVE_EVENTS,
            Topic::Replan => topic::REPLAN,
            Topic::Scene => topic::SCENE,
            Topic::Transforms => topic::TRANSFORMS,
        }
    }
}

/// One channel's definition.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelDef {
    /// The topic.
    pub topic: Topic,
    /// Schema name, e.g. `qube.Measurement` or `foxglove.SceneUpdate`.
    pub schema_name: String,
    /// `jsonschema` or `protobuf`.
    pub schema_encoding: String,
    /// The schema's bytes (JSON schema text or a protobuf descriptor set).
    pub schema: Vec<u8>,
    /// `json` or `protobuf`.
    pub message_encoding: String,
}

impl ChannelDef {
    /// The property names of a JSON-schema channel (empty for the protobuf ones).
    pub fn fields(&self) -> Vec<String> {
        if self.schema_encoding != "jsonschema" {
            return Vec::new();
        }
        serde_json::from_slice::<Value>(&self.schema)
            .ok()
            .and_then(|s| {
                s["properties"]
                    .as_object()
                    .map(|o| o.keys().cloned().collect())
            })
            .unwrap_or_default()
    }
}

fn num() -> Value {
    json!({"type": "number"})
}

/// A JSON-schema channel whose messages are objects with the given properties.
fn json_channel(topic: Topic, title: &str, props: &[(&str, Value)]) -> ChannelDef {
    let mut p = serde_json::Map::new();
    for (k, v) in props {
        p.insert((*k).to_string(), v.clone());
    }
    ChannelDef {
        topic,
        schema_name: title.into(),
        schema_encoding: "jsonschema".into(),
        schema: serde_json::to_vec(&json!({"title": title, "type": "object", "properties": p}))
            .expect("static schema"),
        message_encoding: "json".into(),
    }
}

/// A channel of one of the Foxglove SDK's well-known (protobuf) messages.
fn sdk_channel<T: Encode>(topic: Topic) -> ChannelDef {
    let s = T::get_schema().expect("the SDK's messages have schemas");
    ChannelDef {
        topic,
        schema_name: s.name,
        schema_encoding: s.encoding,
        schema: s.data.into_owned(),
        message_encoding: T::get_message_encoding(),
    }
}

/// Every channel of the log and of the live server, in [`Topic::ALL`] order.
pub fn channel_defs() -> Vec<ChannelDef> {
    let s = json!({"type": "string"});
    let b = json!({"type": "boolean"});
    let i = json!({"type": "integer"});
    let any = json!({});
    let defs = vec![
        json_channel(
            Topic::TrueState,
            "qube.TrueState",
            &[
                ("t", num()),
                ("theta", num()),
                ("alpha", num()),
                ("theta_dot", num()),
                ("alpha_dot", num()),
            ],
        ),
        json_channel(
            Topic::Measurement,
            "qube.Measurement",
            &[
                ("t", num()),
                ("enc0", i.clone()),
                ("enc1", i.clone()),
                ("theta", num()),
                ("alpha", num()),
                ("read_ok", b.clone()),
            ],
        ),
        json_channel(
            Topic::Estimate,
            "qube.Estimate",
            &[
                ("t", num()),
                ("theta", num()),
                ("alpha", num()),
                ("theta_dot", num()),
                ("alpha_dot", num()),
                ("alpha_up", num()),
            ],
        ),
        json_channel(
            Topic::Command,
            "qube.Command",
            &[
                ("t", num()),
                ("v_requested", num()),
                ("v_applied", num()),
                ("theta_ref", num()),
                ("controller", s.clone()),
            ],
        ),
        json_channel(
            Topic::Mode,
            "qube.Mode",
            &[("t", num()), ("mode", s.clone()), ("index", i.clone())],
        ),
        json_channel(
            Topic::Transition,
            "qube.Transition",
            &[
                ("t", num()),
                ("k", i.clone()),
                ("from", s.clone()),
                ("to", s.clone()),
                ("reason", s.clone()),
            ],
        ),
        json_channel(
            Topic::Timing,
            "qube.Timing",
            &[
                ("t", num()),
                ("wake_us", num()),
                ("read_us", num()),
                ("estimate_us", num()),
                ("control_us", num()),
                ("write_us", num()),
                ("total_us", num()),
                ("post_write_us", num()),
                ("deadline_miss", b.clone()),
                ("skipped", i.clone()),
            ],
        ),
        json_channel(
            Topic::Fault,
            "qube.Fault",
            &[("t", num()), ("k", i.clone()), ("fault", s.clone())],
        ),
        json_channel(
            Topic::Stats,
            "qube.Stats",
            &[("t", num()), ("dropped", i.clone())],
        ),
        json_channel(
            Topic::Solver,
            "qube.SolverTick",
            &[
                ("t", num()),
                ("k", i.clone()),
                ("controller", s.clone()),
                ("outcome", s.clone()),
                ("iterations", i.clone()),
                ("solve_us", num()),
            ],
        ),
        json_channel(
            Topic::DeadlineMiss,
            "qube.DeadlineMiss",
            &[
                ("t", num()),
                ("k", i.clone()),
                ("phase", s.clone()),
                ("late_us", num()),
                ("wake_us", num()),
                ("read_us", num()),
                ("estimate_us", num()),
                ("decide_us", num()),
                ("write_us", num()),
                ("prepare_us", num()),
            ],
        ),
        json_channel(
            Topic::Validation,
            "qube.Validation",
            &[
                ("t", num()),
                ("k", i.clone()),
                ("theta_ok", b.clone()),
                ("alpha_ok", b.clone()),
                ("theta_cause", s.clone()),
                ("alpha_cause", s.clone()),
                ("theta_run", i.clone()),
                ("alpha_run", i.clone()),
                ("ridden_through", i.clone()),
                ("theta_residual", num()),
                ("alpha_residual", num()),
                ("theta_bound", num()),
                ("alpha_bound", num()),
                ("latched", s.clone()),
            ],
        ),
        json_channel(
            Topic::LiveEvents,
            "qube.LiveEvent",
            &[
                ("t", num()),
                ("k", i.clone()),
                ("seq", i.clone()),
                ("command", s.clone()),
                ("value", any),
                ("result", s.clone()),
                ("reason", s.clone()),
            ],
        ),
        json_channel(
            Topic::Replan,
            "qube.Replan",
            &[
                ("t", num()),
                ("k", i.clone()),
                ("k_request", i.clone()),
                ("k_start", i.clone()),
                ("reason", s.clone()),
                ("verdict", s.clone()),
                ("status", s.clone()),
                ("start", s),
                ("iterations", i),
                ("solve_us", num()),
                ("cpu_us", num()),
                ("cost", num()),
            ],
        ),
        sdk_channel::<foxglove::messages::SceneUpdate>(Topic::Scene),
        sdk_channel::<foxglove::messages::FrameTransforms>(Topic::Transforms),
    ];
    debug_assert!(defs.iter().zip(Topic::ALL).all(|(d, t)| d.topic == t));
    defs
}

/// Turns records into channel messages. One per sink (it keeps the little state the
/// messages need: the last mode sent, the last tick for the scene).
pub struct Encoder {
    buf: Vec<u8>,
    last_mode: Option<Mode>,
    scene: SceneBuilder,
}

impl Encoder {
    /// An encoder for a rig of the given geometry.
    pub fn new(geometry: SceneGeometry) -> Self {
        Self {
            buf: Vec::with_capacity(4096),
            last_mode: None,
            scene: SceneBuilder::new(geometry),
        }
    }

    /// Encode `r` into the messages it stands for, calling `out(topic, t, bytes)` for each
    /// channel `wants` accepts (a live server skips channels no client subscribed to); `t`
    /// is the message's time since the start of the run \[s\].
    pub fn encode<E>(
        &mut self,
        r: &Record,
        wants: impl Fn(Topic) -> bool,
        mut out: impl FnMut(Topic, f64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let mut send = |buf: &mut Vec<u8>, topic: Topic, t: f64, v: &Value| {
            if !wants(topic) {
                return Ok(());
            }
            buf.clear();
            serde_json::to_writer(&mut *buf, v).expect("JSON values serialise");
            out(topic, t, buf)
        };
        let buf = &mut self.buf;
        match *r {
            Record::Tick(ref x) => {
                let t = x.t;
                self.scene.observe(x);
                if let Some(s) = x.true_state {
                    send(
                        buf,
                        Topic::TrueState,
                        t,
                        &json!({"t": t, "theta": s[0], "alpha": s[1], "theta_dot": s[2], "alpha_dot": s[3]}),
                    )?;
                }
                send(
                    buf,
                    Topic::Measurement,
                    t,
                    &json!({"t": t, "enc0": x.enc0, "enc1": x.enc1, "theta": x.theta, "alpha": x.alpha, "read_ok": x.read_ok}),
                )?;
                let e = x.est;
                send(
                    buf,
                    Topic::Estimate,
                    t,
                    &json!({"t": t, "theta": e[0], "alpha": e[1], "theta_dot": e[2], "alpha_dot": e[3], "alpha_up": crate::types::alpha_up(e[1])}),
                )?;
                send(
                    buf,
                    Topic::Command,
                    t,
                    &json!({"t": t, "v_requested": x.v_requested, "v_applied": x.v_applied, "theta_ref": x.theta_ref, "controller": x.controller}),
                )?;
                if self.last_mode != Some(x.mode) || x.k % 50 == 0 {
                    self.last_mode = Some(x.mode);
                    send(
                        buf,
                        Topic::Mode,
                        t,
                        &json!({"t": t, "mode": x.mode.as_str(), "index": x.mode.index()}),
                    )?;
                }
                if let Some((name, si)) = x.solver {
                    send(
                        buf,
                        Topic::Solver,
                        t,
                        &json!({"t": t, "k": x.k, "controller": name, "outcome": si.outcome, "iterations": si.iterations, "solve_us": si.solve_ns as f64 * 1e-3}),
                    )?;
                }
                let tm = x.timing;
                send(
                    buf,
                    Topic::Timing,
                    t,
                    &json!({
                        "t": t,
                        "wake_us": tm.wake_ns as f64 * 1e-3,
                        "read_us": tm.read_ns as f64 * 1e-3,
                        "estimate_us": tm.estimate_ns as f64 * 1e-3,
                        "control_us": tm.control_ns as f64 * 1e-3,
                        "write_us": tm.write_ns as f64 * 1e-3,
                        "total_us": tm.total_ns as f64 * 1e-3,
                        "post_write_us": tm.post_write_ns as f64 * 1e-3,
                        "deadline_miss": tm.deadline_miss,
                        "skipped": tm.skipped,
                    }),
                )?;
            }
            Record::Validation(v) => {
                let cause = |c: Option<crate::validate::Rejection>| c.map(|c| c.as_str());
                // JSON has no NaN: a test that did not run is null.
                let fin = |x: f64| x.is_finite().then_some(x);
                send(
                    buf,
                    Topic::Validation,
                    v.t,
                    &json!({
                        "t": v.t,
                        "k": v.k,
                        "theta_ok": v.valid[0],
                        "alpha_ok": v.valid[1],
                        "theta_cause": cause(v.cause[0]),
                        "alpha_cause": cause(v.cause[1]),
                        "theta_run": v.run[0],
                        "alpha_run": v.run[1],
                        "ridden_through": v.ridden_through,
                        "theta_residual": fin(v.residual[0]),
                        "alpha_residual": fin(v.residual[1]),
                        "theta_bound": fin(v.bound[0]),
                        "alpha_bound": fin(v.bound[1]),
                        "latched": v.latched.map(|f| f.as_str()),
                    }),
                )?;
            }
            Record::Transition(tr) => {
                send(
                    buf,
                    Topic::Transition,
                    tr.t,
                    &json!({"t": tr.t, "k": tr.k, "from": tr.from.as_str(), "to": tr.to.as_str(), "reason": tr.reason.to_string()}),
                )?;
                self.last_mode = Some(tr.to);
                send(
                    buf,
                    Topic::Mode,
                    tr.t,
                    &json!({"t": tr.t, "mode": tr.to.as_str(), "index": tr.to.index()}),
                )?;
            }
            Record::Fault { t, k, fault } => {
                send(
                    buf,
                    Topic::Fault,
                    t,
                    &json!({"t": t, "k": k, "fault": fault.as_str()}),
                )?;
            }
            Record::Miss(e) => {
                let us = |ns: i64| ns as f64 * 1e-3;
                let tm = e.timing;
                send(
                    buf,
                    Topic::DeadlineMiss,
                    e.t,
                    &json!({
                        "t": e.t,
                        "k": e.k,
                        "phase": e.phase.as_str(),
                        "late_us": us(e.late_ns),
                        "wake_us": us(tm.wake_ns),
                        "read_us": us(tm.read_ns as i64),
                        "estimate_us": us(tm.estimate_ns as i64),
                        "decide_us": us(tm.control_ns as i64),
                        "write_us": us(tm.write_ns as i64),
                        "prepare_us": us(tm.post_write_ns as i64),
                    }),
                )?;
            }
            Record::End { t, dropped } => {
                let t = if t.is_finite() { t } else { 0.0 };
                send(buf, Topic::Stats, t, &json!({"t": t, "dropped": dropped}))?;
            }
            Record::Live(ev) => send(buf, Topic::LiveEvents, ev.t, &ev.json())?,
            Record::Replan(e) => send(
                buf,
                Topic::Replan,
                e.t,
                &json!({
                    "t": e.t,
                    "k": e.k,
                    "k_request": e.k_request,
                    "k_start": e.k_start,
                    "reason": e.reason.as_str(),
                    "verdict": e.verdict.as_str(),
                    "status": e.status,
                    "start": e.start,
                    "iterations": e.iterations,
                    "solve_us": e.solve_us,
                    "cpu_us": e.cpu_us,
                    // JSON has no NaN: no plan, no cost.
                    "cost": e.cost.is_finite().then_some(e.cost),
                }),
            )?,
            Record::Plan { t, ref plan, .. } => {
                if wants(Topic::Scene) {
                    buf.clear();
                    self.scene
                        .scene(t, plan)
                        .encode(buf)
                        .expect("protobuf into a Vec");
                    out(Topic::Scene, t, buf)?;
                }
                if wants(Topic::Transforms) {
                    buf.clear();
                    self.scene
                        .transforms(t)
                        .encode(buf)
                        .expect("protobuf into a Vec");
                    out(Topic::Transforms, t, buf)?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn definitions_follow_the_topic_order_and_parse() {
        let defs = channel_defs();
        assert_eq!(defs.len(), Topic::ALL.len());
        for (d, t) in defs.iter().zip(Topic::ALL) {
            assert_eq!(d.topic, t);
            assert_eq!(Topic::ALL[t.index()], t);
            match d.schema_encoding.as_str() {
                "jsonschema" => {
                    let v: Value = serde_json::from_slice(&d.schema).unwrap();
                    assert_eq!(v["title"], d.schema_name.as_str());
                    assert_eq!(d.message_encoding, "json");
                }
                "protobuf" => {
                    assert!(d.schema_name.starts_with("foxglove."));
                    assert!(!d.schema.is_empty());
                    assert_eq!(d.message_encoding, "protobuf");
                }
                e => panic!("{e}"),
            }
        }
        assert_eq!(
            defs[Topic::Scene.index()].schema_name,
            "foxglove.SceneUpdate"
        );
        assert_eq!(
            defs[Topic::Transforms.index()].schema_name,
            "foxglove.FrameTransforms"
        );
    }
}
