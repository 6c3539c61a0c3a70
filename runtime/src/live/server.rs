//! The Foxglove WebSocket server of a live run, off the loop's thread:
//!
//! * a drain thread (`qube-live`) pops the loop's records from the tap queue, encodes them with
//!   the log's [`Encoder`] (only for channels a client subscribed to) and logs them on the
//!   SDK's raw channels, which queue them per client (a slow client loses its oldest messages;
//!   nothing here waits for the network);
//! * the SDK's own tokio runtime (one worker thread, `qube-live-ws`) serves the clients;
//! * steering: `/live/command` messages (client publish) and parameter sets are validated here
//!   and queued to the loop (rtrb); the loop's [`LiveEvent`]s come back through the tap, and
//!   each answers its request: a status to the client that sent it, the new parameter values
//!   to the one that set them and to every parameter subscriber.

use super::command::{event_json, Command, LiveEvent, RawRequest, Rejection, Request, Steerable};
use crate::telemetry::channels::{channel_defs, Encoder, Topic};
use crate::telemetry::scene::SceneGeometry;
use crate::telemetry::Record;
use foxglove::websocket::{
    AnyClient, Capability, Client, ClientChannel, GetParametersResponder, Parameter,
    ParameterHandler, ParameterValue, ServerListener, SetParametersResponder, Status,
};
use foxglove::{Context, PartialMetadata, RawChannel, Schema, WebSocketServerHandle};
use rtrb::{Consumer, Producer};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// The client channel that steering requests are published on.
pub const COMMAND_TOPIC: &str = "/live/command";

/// How long the server keeps serving after the run's last record, so clients receive it.
const LINGER: Duration = Duration::from_millis(300);

/// The longest the server waits for its clients to close at the end of the run.
const STOP_WAIT: Duration = Duration::from_secs(2);

/// Counters of the server (read by the run summary).
#[derive(Debug, Default)]
pub struct Stats {
    pub connected: AtomicUsize,
    pub clients: AtomicU64,
    pub max_clients: AtomicUsize,
    pub messages: AtomicU64,
    pub applied: AtomicU64,
    pub refused: AtomicU64,
    pub rejected: AtomicU64,
    /// The tap's drops, from its final record.
    pub dropped: AtomicU64,
}

/// The parameters' current values (what `getParameters` answers).
#[derive(Debug, Clone)]
struct Values {
    /// The live override [deg], or None (the scenario's reference).
    theta_ref_deg: Option<f64>,
    /// The scenario's reference when it is a constant [deg] (shown while it is followed).
    file_theta_ref_deg: f64,
    stabiliser: &'static str,
    mpcs: Vec<super::MpcWeights>,
    vsat: f64,
    theta_trip_deg: f64,
    run: &'static str,
}

impl Values {
    fn apply(&mut self, c: &Command) {
        match *c {
            Command::ThetaRef(v) => self.theta_ref_deg = v.map(f64::to_degrees),
            Command::Start => self.run = "running",
            Command::Stop => self.run = "stopping",
            Command::Reswing | Command::Replan => {}
            Command::Stabiliser { name, .. } => self.stabiliser = name,
            Command::MpcWeights { controller, q, r } => {
                for m in self.mpcs.iter_mut() {
                    if controller.is_none_or(|c| c == m.0) {
                        m.1 = q.unwrap_or(m.1);
                        m.2 = r.unwrap_or(m.2);
                    }
                }
            }
            Command::Vsat(v) => self.vsat = v,
            Command::ThetaTrip(d) => self.theta_trip_deg = d,
        }
    }

    fn parameters(&self, names: &[String]) -> Vec<Parameter> {
        let mut all = vec![
            Parameter::float64(
                "theta_ref_deg",
                self.theta_ref_deg.unwrap_or(self.file_theta_ref_deg),
            ),
            Parameter::string(
                "theta_ref_source",
                if self.theta_ref_deg.is_some() {
                    "live"
                } else {
                    "file"
                },
            ),
            Parameter::string("run", self.run),
            Parameter::string("stabiliser", self.stabiliser),
            Parameter::float64("vsat", self.vsat),
            Parameter::float64("theta_trip_deg", self.theta_trip_deg),
        ];
        for (name, q, r) in &self.mpcs {
            all.push(Parameter::float64_array(format!("{name}.q"), *q));
            all.push(Parameter::float64(format!("{name}.r"), *r));
        }
        if names.is_empty() {
            all
        } else {
            all.into_iter()
                .filter(|p| names.contains(&p.name))
                .collect()
        }
    }
}

