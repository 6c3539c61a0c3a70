//! `qube run --realtime --live` against a real client speaking the Foxglove WebSocket protocol
//! (v1: `foxglove.websocket.v1`, which the Foxglove SDK's server names `foxglove.sdk.v1`;
//! tungstenite): the client connects during the run, subscribes to
//! every advertised channel, decodes the messages of each (JSON against its schema's
//! properties, the scene and transforms as the SDK's protobuf messages), steers (theta_ref by a
//! parameter, limits and weights by `/live/command`, rejected requests answered as errors),
//! and stops the run: 0 V on the last tick, a clean and readable log. Twenty clients come and
//! go and one never reads while the loop keeps its timing; the same works on the emulated SPI
//! device.

use prost::Message as _;
use qube_plant::log::topic;
use qube_runtime::live::COMMAND_TOPIC;
use qube_runtime::telemetry::channels::Topic;
use serde_json::{json, Value};
use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qube-live-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A `qube run ... --live 127.0.0.1:0` child and the address it serves on (from its stderr).
struct Run {
    child: Child,
    url: String,
    stderr: std::sync::mpsc::Receiver<String>,
}

fn start(dir: &Path, args: &[&str]) -> Run {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qube"))
        .current_dir(dir)
        .env("QUBE_EMU_HIL_LOCK_DIR", dir)
        .arg("run")
        .args(args)
        .args(["--live", "127.0.0.1:0", "--json", "--no-plot", "--out"])
        .arg(dir.join("run.mcap"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let err = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    let t0 = Instant::now();
    let url = loop {
        let l = rx
            .recv_timeout(Duration::from_secs(120).saturating_sub(t0.elapsed()))
            .expect("the run prints its live address");
        if let Some(rest) = l.strip_prefix("live: serving ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    Run {
        child,
        url,
        stderr: rx,
    }
}

/// Wait for the run; its JSON summary.
fn finish(run: Run) -> Value {
    let o = run.child.wait_with_output().unwrap();
    let err: Vec<String> = run.stderr.try_iter().collect();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", err.join("\n"));
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

/// A channel the server advertised.
#[derive(Debug, Clone)]
struct Chan {
    topic: String,
    encoding: String,
    /// The JSON schema's property names (JSON channels).
    props: Vec<String>,
}

/// A minimal Foxglove WebSocket protocol client.
struct Fox {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    chans: HashMap<u64, Chan>,
    subs: HashMap<u32, u64>,
    next_sub: u32,
}

enum In {
    Data {
        chan: Chan,
        ts: u64,
        payload: Vec<u8>,
    },
    Op(Value),
}

impl Fox {
    fn connect(url: &str) -> Fox {
        Self::connect_with(url, None)
    }

    /// `rcvbuf`: a receive buffer this small [bytes] (a client that reads slowly or never
    /// fills the server's queue for it at once).
    fn connect_with(url: &str, rcvbuf: Option<i32>) -> Fox {
        // The Foxglove WebSocket protocol v1 under both its names: the SDK's server takes
        // `foxglove.sdk.v1` (the same wire protocol as `foxglove.websocket.v1`, renamed).
        let mut req = url.into_client_request().unwrap();
        req.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            "foxglove.websocket.v1, foxglove.sdk.v1".parse().unwrap(),
        );
        let addr = url.trim_start_matches("ws://");
        let tcp = TcpStream::connect(addr).unwrap();
        if let Some(n) = rcvbuf {
            use std::os::fd::AsRawFd;
            // SAFETY: a valid socket and a pointer to an int of the size given.
            let r = unsafe {
                libc::setsockopt(
                    tcp.as_raw_fd(),
                    libc::SOL_SOCKET,
                    libc::SO_RCVBUF,
                    &n as *const i32 as *const libc::c_void,
                    std::mem::size_of::<i32>() as libc::socklen_t,
                )
            };
            assert_eq!(r, 0);
        }
        let (ws, resp) = tungstenite::client(req, MaybeTlsStream::Plain(tcp)).unwrap();
        assert_eq!(resp.headers()["Sec-WebSocket-Protocol"], "foxglove.sdk.v1");
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
        }
        Fox {
            ws,
            chans: HashMap::new(),
            subs: HashMap::new(),
            next_sub: 1,
        }
    }

    /// The next message (None: nothing within the read timeout; Err: the server closed).
    fn next(&mut self) -> Result<Option<In>, String> {
        match self.ws.read() {
            Ok(Message::Text(t)) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "advertise" {
                    for c in v["channels"].as_array().unwrap() {
                        let schema = c["schema"].as_str().unwrap_or("");
                        let props = if c["schemaEncoding"] == "jsonschema" {
                            let s: Value = serde_json::from_str(schema).unwrap();
                            s["properties"]
                                .as_object()
                                .unwrap()
                                .keys()
                                .cloned()
                                .collect()
                        } else {
                            vec![]
                        };
                        self.chans.insert(
                            c["id"].as_u64().unwrap(),
                            Chan {
                                topic: c["topic"].as_str().unwrap().into(),
                                encoding: c["encoding"].as_str().unwrap().into(),
                                props,
                            },
                        );
                    }
                }
                Ok(Some(In::Op(v)))
            }
            Ok(Message::Binary(b)) => {
                assert_eq!(b[0], 1, "message data opcode");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let ts = u64::from_le_bytes(b[5..13].try_into().unwrap());
                let chan = self.chans[&self.subs[&sub]].clone();
                Ok(Some(In::Data {
                    chan,
                    ts,
                    payload: b[13..].to_vec(),
                }))
            }
            Ok(_) => Ok(None),
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                Ok(None)
            }
            Err(e) => Err(e.to_string()),
        }
    }

    fn send(&mut self, v: Value) {
        self.ws.send(Message::text(v.to_string())).unwrap();
    }

    /// Read until the advertisement has `n` channels.
    fn wait_advertised(&mut self, n: usize) {
        let t0 = Instant::now();
        while self.chans.len() < n {
            assert!(t0.elapsed() < Duration::from_secs(20), "{:?}", self.chans);
            self.next().unwrap();
        }
    }

    fn subscribe(&mut self, topics: &[&str]) {
        let mut subs = Vec::new();
        for (id, c) in &self.chans {
            if topics.is_empty() || topics.contains(&c.topic.as_str()) {
                self.subs.insert(self.next_sub, *id);
                subs.push(json!({"id": self.next_sub, "channelId": id}));
                self.next_sub += 1;
            }
        }
        self.send(json!({"op": "subscribe", "subscriptions": subs}));
    }

    fn advertise_command(&mut self) {
        self.send(json!({"op": "advertise", "channels": [
            {"id": 7, "topic": COMMAND_TOPIC, "encoding": "json", "schemaName": "qube.LiveCommand"}
        ]}));
    }

    fn command(&mut self, v: Value) {
        let mut b = vec![1u8];
        b.extend_from_slice(&7u32.to_le_bytes());
        b.extend_from_slice(v.to_string().as_bytes());
        self.ws.send(Message::binary(b)).unwrap();
    }
}

