//! The MCAP log carries the live server's 3D scene, so a log replays in Foxglove's 3D panel
//! as the run looked live: `/scene` (`foxglove.SceneUpdate`) and `/tf`
//! (`foxglove.FrameTransforms`), protobuf with the SDK's schemas, at the scene's decimated
//! rate, from a run without `--live`. The arm's frame turns by the logged measurement, and the
//! MPC's predicted path is drawn while the MPC commands.

use prost::Message as _;
use qube_plant::log::{read_topic, topic};
use qube_runtime::runner::{run_scenario, RunOptions};
use qube_runtime::scenario::ScenarioFile;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// The raw messages of `topic` with their log times [ns], and the channel's schema name.
fn raw(bytes: &[u8], name: &str) -> (Vec<(u64, Vec<u8>)>, String) {
    let mut out = Vec::new();
    let mut schema = String::new();
    for m in mcap::MessageStream::new(bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == name {
            assert_eq!(m.channel.message_encoding, "protobuf");
            let s = m.channel.schema.as_ref().unwrap();
            assert_eq!(s.encoding, "protobuf");
            schema = s.name.clone();
            out.push((m.log_time, m.data.into_owned()));
        }
    }
    (out, schema)
}

#[test]
fn a_log_without_live_has_the_3d_scene() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let sf = ScenarioFile::load(&root.join("scenarios/mpc_balance.toml"))
        .unwrap()
        .with_duration(1.5)
        .unwrap();
    let dir = std::env::temp_dir().join(format!("qube-log-scene-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("run.mcap");
    let opts = RunOptions {
        log: Some(log.clone()),
        ..Default::default()
    };
    let r = run_scenario(&sf, &opts, &AtomicBool::new(false)).unwrap();
    assert!(r.summary.faults.is_empty(), "{:?}", r.summary.faults);
    let bytes = std::fs::read(&log).unwrap();

    let (scene, schema) = raw(&bytes, topic::SCENE);
    assert_eq!(schema, "foxglove.SceneUpdate");
    let (tf, schema) = raw(&bytes, topic::TRANSFORMS);
    assert_eq!(schema, "foxglove.FrameTransforms");
    // 1.5 s at the scene's 30 Hz (every 17th tick of 2 ms): 45 of each, not one per tick
    let every = (1.0 / (qube_runtime::rt::SCENE_HZ * sf.design.Ts)).round() as usize;
    let expect = 750_usize.div_ceil(every);
    assert_eq!(scene.len(), expect, "every {every} ticks");
    assert_eq!(tf.len(), expect);

    // the arm's frame is rotated by the measured theta of the same tick
    let theta: BTreeMap<u64, f64> = read_topic(&log, topic::MEASUREMENT)
        .unwrap()
        .iter()
        .map(|v| {
            let t = v["t"].as_f64().unwrap();
            ((t * 1e9).round() as u64, v["theta"].as_f64().unwrap())
        })
        .collect();
    let controller: BTreeMap<u64, String> = read_topic(&log, topic::COMMAND)
        .unwrap()
        .iter()
        .map(|v| {
            let t = v["t"].as_f64().unwrap();
            let c = v["controller"].as_str().unwrap().to_string();
            ((t * 1e9).round() as u64, c)
        })
        .collect();
    let mut predicted = 0;
    for ((ts, s), (tt, f)) in scene.iter().zip(&tf) {
        assert_eq!(ts, tt);
        let s = foxglove::messages::SceneUpdate::decode(&s[..]).unwrap();
        let ids: Vec<&str> = s.entities.iter().map(|e| e.id.as_str()).collect();
        for id in ["body", "arm", "pendulum", "pendulum_estimate", "prediction"] {
            assert!(ids.contains(&id), "{ids:?}");
        }
        let p = s.entities.iter().find(|e| e.id == "prediction").unwrap();
        // the MPC's predicted path while the MPC commands (the LQR catches first)
        let mpc = controller[ts].starts_with("mpc");
        assert_eq!(!p.lines.is_empty(), mpc, "t {ts}: {}", controller[ts]);
        predicted += usize::from(mpc);
        let f = foxglove::messages::FrameTransforms::decode(&f[..]).unwrap();
        let arm = f
            .transforms
            .iter()
            .find(|x| x.child_frame_id == "arm")
            .unwrap();
        let q = arm.rotation.as_ref().unwrap();
        // a rotation about z by theta: (0, 0, sin(theta/2), cos(theta/2))
        let angle = 2.0 * q.z.atan2(q.w);
        let th = theta[ts];
        assert!(
            (angle - th).abs() < 1e-9 && q.x.abs() < 1e-12 && q.y.abs() < 1e-12,
            "t {ts}: arm frame {angle} rad, measured {th}"
        );
        assert!(f.transforms.iter().any(|x| x.child_frame_id == "pendulum"));
    }
    assert!(predicted > expect / 2, "{predicted} of {expect}");
    let _ = std::fs::remove_dir_all(&dir);
}