fn to_json(v: &ParameterValue) -> serde_json::Value {
    match v {
        ParameterValue::Integer(i) => serde_json::json!(i),
        ParameterValue::Float64(f) => serde_json::json!(f),
        ParameterValue::Bool(b) => serde_json::json!(b),
        ParameterValue::String(s) => serde_json::json!(s),
        ParameterValue::Array(a) => a.iter().map(to_json).collect(),
        ParameterValue::Dict(d) => d.iter().map(|(k, v)| (k.clone(), to_json(v))).collect(),
    }
}

/// A parameter set waiting for the loop's answers.
struct Batch {
    seqs: Vec<u32>,
    names: Vec<String>,
    client: AnyClient,
    responder: SetParametersResponder,
}

#[derive(Default)]
struct Waiting {
    /// `/live/command` requests: the client to answer.
    status: HashMap<u32, Client>,
    batches: Vec<Batch>,
}

/// Steering state shared by the listener, the parameter handler and the drain thread.
struct Steer {
    steerable: Steerable,
    tx: Mutex<Producer<Request>>,
    seq: AtomicU32,
    waiting: Mutex<Waiting>,
    values: Mutex<Values>,
}

struct Shared {
    channels: Vec<Arc<RawChannel>>,
    stats: Arc<Stats>,
    steer: Option<Steer>,
    handle: Mutex<Option<WebSocketServerHandle>>,
    /// Time of the last record seen [ns since the run's start] (stamps server-side events).
    last_ns: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn ns(t: f64) -> u64 {
    if t.is_finite() && t > 0.0 {
        (t * 1e9).round() as u64
    } else {
        0
    }
}

impl Shared {
    /// Publish a server-side rejection on `/live/events` and count it.
    fn reject(&self, command: &str, value: serde_json::Value, reason: &Rejection) {
        self.stats.rejected.fetch_add(1, Ordering::Relaxed);
        let ns = self.last_ns.load(Ordering::Relaxed);
        let ev = event_json(
            ns as f64 * 1e-9,
            None,
            0,
            command,
            value,
            "rejected",
            &reason.to_string(),
        );
        self.channels[Topic::LiveEvents.index()].log_with_meta(
            ev.to_string().as_bytes(),
            PartialMetadata { log_time: Some(ns) },
        );
    }

    /// Validate a request; the command, or the rejection (already published and counted).
    fn check(&self, steer: &Steer, r: &RawRequest) -> Result<Command, Rejection> {
        steer.steerable.validate(r).inspect_err(|e| {
            self.reject(&r.cmd, r.value.clone(), e);
        })
    }

    /// Queue commands to the loop and register their answer with `wait` (under the lock, so
    /// an answer cannot arrive first). The sequence numbers, or why the queue refused.
    fn submit(
        &self,
        steer: &Steer,
        cmds: &[Command],
        wait: impl FnOnce(&mut Waiting, &[u32]),
    ) -> Result<Vec<u32>, Rejection> {
        let mut w = lock(&steer.waiting);
        let mut tx = lock(&steer.tx);
        if tx.slots() < cmds.len() {
            return Err(Rejection::QueueFull);
        }
        let mut seqs = Vec::with_capacity(cmds.len());
        for &cmd in cmds {
            let seq = steer.seq.fetch_add(1, Ordering::Relaxed) + 1;
            tx.push(Request { seq, cmd })
                .map_err(|_| Rejection::QueueFull)?;
            seqs.push(seq);
        }
        wait(&mut w, &seqs);
        Ok(seqs)
    }