/// Every channel of the log (the live server advertises the same, from the same definitions).
fn topics() -> Vec<&'static str> {
    Topic::ALL.iter().map(|t| t.name()).collect()
}

/// Channels a run need not publish on: no fault, and (on an idle machine) no deadline miss.
/// Channels that carry messages only when something happens (a fault, a missed deadline, a
/// rejected measurement).
const MAYBE_SILENT: [&str; 4] = [
    topic::FAULT,
    topic::DEADLINE_MISS,
    topic::VALIDATION,
    // live_mpc.toml has no [replan]
    topic::REPLAN,
];

/// Decode one message by its channel; the JSON value for JSON channels.
fn decode(chan: &Chan, payload: &[u8]) -> Option<Value> {
    match chan.encoding.as_str() {
        "json" => {
            let v: Value = serde_json::from_slice(payload).unwrap();
            let o = v.as_object().unwrap();
            for k in o.keys() {
                assert!(
                    chan.props.contains(k),
                    "{}: `{k}` not in its schema",
                    chan.topic
                );
            }
            Some(v)
        }
        "protobuf" => {
            match chan.topic.as_str() {
                topic::SCENE => {
                    let s = foxglove::messages::SceneUpdate::decode(payload).unwrap();
                    let ids: Vec<&str> = s.entities.iter().map(|e| e.id.as_str()).collect();
                    for id in ["body", "arm", "pendulum", "pendulum_estimate", "prediction"] {
                        assert!(ids.contains(&id), "{ids:?}");
                    }
                }
                topic::TRANSFORMS => {
                    let f = foxglove::messages::FrameTransforms::decode(payload).unwrap();
                    assert!(f.transforms.iter().any(|t| t.child_frame_id == "pendulum"));
                }
                t => panic!("unexpected protobuf channel {t}"),
            }
            None
        }
        e => panic!("{}: encoding {e}", chan.topic),
    }
}

