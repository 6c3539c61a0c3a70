//! Live: watch and steer a running loop from Foxglove (the lab PC's "external mode").
//!
//! `qube run FILE --live [ADDR]` (or a `[live]` table, [`LiveSpec`]) serves the Foxglove
//! WebSocket protocol (`foxglove.websocket.v1`, the Foxglove SDK's server) with the log's
//! channels and schemas ([`crate::telemetry::channels`]), the 3D scene included, so a layout
//! made on a log works live and vice versa.
//!
//! The loop never waits for the network: it pushes its records into a second lock-free queue
//! (the telemetry's tap), which a server thread drains (`server`); a full queue drops and
//! counts, and each client has its own bounded backlog. Steering goes the other way: requests
//! (`/live/command` messages or parameter sets) are validated on the server's side against the
//! scenario's limits ([`command::Steerable`]), queued lock-free into the loop and applied at a
//! tick boundary ([`hook::SteeringHook`]); the loop answers each with an event that is logged
//! (`/live/events`) and sent back to the client.

pub mod command;
pub mod config;
pub mod hook;
mod server;

pub use command::{Command, LiveEvent, RawRequest, Request, Steerable};
pub use config::{LiveSpec, DEFAULT_ADDR};
pub use server::COMMAND_TOPIC;

use crate::rt::Engine;
use crate::scenario::{ScenarioFile, SwingUpSpec};
use crate::scenario_mpc::{BalanceSpec, MpcSpec};
use crate::signal::Signal;
use crate::telemetry::scene::SceneGeometry;
use rtrb::RingBuffer;
use serde::Serialize;
use std::sync::atomic::Ordering;

/// A live server's part of the run summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiveSummary {
    /// Where it served, e.g. `ws://127.0.0.1:8765`.
    pub url: String,
    /// Clients that connected during the run, and the most at once.
    pub clients: u64,
    /// Most clients connected at once.
    pub max_clients: usize,
    /// Messages handed to the clients' queues.
    pub messages: u64,
    /// Records the loop's queue to the server dropped (the loop never waited).
    pub dropped_records: u64,
    /// Steering requests the loop applied, refused (its state did not allow them), and that
    /// the server rejected (invalid or beyond the file's limits).
    pub commands_applied: u64,
    /// Requests the loop refused (its state did not allow them).
    pub commands_refused: u64,
    /// Requests the server rejected (invalid or beyond the file's limits).
    pub commands_rejected: u64,
}

/// A live server attached to one run.
pub struct Live {
    server: server::Server,
    url: String,
    notes: Vec<String>,
}

