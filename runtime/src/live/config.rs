//! The `[live]` table of a scenario (and the defaults of `qube run --live`): where to serve,
//! the scene's rate, and what a client may steer within which limits.

use crate::scenario::{ScenarioFile, StabiliserSpec};
use crate::settings::KeyError;
use serde::{Deserialize, Serialize};

/// The default address: the Foxglove app's default connection (`ws://localhost:8765`).
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// `[live]`: the Foxglove WebSocket server of a run. Every key is optional.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiveSpec {
    /// `host:port` to listen on (`--live ADDR` overrides it). Port 0 picks a free port. The
    /// server has no authentication: a non-loopback address lets anyone on that network steer
    /// the QUBE (the run prints a note).
    pub addr: String,
    /// Rate of the 3D scene (`/scene`, `/tf`) in the log and live \[Hz\]; the plot channels get
    /// every tick.
    pub scene_hz: f64,
    /// Accept steering (parameters and `/live/command`); `false`: watch only.
    pub steer: bool,
    /// Largest |theta_ref| a client may set \[deg\]; below the safety trip angle.
    pub theta_ref_max_deg: f64,
    /// Hold the motor off in `Idle` until a client sends `start`.
    pub wait_for_start: bool,
    /// The stabilisers a client may switch to besides the scenario's own (`file`), named by
    /// their kind; each is designed at start-up like `[controller.stabiliser]`.
    pub stabilisers: Vec<StabiliserSpec>,
    /// Capacity of the loop's queue to the server in records (a full queue drops and counts).
    pub queue: usize,
    /// Messages buffered per client before its oldest are dropped (a slow client loses
    /// messages, the loop never waits).
    pub backlog: usize,
}

impl Default for LiveSpec {
    fn default() -> Self {
        Self {
            addr: DEFAULT_ADDR.into(),
            scene_hz: crate::rt::SCENE_HZ,
            steer: true,
            theta_ref_max_deg: 45.0,
            wait_for_start: false,
            stabilisers: vec![
                StabiliserSpec::Lqr {
                    q: None,
                    r: None,
                    k: None,
                },
                StabiliserSpec::Pp {
                    poles: None,
                    k: None,
                },
            ],
            queue: 16384,
            backlog: 4096,
        }
    }
}

/// The kind name of a stabiliser spec (its `kind` key): the name a client chooses it by.
pub fn stabiliser_kind(s: &StabiliserSpec) -> &'static str {
    match s {
        StabiliserSpec::Lqr { .. } => "lqr",
        StabiliserSpec::Pp { .. } => "pp",
        StabiliserSpec::LqrIntegral { .. } => "lqr_integral",
        StabiliserSpec::PpIntegral { .. } => "pp_integral",
        StabiliserSpec::PpPid { .. } => "pp_pid",
        StabiliserSpec::LqrPid { .. } => "lqr_pid",
    }
}

/// Split `host:port` (`[::1]:8765` for IPv6).
pub fn parse_addr(addr: &str) -> Result<(String, u16), KeyError> {
    let bad = || {
        KeyError::new(
            "addr",
            format!("expected host:port (e.g. {DEFAULT_ADDR}), got `{addr}`"),
        )
    };
    let (host, port) = addr.rsplit_once(':').ok_or_else(bad)?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() || host.contains('/') {
        return Err(bad());
    }
    let port = port.parse::<u16>().map_err(|_| bad())?;
    Ok((host.to_string(), port))
}

/// Why a `[live]` table is refused (the caller adds `[live]`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LiveConfigError {
    /// One key's value.
    #[error(transparent)]
    Key(#[from] KeyError),
    /// Two choices of `stabilisers` of the same kind (`index` counts from 1).
    #[error("key `stabilisers` #{index}: `{kind}` twice (each choice is named by its kind)")]
    StabiliserTwice {
        /// The second one, from 1.
        index: usize,
        /// Their kind.
        kind: &'static str,
    },
    /// A choice of `stabilisers` cannot be built.
    #[error("key `stabilisers` #{index} ({kind}): {message}")]
    Stabiliser {
        /// The choice, from 1.
        index: usize,
        /// Its kind.
        kind: &'static str,
        /// Why its design failed.
        message: String,
    },
}