/// Connect during a real-time swing-up by the MPC (`live_mpc.toml`: MPC swing-up, LQR catch,
/// MPC balance); see everything; steer; stop.
#[test]
fn live_run_streams_every_channel_obeys_and_stops_cleanly() {
    let dir = scratch("steer");
    let sc = root().join("scenarios/live_mpc.toml");
    let run = start(&dir, &[sc.to_str().unwrap(), "--realtime"]);
    let mut fox = Fox::connect(&run.url);
    fox.wait_advertised(Topic::ALL.len());
    let advertised: Vec<&str> = fox.chans.values().map(|c| c.topic.as_str()).collect();
    for t in topics() {
        assert!(
            advertised.contains(&t),
            "{t} not advertised: {advertised:?}"
        );
    }
    fox.subscribe(&[]);
    fox.advertise_command();
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut statuses: Vec<Value> = Vec::new();
    let mut events: Vec<Value> = Vec::new();
    let mut last_cmd = Value::Null;
    let mut theta = f64::NAN;
    let mut t_meas = 0.0;
    let mut plans = 0usize;
    // step: 0 wait for balance, 1 theta_ref asked, 2 acknowledged (arm following), 3 stop sent
    let mut step = 0;
    let mut t_asked = 0.0;
    let mut ack = Value::Null;
    let mut closed = false;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(60) {
        let m = match fox.next() {
            Ok(Some(m)) => m,
            Ok(None) => continue,
            Err(_) => {
                closed = true;
                break;
            }
        };
        match m {
            In::Data { chan, ts, payload } => {
                *seen.entry(chan.topic.clone()).or_default() += 1;
                let v = decode(&chan, &payload);
                if chan.topic == topic::SCENE {
                    let s = foxglove::messages::SceneUpdate::decode(&payload[..]).unwrap();
                    let p = s.entities.iter().find(|e| e.id == "prediction").unwrap();
                    if !p.lines.is_empty() {
                        plans += 1;
                    }
                }
                let Some(v) = v else { continue };
                if let Some(t) = v["t"].as_f64() {
                    // the message's time is the log's (time since the run's start)
                    assert!(
                        (ts as f64 * 1e-9 - t).abs() < 1e-6,
                        "{} {ts} {v}",
                        chan.topic
                    );
                }
                match chan.topic.as_str() {
                    topic::MEASUREMENT => {
                        theta = v["theta"].as_f64().unwrap();
                        t_meas = v["t"].as_f64().unwrap();
                    }
                    topic::COMMAND => last_cmd = v,
                    topic::LIVE_EVENTS => events.push(v),
                    topic::MODE if step == 0 && v["mode"] == "balance" => {
                        fox.send(json!({"op": "setParameters", "id": "p1",
                            "parameters": [{"name": "theta_ref_deg", "value": 20.0}]}));
                        // refused by the server: above the file's 10 V
                        fox.command(json!({"cmd": "vsat", "value": 12.0}));
                        // applied: lowered
                        fox.command(json!({"cmd": "vsat", "value": 9.0}));
                        fox.command(json!({"cmd": "mpc_weights", "r": 0.2}));
                        step = 1;
                        t_asked = t_meas;
                    }
                    _ => {}
                }
                if step == 2 && (theta.to_degrees() - 20.0).abs() < 3.0 {
                    fox.command(json!({"cmd": "stop"}));
                    step = 3;
                }
                assert!(
                    step != 2 || t_meas - t_asked < 4.0,
                    "the arm did not follow theta_ref: theta {} deg at t {t_meas}",
                    theta.to_degrees()
                );
            }
            In::Op(v) => match v["op"].as_str() {
                Some("status") => statuses.push(v),
                Some("parameterValues") if v["id"] == "p1" => {
                    ack = v;
                    step = 2;
                }
                _ => {}
            },
        }
    }
    assert!(
        closed,
        "the server closed the connection at the end of the run"
    );
    let s = finish(run);
    println!("summary live {}", s["live"]);
    // every channel decoded, except those with nothing to say in this run
    for t in topics() {
        let n = seen.get(t).copied().unwrap_or(0);
        assert!(
            n > 0 || MAYBE_SILENT.contains(&t),
            "no {t} message: {seen:?}"
        );
    }
    assert!(seen[topic::MEASUREMENT] > 1000, "{seen:?}");
    assert!(plans > 10, "the scene shows the MPC's prediction: {plans}");
    // the parameter was answered with its applied value
    let p = &ack["parameters"].as_array().unwrap();
    assert!(
        p.iter()
            .any(|p| p["name"] == "theta_ref_deg" && p["value"] == 20.0),
        "{ack}"
    );
    // the rejected request is an error status, the applied ones are info statuses
    assert!(
        statuses
            .iter()
            .any(|s| s["level"] == 2 && s["message"].as_str().unwrap().contains("never above")),
        "{statuses:?}"
    );
    let applied: Vec<&str> = events
        .iter()
        .filter(|e| e["result"] == "applied")
        .map(|e| e["command"].as_str().unwrap())
        .collect();
    for c in ["theta_ref_deg", "vsat", "mpc_weights", "stop"] {
        assert!(applied.contains(&c), "{c}: {events:?}");
    }
    assert!(
        events.iter().any(|e| e["result"] == "rejected"),
        "{events:?}"
    );
    // the stop: 0 V on its tick, from no controller, then the run ended
    assert_eq!(last_cmd["v_applied"], 0.0, "{last_cmd}");
    assert_eq!(last_cmd["controller"], "none");
    assert_eq!(s["end"], "stopped", "{s}");
    assert!(s["duration_s"].as_f64().unwrap() < 9.0);
    let l = &s["live"];
    assert!(l["clients"].as_u64().unwrap() >= 1);
    assert!(l["commands_applied"].as_u64().unwrap() >= 4, "{l}");
    assert!(l["commands_rejected"].as_u64().unwrap() >= 1, "{l}");
    // a clean log, with the steering events and the scene in it
    let log = dir.join("run.mcap");
    assert!(qube_plant::log::log_is_finalised(&log).unwrap());
    let ev = qube_plant::log::read_topic(&log, topic::LIVE_EVENTS).unwrap();
    assert!(ev.iter().any(|e| e["command"] == "stop"), "{ev:?}");
    let d = qube_plant::log::read_log(&log).unwrap();
    assert!(!d.truncated);
    assert_eq!(d.v_applied.last().copied(), Some(0.0));
    assert!(d.metadata.contains_key("run_summary"));
}