    /// The loop answered request `ev.seq`.
    fn answer(&self, ev: &LiveEvent) {
        let Some(steer) = &self.steer else { return };
        let what = format!("{} {}", ev.command.name(), ev.command.value_json());
        let params = match ev.outcome {
            Ok(()) => {
                self.stats.applied.fetch_add(1, Ordering::Relaxed);
                let mut v = lock(&steer.values);
                v.apply(&ev.command);
                Some(v.parameters(&[]))
            }
            Err(_) => {
                self.stats.refused.fetch_add(1, Ordering::Relaxed);
                None
            }
        };
        let mut w = lock(&steer.waiting);
        if let Some(c) = w.status.remove(&ev.seq) {
            c.send_status(match ev.outcome {
                Ok(()) => Status::info(format!("applied at t = {:.3} s: {what}", ev.t)),
                Err(e) => Status::error(format!("refused: {what}: {e}")),
            });
        }
        let mut done = Vec::new();
        for (i, b) in w.batches.iter_mut().enumerate() {
            b.seqs.retain(|&s| s != ev.seq);
            if b.seqs.is_empty() {
                done.push(i);
            }
        }
        let values = lock(&steer.values).clone();
        for i in done.into_iter().rev() {
            let b = w.batches.swap_remove(i);
            if let Err(e) = ev.outcome {
                b.client.send_error(format!("refused: {what}: {e}"));
            }
            b.responder.respond(values.parameters(&b.names));
        }
        drop(w);
        if let Some(p) = params {
            if let Some(h) = lock(&self.handle).as_ref() {
                h.publish_parameter_values(p);
            }
        }
    }

    /// The run ended: answer whatever still waits.
    fn abandon(&self) {
        let Some(steer) = &self.steer else { return };
        let mut w = lock(&steer.waiting);
        for (_, c) in w.status.drain() {
            c.send_status(Status::error(
                "the run ended before the command was applied",
            ));
        }
        let values = lock(&steer.values).clone();
        for b in w.batches.drain(..) {
            b.client
                .send_error("the run ended before the parameter was applied");
            b.responder.respond(values.parameters(&b.names));
        }
    }
}

struct Listener(Arc<Shared>);

impl ServerListener for Listener {
    fn on_client_connect(&self) {
        let s = &self.0.stats;
        s.clients.fetch_add(1, Ordering::Relaxed);
        let n = s.connected.fetch_add(1, Ordering::Relaxed) + 1;
        s.max_clients.fetch_max(n, Ordering::Relaxed);
    }

    fn on_client_disconnect(&self) {
        let _ = self
            .0
            .stats
            .connected
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| {
                Some(n.saturating_sub(1))
            });
    }

    fn on_client_advertise(&self, client: Client, channel: &ClientChannel) {
        if channel.topic != COMMAND_TOPIC {
            client.send_status(Status::warning(format!(
                "{}: qube takes steering requests on {COMMAND_TOPIC} only",
                channel.topic
            )));
        }
    }

    fn on_message_data(&self, client: Client, channel: &ClientChannel, payload: &[u8]) {
        let sh = &self.0;
        if channel.topic != COMMAND_TOPIC {
            return;
        }
        let Some(steer) = &sh.steer else {
            client.send_status(Status::error(
                "this run is watch-only ([live] steer = false)",
            ));
            return;
        };
        let raw = match Steerable::parse(payload) {
            Ok(r) => r,
            Err(e) => {
                sh.reject("?", serde_json::Value::Null, &e);
                client.send_status(Status::error(e.to_string()));
                return;
            }
        };
        let cmd = match sh.check(steer, &raw) {
            Ok(c) => c,
            Err(e) => {
                client.send_status(Status::error(e.to_string()));
                return;
            }
        };
        let c2 = client.clone();
        if let Err(e) = sh.submit(steer, &[cmd], move |w, seqs| {
            w.status.insert(seqs[0], c2);
        }) {
            sh.reject(&raw.cmd, raw.value.clone(), &e);
            client.send_status(Status::error(e.to_string()));
        }
    }
}

struct Params(Arc<Shared>);