impl LiveSpec {
    /// Ticks between two scene messages at the loop's sample time `ts`.
    pub fn scene_every(&self, ts: f64) -> u32 {
        (1.0 / (self.scene_hz * ts)).round().max(1.0) as u32
    }

    /// Check the table against the scenario (messages name the key; the caller adds `[live]`).
    pub fn validate(&self, sf: &ScenarioFile) -> Result<(), LiveConfigError> {
        parse_addr(&self.addr)?;
        let ts = sf.design.Ts;
        if !(self.scene_hz > 0.0 && self.scene_hz <= 1.0 / ts) {
            return Err(KeyError::new(
                "scene_hz",
                format!(
                    "must be in (0, {}] (the loop's rate), got {}",
                    1.0 / ts,
                    self.scene_hz
                ),
            )
            .into());
        }
        let trip = sf.safety().theta_trip_deg;
        if !(self.theta_ref_max_deg >= 0.0 && self.theta_ref_max_deg < trip) {
            return Err(KeyError::new(
                "theta_ref_max_deg",
                format!(
                    "must be in [0, {trip}) (below the safety trip angle), got {}",
                    self.theta_ref_max_deg
                ),
            )
            .into());
        }
        if !(64..=1 << 22).contains(&self.queue) {
            return Err(KeyError::new(
                "queue",
                format!("must be in 64..=4194304 records, got {}", self.queue),
            )
            .into());
        }
        if !(16..=1 << 20).contains(&self.backlog) {
            return Err(KeyError::new(
                "backlog",
                format!("must be in 16..=1048576 messages, got {}", self.backlog),
            )
            .into());
        }
        let mut seen = vec!["file"];
        for (i, s) in self.stabilisers.iter().enumerate() {
            let k = stabiliser_kind(s);
            if seen.contains(&k) {
                return Err(LiveConfigError::StabiliserTwice {
                    index: i + 1,
                    kind: k,
                });
            }
            seen.push(k);
            crate::scenario::build_stabiliser(s, &sf.design).map_err(|message| {
                LiveConfigError::Stabiliser {
                    index: i + 1,
                    kind: k,
                    message: message.to_string(),
                }
            })?;
        }
        if self.wait_for_start && !self.steer {
            return Err(KeyError::new(
                "wait_for_start",
                "needs `steer = true` (nobody could send the start)",
            )
            .into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn addresses_parse_and_bad_keys_are_named() {
        assert_eq!(parse_addr("127.0.0.1:8765"), Ok(("127.0.0.1".into(), 8765)));
        assert_eq!(parse_addr("[::1]:0"), Ok(("::1".into(), 0)));
        assert!(parse_addr("scenarios/x.toml")
            .unwrap_err()
            .to_string()
            .contains("host:port"));
        assert!(parse_addr("localhost:99999").is_err());
        let sf = ScenarioFile::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/swingup_mpc.toml"),
        )
        .unwrap();
        LiveSpec::default().validate(&sf).unwrap();
        let bad = |s: LiveSpec, key: &str| {
            let e = s.validate(&sf).unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        };
        bad(
            LiveSpec {
                scene_hz: 0.0,
                ..Default::default()
            },
            "scene_hz",
        );
        bad(
            LiveSpec {
                theta_ref_max_deg: 120.0,
                ..Default::default()
            },
            "theta_ref_max_deg",
        );
        bad(
            LiveSpec {
                stabilisers: vec![
                    StabiliserSpec::Pp {
                        poles: None,
                        k: None,
                    },
                    StabiliserSpec::Pp {
                        poles: None,
                        k: None,
                    },
                ],
                ..Default::default()
            },
            "twice",
        );
        bad(
            LiveSpec {
                stabilisers: vec![StabiliserSpec::Lqr {
                    q: None,
                    r: None,
                    k: Some([f64::NAN, 0.0, 0.0, 0.0]),
                }],
                ..Default::default()
            },
            "stabilisers` #1 (lqr)",
        );
        assert_eq!(LiveSpec::default().scene_every(0.002), 17);
    }
}