/// Twenty clients come and go (concurrently) and one never reads while the loop keeps its
/// deadlines; a trip angle lowered below the arm's angle latches the fault (seen on /fault).
#[test]
fn clients_come_and_go_and_a_stalled_one_does_not_stall_the_loop() {
    let dir = scratch("churn");
    let sc = root().join("scenarios/swingup_mpc.toml");
    let run = start(&dir, &[sc.to_str().unwrap(), "--realtime"]);
    // the client that never reads: subscribed to everything, a 4 kB receive buffer, its
    // socket never drained during the run
    let mut stalled = Fox::connect_with(&run.url, Some(4096));
    stalled.wait_advertised(Topic::ALL.len());
    stalled.subscribe(&[]);
    let url = run.url.clone();
    let churn: Vec<_> = (0..20)
        .map(|i| {
            let url = url.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(40 * i));
                let mut c = Fox::connect(&url);
                c.wait_advertised(Topic::ALL.len());
                c.subscribe(&[topic::MEASUREMENT, topic::SCENE, topic::TIMING]);
                let mut n = 0;
                let t0 = Instant::now();
                while n < 200 && t0.elapsed() < Duration::from_secs(10) {
                    if let Ok(Some(In::Data { chan, payload, .. })) = c.next() {
                        decode(&chan, &payload);
                        n += 1;
                    }
                }
                if i % 2 == 0 {
                    let _ = c.ws.close(None);
                    let _ = c.ws.flush();
                }
                // odd ones just drop the connection
                n
            })
        })
        .collect();
    let got: Vec<usize> = churn.into_iter().map(|h| h.join().unwrap()).collect();
    assert!(
        got.iter().all(|&n| n == 200),
        "each client got data: {got:?}"
    );
    let mut c = Fox::connect(&run.url);
    c.wait_advertised(Topic::ALL.len());
    c.subscribe(&[
        topic::FAULT,
        topic::LIVE_EVENTS,
        topic::MEASUREMENT,
        topic::MODE,
    ]);
    c.advertise_command();
    let mut fault = Value::Null;
    let mut stop_sent = false;
    let mut sent_trip = false;
    let mut balance = false;
    let t0 = Instant::now();
    loop {
        match c.next() {
            Err(_) => break,
            Ok(Some(In::Data { chan, payload, .. })) => {
                let v = decode(&chan, &payload).unwrap();
                balance |= chan.topic == topic::MODE && v["mode"] == "balance";
                // once balancing, wait a second more, then trip: the arm is off centre
                if chan.topic == topic::MEASUREMENT
                    && balance
                    && !sent_trip
                    && v["t"].as_f64().unwrap() > 3.5
                {
                    let th = v["theta"].as_f64().unwrap().to_degrees().abs();
                    c.command(json!({"cmd": "theta_trip_deg", "value": (th / 2.0).max(0.05)}));
                    sent_trip = true;
                }
                if chan.topic == topic::FAULT {
                    fault = v;
                    if !stop_sent {
                        c.command(json!({"cmd": "stop"}));
                        stop_sent = true;
                    }
                }
            }
            _ => {}
        }
        assert!(t0.elapsed() < Duration::from_secs(40), "run did not stop");
    }
    let s = finish(run);
    // what the stalled client got in the end: its queue overflowed, the server dropped
    let mut received = 0u64;
    while let Ok(Some(m)) = stalled.next() {
        if let In::Data { .. } = m {
            received += 1;
        }
    }
    let l = &s["live"];
    println!(
        "tick_us {}  wake_us {}  deadline_misses {}  live {l}  stalled client received {received}",
        s["tick_us"], s["wake_us"], s["deadline_misses"]
    );
    assert_eq!(fault["fault"], "theta_limit", "{fault}");
    assert!(l["clients"].as_u64().unwrap() >= 22, "{l}");
    assert!(l["max_clients"].as_u64().unwrap() >= 3, "{l}");
    assert!(
        received < l["messages"].as_u64().unwrap() / 2,
        "the stalled client was really behind: {received} of {}",
        l["messages"]
    );
    // The loop never waited: its queue to the server never filled (the server kept up while a
    // client stalled) and the read-to-write time stayed that of an MPC tick. Deadline misses
    // are printed, not asserted: on a shared virtual machine the wake-up alone misses by
    // milliseconds with or without --live (docs/benchmarks.md compares the two runs).
    assert_eq!(
        l["dropped_records"], 0,
        "the loop's queue to the server never filled"
    );
    assert!(s["tick_us"]["p99"].as_f64().unwrap() < 200.0, "{s}");
    assert_eq!(s["end"], "stopped");
}