/// An MPC of the stack by name, with its stage weights `q` and `r`.
pub type MpcWeights = (&'static str, [f64; 4], f64);

/// The MPCs of the scenario's stack with their weights as built.
fn mpc_weights(sf: &ScenarioFile, realtime: bool) -> Result<Vec<MpcWeights>, LiveError> {
    let c = &sf.scenario.controller;
    let mut out = Vec::new();
    if let Some(SwingUpSpec::Mpc(spec)) = &c.swingup {
        let s = crate::scenario_mpc::settings(spec, realtime)
            .map_err(|e| LiveError::Mpc(e.to_string()))?;
        out.push(("mpc-swingup", s.q, s.r));
    }
    if let Some(BalanceSpec::Mpc {
        theta_ref,
        settings,
    }) = &c.balance
    {
        let spec = MpcSpec {
            file: None,
            theta_ref: Some(theta_ref.unwrap_or(0.0)),
            settings: settings.clone(),
        };
        let s = crate::scenario_mpc::settings(&spec, realtime)
            .map_err(|e| LiveError::Mpc(e.to_string()))?;
        out.push(("mpc-balance", s.q, s.r));
    }
    Ok(out)
}

/// Why the live server could not be set up for a run; the text names `[live]` and the key.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The `[live]` table is refused.
    #[error("[live] {0}")]
    Config(#[from] config::LiveConfigError),
    /// The address is not `host:port`.
    #[error("[live] {0}")]
    Addr(#[from] crate::settings::KeyError),
    /// A stabiliser choice cannot be built.
    #[error("[live] key `stabilisers`: {0}")]
    Stabiliser(String),
    /// The stack's MPC settings are refused.
    #[error("{0}")]
    Mpc(String),
    /// The server could not start on the address.
    #[error("[live] key `addr` = {addr}: {source}")]
    Server {
        /// The address asked for.
        addr: String,
        /// Why it could not be served.
        source: server::ServerError,
    },
}

impl Live {
    /// Serve `sf`'s run on `spec.addr` and attach to `engine` (built from `sf`, with its
    /// telemetry in place): the tap into the telemetry, the steering hook, the scene's rate,
    /// and the start-up hold. Not for the tick. Errors name `[live]` and the key.
    pub fn start(
        sf: &ScenarioFile,
        spec: &LiveSpec,
        engine: &mut Engine,
    ) -> Result<Live, LiveError> {
        spec.validate(sf)?;
        let (host, port) = config::parse_addr(&spec.addr)?;
        let mut notes = Vec::new();
        let loopback = host == "localhost"
            || host
                .parse::<std::net::IpAddr>()
                .is_ok_and(|a| a.is_loopback());
        if !loopback && spec.steer {
            notes.push(format!(
                "live: serving on {host} without authentication: anyone who can reach it can steer the QUBE \
                 (use 127.0.0.1, or [live] steer = false to watch only)"
            ));
        }
        let realtime = matches!(sf.clock(false), crate::rt::Clock::RealTime(_));
        let steer = if spec.steer {
            let ceiling = *engine.safety.ceiling();
            let has_stabiliser = sf.scenario.controller.stabiliser.is_some();
            let mut names = Vec::new();
            let mut choices: Vec<Option<Box<dyn crate::control::Controller>>> = Vec::new();
            if has_stabiliser {
                names.push("file");
                choices.push(None);
                for s in &spec.stabilisers {
                    names.push(config::stabiliser_kind(s));
                    choices.push(Some(
                        crate::scenario::build_stabiliser(s, &sf.design)
                            .map_err(|e| LiveError::Stabiliser(e.to_string()))?,
                    ));
                }
            }
            let steerable = Steerable {
                theta_ref_max_deg: spec.theta_ref_max_deg,
                stabilisers: names,
                mpcs: mpc_weights(sf, realtime)?,
                vsat_max: ceiling.vsat,
                theta_trip_max_deg: ceiling.theta_trip_deg,
            };
            let (tx, rx) = RingBuffer::new(256);
            let file_ref = engine.reference;
            engine.command_hook = Some(Box::new(hook::SteeringHook::new(rx, file_ref, choices)));
            if spec.wait_for_start {
                engine.supervisor.hold();
            }
            let file_ref_deg = match file_ref {
                Signal::Constant { value } => value.to_degrees(),
                _ => 0.0,
            };
            Some((steerable, tx, spec.wait_for_start, file_ref_deg))
        } else {
            None
        };
        let (tap_tx, tap_rx) = RingBuffer::new(spec.queue);
        let setup = server::ServerSetup {
            host: host.clone(),
            port,
            name: format!("qube: {}", sf.name()),
            backlog: spec.backlog,
            geometry: SceneGeometry::from_params(&sf.design),
            steer,
        };
        let server = server::Server::start(setup, tap_rx).map_err(|source| LiveError::Server {
            addr: spec.addr.clone(),
            source,
        })?;
        engine.telemetry.set_tap(tap_tx);
        engine.scene_every = spec.scene_every(sf.design.Ts);
        let shown = if host.contains(':') {
            format!("[{host}]")
        } else {
            host
        };
        Ok(Live {
            url: format!("ws://{shown}:{}", server.port),
            server,
            notes,
        })
    }

    /// The address clients connect to (`ws://host:port`, the bound port when 0 was asked).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// What the run should print besides the summary (an exposed address).
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// After the loop ended and the telemetry closed: deliver the rest, stop serving, and
    /// report.
    pub fn finish(self) -> LiveSummary {
        let stats = self.server.stats.clone();
        self.server.finish();
        let l = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
        LiveSummary {
            url: self.url,
            clients: l(&stats.clients),
            max_clients: stats.max_clients.load(Ordering::Relaxed),
            messages: l(&stats.messages),
            dropped_records: l(&stats.dropped),
            commands_applied: l(&stats.applied),
            commands_refused: l(&stats.refused),
            commands_rejected: l(&stats.rejected),
        }
    }
}
