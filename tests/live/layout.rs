//! The shipped Foxglove layout (`docs/foxglove_layout.json`) matches the channels: every topic
//! it draws is a channel of the log and the live server, every field it plots is in that
//! channel's schema, its publish panels send requests the server accepts, and its panel tree
//! places every configured panel.

use qube_runtime::live::{Steerable, COMMAND_TOPIC};
use qube_runtime::telemetry::channels::channel_defs;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};

fn leaves(v: &Value, out: &mut BTreeSet<String>) {
    match v {
        Value::String(s) => {
            out.insert(s.clone());
        }
        Value::Object(o) => {
            for k in ["first", "second"] {
                leaves(&o[k], out);
            }
        }
        _ => panic!("bad layout node {v}"),
    }
}

#[test]
fn the_shipped_layout_draws_existing_channels_and_fields() {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/foxglove_layout.json"),
    )
    .unwrap();
    let layout: Value = serde_json::from_str(&text).unwrap();
    // topic -> JSON schema properties (empty for the protobuf channels)
    let mut fields: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for d in channel_defs() {
        fields.insert(d.topic.name().to_string(), d.fields());
    }
    let check_path = |p: &str| {
        let topic = fields
            .keys()
            .filter(|t| p.starts_with(&format!("{t}.")))
            .max_by_key(|t| t.len())
            .unwrap_or_else(|| panic!("{p}: no such channel"));
        let field = p[topic.len() + 1..].split('.').next().unwrap();
        assert!(
            fields[topic].iter().any(|f| f == field),
            "{p}: `{field}` not in {topic}'s schema {:?}",
            fields[topic]
        );
    };
    let steer = Steerable {
        theta_ref_max_deg: 45.0,
        stabilisers: vec!["file"],
        mpcs: vec![],
        vsat_max: 10.0,
        theta_trip_max_deg: 120.0,
    };
    let configs = layout["configById"].as_object().unwrap();
    let mut kinds = BTreeSet::new();
    for (id, c) in configs {
        let kind = id.split('!').next().unwrap();
        kinds.insert(kind.to_string());
        match kind {
            "Plot" | "StateTransitions" => {
                for p in c["paths"].as_array().unwrap() {
                    check_path(p["value"].as_str().unwrap());
                }
            }
            "3D" => {
                for t in c["topics"].as_object().unwrap().keys() {
                    assert!(fields.contains_key(t), "{id}: {t}");
                }
                assert_eq!(c["followTfFrame"], "base");
            }
            "RawMessages" => {
                assert!(
                    fields.contains_key(c["topicPath"].as_str().unwrap()),
                    "{id}"
                )
            }
            "Publish" => {
                assert_eq!(c["topicName"], COMMAND_TOPIC);
                let req = Steerable::parse(c["value"].as_str().unwrap().as_bytes()).unwrap();
                steer.validate(&req).unwrap_or_else(|e| panic!("{id}: {e}"));
            }
            "Parameters" => {}
            k => panic!("{id}: unexpected panel kind {k}"),
        }
    }
    for k in ["3D", "Plot", "StateTransitions", "Parameters", "Publish"] {
        assert!(kinds.contains(k), "the layout has a {k} panel");
    }
    let mut placed = BTreeSet::new();
    leaves(&layout["layout"], &mut placed);
    let configured: BTreeSet<String> = configs.keys().cloned().collect();
    assert_eq!(placed, configured);
    // theta, alpha, V, mode and the MPC's timing are plotted
    for p in [
        "/measurement.theta",
        "/estimate.alpha_up",
        "/command.v_applied",
        "/mode.mode",
        "/solver.solve_us",
    ] {
        assert!(text.contains(p), "{p}");
    }
}