/// The same server on the emulated SPI device (real-time clock): counts and angles arrive, a
/// stop ends the run and the driver disarms.
#[test]
fn live_works_with_the_emulated_spi_device() {
    let dir = scratch("spi");
    let sc = root().join("scenarios/swingup.toml");
    let run = start(
        &dir,
        &[
            sc.to_str().unwrap(),
            "--device",
            "spi",
            "--emulate",
            "--realtime",
        ],
    );
    let mut c = Fox::connect(&run.url);
    c.wait_advertised(Topic::ALL.len());
    c.subscribe(&[topic::MEASUREMENT, topic::MODE]);
    c.advertise_command();
    let mut n = 0;
    let mut moved = false;
    let mut stopped = false;
    let mut first: Option<Instant> = None;
    let t0 = Instant::now();
    let closed = loop {
        match c.next() {
            Err(e) => break e,
            Ok(Some(In::Data { chan, payload, .. })) if chan.topic == topic::MEASUREMENT => {
                let v = decode(&chan, &payload).unwrap();
                n += 1;
                moved |= v["enc1"].as_i64().unwrap().abs() > 100;
                let since = first.get_or_insert_with(Instant::now).elapsed();
                // 1500 samples (3 s), or 5 s of the run if a loaded machine made the server
                // drop some of this slow (debug-built) client's oldest messages.
                if !stopped && (n == 1500 || since > Duration::from_secs(5)) {
                    c.command(json!({"cmd": "stop"}));
                    stopped = true;
                }
            }
            _ => {}
        }
        assert!(t0.elapsed() < Duration::from_secs(40), "run did not stop");
    };
    let s = finish(run);
    assert!(
        stopped,
        "the server closed after {n} samples ({closed}): {s}"
    );
    assert!(n >= 500, "{n} samples: {s}");
    assert!(moved, "the pendulum encoder counted the swing: {s}");
    assert_eq!(s["end"], "stopped", "{s}");
    assert_eq!(s["device"]["state"], "Disabled", "{s}");
    assert_eq!(s["live"]["commands_applied"], 1);
}