impl ParameterHandler for Params {
    fn get(
        &self,
        _client: AnyClient,
        names: Vec<String>,
        _request_id: Option<String>,
        responder: GetParametersResponder,
    ) {
        match &self.0.steer {
            Some(s) => responder.respond(lock(&s.values).parameters(&names)),
            None => responder.respond(Vec::new()),
        }
    }

    fn set(
        &self,
        client: AnyClient,
        parameters: Vec<Parameter>,
        _request_id: Option<String>,
        responder: SetParametersResponder,
    ) {
        let sh = &self.0;
        let Some(steer) = &sh.steer else {
            client.send_error("this run is watch-only ([live] steer = false)");
            responder.respond(Vec::new());
            return;
        };
        let names: Vec<String> = parameters.iter().map(|p| p.name.clone()).collect();
        let mut cmds = Vec::new();
        for p in &parameters {
            let value = p.value.as_ref().map_or(serde_json::Value::Null, to_json);
            let Some(raw) = steer.steerable.from_parameter(&p.name, value.clone()) else {
                let e = Rejection::NotAParameter(p.name.clone());
                sh.reject(&p.name, value, &e);
                client.send_error(e.to_string());
                continue;
            };
            match sh.check(steer, &raw) {
                Ok(c) => cmds.push(c),
                Err(e) => client.send_error(e.to_string()),
            }
        }
        if cmds.is_empty() {
            responder.respond(lock(&steer.values).parameters(&names));
            return;
        }
        let c2 = client.clone();
        let names2 = names.clone();
        // The responder moves into the batch only when the commands are queued.
        let slot = Mutex::new(Some(responder));
        let r = sh.submit(steer, &cmds, |w, seqs| {
            if let Some(responder) = lock(&slot).take() {
                w.batches.push(Batch {
                    seqs: seqs.to_vec(),
                    names: names2,
                    client: c2,
                    responder,
                });
            }
        });
        if let Err(e) = r {
            sh.reject("parameters", serde_json::json!(names), &e);
            client.send_error(e.to_string());
            if let Some(responder) = lock(&slot).take() {
                responder.respond(lock(&steer.values).parameters(&names));
            }
        }
    }
}

/// What the live server needs to know about the run.
pub(crate) struct ServerSetup {
    pub host: String,
    pub port: u16,
    pub name: String,
    pub backlog: usize,
    pub geometry: SceneGeometry,
    /// `Some`: steering on, with its limits, the command queue and the initial values.
    pub steer: Option<(Steerable, Producer<Request>, bool, f64)>,
}

/// A running server.
pub(crate) struct Server {
    rt: Option<tokio::runtime::Runtime>,
    /// The channels' context: the clients are its sinks while it lives.
    ctx: Option<Arc<Context>>,
    drain: Option<JoinHandle<()>>,
    shared: Arc<Shared>,
    pub stats: Arc<Stats>,
    pub port: u16,
}