/// The figure of docs/benchmarks.md: the real-time `swingup_mpc.toml` run (10 s) without
/// `--live` and with one client subscribed to every channel and reading all, alternately,
/// `QUBE_LIVE_PAIRS` pairs (default 3). The medians of the runs' tick p99 (read-to-write) must
/// agree within 5 us, and no deadline miss of a live run may be charged to a phase of the
/// loop's own work (read, estimate, decide, write, prepare: where the command hook and the
/// tap's push run); the misses charged to the wake-up (the host's scheduling, which `--live`
/// does not touch: its threads keep off the loop's CPU) are printed for both runs, as is the
/// machine's load. Long and sensitive to the machine's load: `cargo test --release -p qube
/// --test live -- --ignored --nocapture live_tick_timing`.
#[test]
#[ignore]
fn live_tick_timing_matches_a_run_without_live() {
    let dir = scratch("timing");
    let sc = root().join("scenarios/swingup_mpc.toml");
    let sc = sc.to_str().unwrap();
    let plain = || {
        let o = Command::new(env!("CARGO_BIN_EXE_qube"))
            .current_dir(&dir)
            .args(["run", sc, "--realtime", "--json", "--no-plot", "--out"])
            .arg(dir.join("plain.mcap"))
            .output()
            .unwrap();
        assert!(o.status.success());
        serde_json::from_slice::<Value>(&o.stdout).unwrap()
    };
    let live = || {
        let run = start(&dir, &[sc, "--realtime"]);
        let mut c = Fox::connect(&run.url);
        c.wait_advertised(Topic::ALL.len());
        c.subscribe(&[]);
        let mut n = 0u64;
        loop {
            match c.next() {
                Err(_) => break,
                Ok(Some(In::Data { .. })) => n += 1,
                _ => {}
            }
        }
        let s = finish(run);
        (s, n)
    };
    let load = || {
        std::fs::read_to_string("/proc/loadavg")
            .map(|l| l.split_whitespace().next().unwrap_or("?").to_string())
            .unwrap_or_else(|_| "?".into())
    };
    let pairs: usize = std::env::var("QUBE_LIVE_PAIRS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let (mut p99_plain, mut p99_live) = (Vec::new(), Vec::new());
    let (mut wake_plain, mut wake_live) = (0u64, 0u64);
    let (mut own_plain, mut own_live) = (0u64, 0u64);
    // the misses charged to the wake-up, and to the loop's own phases
    let misses = |s: &Value| {
        let m = &s["misses_by_phase"];
        let own = ["read", "estimate", "decide", "write", "prepare"]
            .iter()
            .map(|p| m[p].as_u64().unwrap())
            .sum::<u64>();
        (m["wake"].as_u64().unwrap(), own)
    };
    for i in 0..pairs {
        let l0 = load();
        let a = plain();
        let (b, received) = live();
        let f = |s: &Value, k: &str, q: &str| s[k][q].as_f64().unwrap();
        let (wa, oa) = misses(&a);
        let (wb, ob) = misses(&b);
        println!(
            "pair {i} (load {l0} -> {}): plain tick p50 {:.2} p99 {:.2} max {:.1} us, wake p99 {:.1} us, \
             misses wake {wa} own {oa} | live tick p50 {:.2} p99 {:.2} max {:.1} us, wake p99 {:.1} us, \
             misses wake {wb} own {ob}, client received {received} of {} messages, queue dropped {}",
            load(),
            f(&a, "tick_us", "p50"),
            f(&a, "tick_us", "p99"),
            f(&a, "tick_us", "max"),
            f(&a, "wake_us", "p99"),
            f(&b, "tick_us", "p50"),
            f(&b, "tick_us", "p99"),
            f(&b, "tick_us", "max"),
            f(&b, "wake_us", "p99"),
            b["live"]["messages"],
            b["live"]["dropped_records"],
        );
        p99_plain.push(f(&a, "tick_us", "p99"));
        p99_live.push(f(&b, "tick_us", "p99"));
        wake_plain += wa;
        wake_live += wb;
        own_plain += oa;
        own_live += ob;
        assert_eq!(b["live"]["dropped_records"], 0);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mp, ml) = (median(&mut p99_plain), median(&mut p99_live));
    println!(
        "median tick p99: plain {mp:.2} us, live {ml:.2} us (diff {:+.2}); deadline misses \
         (wake / own phases): plain {wake_plain} / {own_plain}, live {wake_live} / {own_live}",
        ml - mp
    );
    assert!((ml - mp).abs() <= 5.0, "tick p99 {ml} vs {mp}");
    assert_eq!(
        own_live, 0,
        "deadline misses in the loop's own phases with --live"
    );
}

/// `--live` mistakes are one clear line: the address took the file, an address that is none.
#[test]
fn live_flag_mistakes_are_named() {
    let sc = root().join("scenarios/swingup.toml");
    let sc = sc.to_str().unwrap();
    let err = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_qube"))
            .arg("run")
            .args(args)
            .output()
            .unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).trim().to_string()
    };
    let e = err(&["--live", sc]);
    assert!(e.contains("put --live after the scenario file"), "{e}");
    assert_eq!(e.lines().count(), 1, "{e}");
    let e = err(&[sc, "--live", "8765"]);
    assert!(e.contains("--live 8765: expected host:port"), "{e}");
}