/// Why the live server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The server's async runtime could not start.
    #[error("cannot start the live server's runtime: {0}")]
    Runtime(#[source] std::io::Error),
    /// A log channel could not be advertised.
    #[error("live channel {topic}: {message}")]
    Channel {
        /// The channel's topic.
        topic: &'static str,
        /// The server library's reason.
        message: String,
    },
    /// The address could not be served (bound).
    #[error("cannot serve: {0}")]
    Serve(String),
    /// The drain thread could not be started.
    #[error("cannot spawn the live drain thread: {0}")]
    Spawn(#[source] std::io::Error),
}

impl Server {
    /// Bind, advertise the log's channels and start the drain thread on `rx`.
    pub fn start(setup: ServerSetup, rx: Consumer<Record>) -> Result<Self, ServerError> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("qube-live-ws")
            // Off the loop's CPU (crate::rt::placement); a refusal leaves it where it is.
            .on_thread_start(|| {
                let _ = crate::rt::placement::keep_off_loop_cpu();
            })
            .enable_io()
            .enable_time()
            .build()
            .map_err(ServerError::Runtime)?;
        let ctx = Context::new();
        let mut channels = Vec::new();
        for d in channel_defs() {
            channels.push(
                ctx.channel_builder(d.topic.name())
                    .message_encoding(d.message_encoding.clone())
                    .schema(Schema::new(d.schema_name, d.schema_encoding, d.schema))
                    .build_raw()
                    .map_err(|e| ServerError::Channel {
                        topic: d.topic.name(),
                        message: e.to_string(),
                    })?,
            );
        }
        let stats = Arc::new(Stats::default());
        let steer = setup.steer.map(|(steerable, tx, held, file_ref_deg)| {
            let values = Values {
                theta_ref_deg: None,
                file_theta_ref_deg: file_ref_deg,
                stabiliser: steerable.stabilisers.first().copied().unwrap_or("none"),
                mpcs: steerable.mpcs.clone(),
                vsat: steerable.vsat_max,
                theta_trip_deg: steerable.theta_trip_max_deg,
                run: if held { "held" } else { "running" },
            };
            Steer {
                steerable,
                tx: Mutex::new(tx),
                seq: AtomicU32::new(0),
                waiting: Mutex::new(Waiting::default()),
                values: Mutex::new(values),
            }
        });
        let steering = steer.is_some();
        let shared = Arc::new(Shared {
            channels,
            stats: stats.clone(),
            steer,
            handle: Mutex::new(None),
            last_ns: AtomicU64::new(0),
        });
        let mut server = ctx
            .websocket_server()
            .name(setup.name)
            .bind(setup.host, setup.port)
            .message_backlog_size(setup.backlog)
            .listener(Arc::new(Listener(shared.clone())))
            .tokio_runtime(rt.handle());
        if steering {
            server = server
                .capabilities([Capability::ClientPublish])
                .supported_encodings(["json"])
                .parameter_handler(Arc::new(Params(shared.clone())));
        }
        let handle = server
            .start_blocking()
            .map_err(|e| ServerError::Serve(e.to_string()))?;
        let port = handle.port();
        *lock(&shared.handle) = Some(handle);
        let sh = shared.clone();
        let geometry = setup.geometry;
        let drain =
            crate::rt::placement::spawn_non_loop("qube-live", move || drain(rx, sh, geometry))
                .map_err(ServerError::Spawn)?;
        Ok(Self {
            rt: Some(rt),
            ctx: Some(ctx),
            drain: Some(drain),
            shared,
            stats,
            port,
        })
    }

    /// After the run (the tap closed): send what is left, answer what waits, stop serving.
    pub fn finish(mut self) {
        if let Some(d) = self.drain.take() {
            let _ = d.join();
        }
        self.shared.abandon();
        std::thread::sleep(LINGER);
        if let Some(h) = lock(&self.shared.handle).take() {
            // A graceful stop waits for the clients' tasks; a client that stopped reading
            // must not hold the end of the run, so the wait is bounded (then they are aborted).
            let stop = h.stop();
            if let Some(rt) = self.rt.as_ref() {
                let _ = rt.block_on(async { tokio::time::timeout(STOP_WAIT, stop.wait()).await });
            }
        }
        self.ctx.take();
        if let Some(rt) = self.rt.take() {
            rt.shutdown_timeout(Duration::from_secs(1));
        }
    }
}

fn drain(mut rx: Consumer<Record>, sh: Arc<Shared>, geometry: SceneGeometry) {
    let mut enc = Encoder::new(geometry);
    loop {
        let mut got = 0usize;
        while let Ok(r) = rx.pop() {
            got += 1;
            match r {
                Record::Live(ev) => sh.answer(&ev),
                Record::End { dropped, .. } => sh.stats.dropped.store(dropped, Ordering::Relaxed),
                Record::Tick(ref x) => sh.last_ns.store(ns(x.t), Ordering::Relaxed),
                _ => {}
            }
            let _ = enc.encode(
                &r,
                |t| sh.channels[t.index()].has_sinks(),
                |t, time, bytes| {
                    sh.channels[t.index()].log_with_meta(
                        bytes,
                        PartialMetadata {
                            log_time: Some(ns(time)),
                        },
                    );
                    sh.stats.messages.fetch_add(1, Ordering::Relaxed);
                    Ok::<(), ()>(())
                },
            );
        }
        if got == 0 {
            if rx.is_abandoned() && rx.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}
