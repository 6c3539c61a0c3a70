//! The campaign file: a base scenario plus distributions over the simulated plant, the initial
//! state, the sensors, the input delay and the friction model, and fault injections, each
//! with a probability. Schema: `scenarios/campaigns/README.md`.
//!
//! Every run's draws come from its own ChaCha8 stream keyed by `(seed, index)` and are taken
//! in a fixed order whether or not a fault fires, so run `i` is the same inside the campaign,
//! inside any shard and alone (`qube run --from-campaign FILE --index I`).

use qube_plant::files::KeyError;
use qube_plant::sim::{FrictionModel, Mismatch, SimConfig};
use qube_runtime::scenario::{DeviceSpec, ScenarioError, ScenarioFile};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A scalar distribution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "dist", rename_all = "snake_case", deny_unknown_fields)]
pub enum Dist {
    /// Always `value`.
    Fixed {
        /// The value.
        value: f64,
    },
    /// Uniform on `[lo, hi]`.
    Uniform {
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
    /// Gaussian, optionally truncated to `[lo, hi]` (by rejection, so the shape inside the
    /// bounds is the Gaussian's).
    Normal {
        /// Mean.
        mean: f64,
        /// Standard deviation.
        std: f64,
        /// Lower truncation bound (`None`: none).
        #[serde(default)]
        lo: Option<f64>,
        /// Upper truncation bound (`None`: none).
        #[serde(default)]
        hi: Option<f64>,
    },
}

/// Why a [`Dist`] is refused (the caller names its key).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DistError {
    /// A parameter is NaN or infinite.
    #[error("`{key}` must be finite, got {}", qube_plant::limits::short(*.value))]
    NotFinite {
        /// The parameter.
        key: &'static str,
        /// Its value.
        value: f64,
    },
    /// A uniform distribution's bounds are reversed.
    #[error("`lo` ({lo}) must be <= `hi` ({hi})")]
    Reversed {
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
    /// A negative standard deviation.
    #[error("`std` must be >= 0, got {}", qube_plant::limits::short(*.0))]
    NegativeStd(f64),
    /// A normal distribution's truncation bounds are NaN or reversed.
    #[error("bounds `lo`/`hi` must satisfy lo <= hi, got [{lo}, {hi}]")]
    Bounds {
        /// Lower bound (-inf: none).
        lo: f64,
        /// Upper bound (inf: none).
        hi: f64,
    },
}

impl Dist {
    fn validate(&self) -> Result<(), DistError> {
        let fin = |key: &'static str, value: f64| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(DistError::NotFinite { key, value })
            }
        };
        match *self {
            Dist::Fixed { value } => fin("value", value),
            Dist::Uniform { lo, hi } => {
                fin("lo", lo)?;
                fin("hi", hi)?;
                if lo > hi {
                    return Err(DistError::Reversed { lo, hi });
                }
                Ok(())
            }
            Dist::Normal { mean, std, lo, hi } => {
                fin("mean", mean)?;
                fin("std", std)?;
                if std < 0.0 {
                    return Err(DistError::NegativeStd(std));
                }
                let l = lo.unwrap_or(f64::NEG_INFINITY);
                let h = hi.unwrap_or(f64::INFINITY);
                if lo.is_some_and(|v| v.is_nan()) || hi.is_some_and(|v| v.is_nan()) || l > h {
                    return Err(DistError::Bounds { lo: l, hi: h });
                }
                Ok(())
            }
        }
    }

    /// Smallest and largest values the distribution can produce.
    fn support(&self) -> (f64, f64) {
        match *self {
            Dist::Fixed { value } => (value, value),
            Dist::Uniform { lo, hi } => (lo, hi),
            Dist::Normal { mean, std, lo, hi } => {
                if std == 0.0 {
                    (mean, mean)
                } else {
                    (lo.unwrap_or(f64::NEG_INFINITY), hi.unwrap_or(f64::INFINITY))
                }
            }
        }
    }

    /// One draw. Always consumes the same number of stream words for fixed and uniform
    /// distributions; the truncated normal rejects (at most 64 tries, then clamps).
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> f64 {
        match *self {
            Dist::Fixed { value } => {
                let _: f64 = rng.random();
                value
            }
            Dist::Uniform { lo, hi } => lo + (hi - lo) * rng.random::<f64>(),
            Dist::Normal { mean, std, lo, hi } => {
                let l = lo.unwrap_or(f64::NEG_INFINITY);
                let h = hi.unwrap_or(f64::INFINITY);
                let mut v = mean;
                for _ in 0..64 {
                    let z: f64 = rng.sample(StandardNormal);
                    v = mean + std * z;
                    if v >= l && v <= h {
                        return v;
                    }
                }
                v.clamp(l, h)
            }
        }
    }
}

/// An inclusive integer range drawn uniformly.
pub type IntRange = [u64; 2];
/// A time window \[s\] drawn uniformly.
pub type Window = [f64; 2];

/// Distributions over the simulator's parameter factors (true = design x factor).
#[allow(non_snake_case)]
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamDists {
    /// Factor on `Jp` (TOML `[scale] Jp` or absolute `[absolute] Jp`; default: not drawn).
    pub Jp: Option<Dist>,
    /// Factor on `Jtot`.
    pub Jtot: Option<Dist>,
    /// Factor on the arm damping `Br`.
    pub Br: Option<Dist>,
    /// Factor on the pendulum damping `Bp`.
    pub Bp: Option<Dist>,
    /// Factor on the cable stiffness `Ks`.
    pub Ks: Option<Dist>,
    /// Factor on the motor constant `Km` (and `Kt`).
    pub Km: Option<Dist>,
    /// Factor on the motor resistance `Rm`.
    pub Rm: Option<Dist>,
    /// Factor on the pendulum mass `mp`.
    pub mp: Option<Dist>,
    /// Factor on the static friction torque `tau_s`.
    pub tau_s: Option<Dist>,
}

impl ParamDists {
    fn entries(&self) -> [(&'static str, Option<Dist>); 9] {
        [
            ("Jp", self.Jp),
            ("Jtot", self.Jtot),
            ("Br", self.Br),
            ("Bp", self.Bp),
            ("Ks", self.Ks),
            ("Km", self.Km),
            ("Rm", self.Rm),
            ("mp", self.mp),
            ("tau_s", self.tau_s),
        ]
    }
}

/// Offsets added to the base scenario's initial state.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialDists {
    /// \[rad\]
    pub theta: Option<Dist>,
    /// \[rad\]
    pub alpha: Option<Dist>,
    /// [rad/s]
    pub theta_dot: Option<Dist>,
    /// [rad/s]
    pub alpha_dot: Option<Dist>,
}

/// Sensor noise and random stale samples of the simulator.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorDists {
    /// Std of the Gaussian noise on theta \[rad\].
    pub noise_theta: Option<Dist>,
    /// Std of the Gaussian noise on alpha \[rad\].
    pub noise_alpha: Option<Dist>,
    /// Per-sample probability of a stale sample (the simulator's `dropout_prob`).
    pub dropout_prob: Option<Dist>,
}

/// Input delay and friction model.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantDists {
    /// Input delay in whole samples, uniform on the inclusive range.
    pub delay_samples: Option<IntRange>,
    /// Friction models chosen uniformly (default: the base scenario's).
    pub friction: Option<Vec<FrictionModel>>,
    /// `stick_velocity` of the friction models [rad/s].
    pub stick_velocity: Option<Dist>,
}

/// Which encoder a stuck-encoder fault freezes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EncoderChoice {
    /// The arm encoder (enc0).
    Arm,
    /// The pendulum encoder (enc1), the default.
    #[default]
    Pendulum,
    /// Either, with equal probability.
    Any,
}

/// Which controller an injected solver timeout hits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TimeoutTarget {
    /// The swing-up controller (energy law, replay or MPC).
    #[default]
    Swingup,
    /// The balance controller slot (an MPC); falls back to the stabiliser.
    Balance,
    /// The stabiliser itself: a failure of the last line of control (latches a fault).
    Stabiliser,
}

/// A fault that starts at a random time in `window_s` and lasts a random number of ticks.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimedFault {
    /// Probability that a run gets this fault.
    pub prob: f64,
    /// Start time window \[s\].
    pub window_s: Window,
    /// Duration in ticks (inclusive range).
    pub ticks: IntRange,
}

/// Stuck encoder: one encoder's count freezes while the device keeps reporting fresh samples.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StuckFault {
    /// Probability that a run gets this fault.
    pub prob: f64,
    /// Start time window \[s\].
    pub window_s: Window,
    /// How long the count stays frozen \[ticks\] (inclusive range).
    pub ticks: IntRange,
    /// Which encoder (TOML `encoder`: `arm`, `pendulum` (default) or `any`).
    #[serde(default)]
    pub encoder: EncoderChoice,
}

/// Solver timeout of a controller for some ticks.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeoutFault {
    /// Probability that a run gets this fault.
    pub prob: f64,
    /// Start time window \[s\].
    pub window_s: Window,
    /// How long the solver times out \[ticks\] (inclusive range).
    pub ticks: IntRange,
    /// Which controller (TOML `controller`: `swingup` (default), `balance` or `stabiliser`).
    #[serde(default)]
    pub controller: TimeoutTarget,
}

/// A voltage pulse at the amplifier input (before the plant's saturation), random sign.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoltageFault {
    /// Probability that a run gets this fault.
    pub prob: f64,
    /// Start time window \[s\].
    pub window_s: Window,
    /// Pulse length \[s\].
    pub duration_s: Window,
    /// Magnitude \[V\].
    pub amplitude_v: Window,
}

/// The fault injections.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpecs {
    /// Sensor dropout: the device repeats its last sample (stale timestamp) for k ticks.
    pub dropout: Option<TimedFault>,
    /// Stuck encoder: a count freezes while samples stay fresh (TOML `[faults.stuck_encoder]`).
    pub stuck_encoder: Option<StuckFault>,
    /// A NaN pendulum measurement for k ticks (a corrupted sample).
    pub nan: Option<TimedFault>,
    /// A controller's solver times out for some ticks (TOML `[faults.solver_timeout]`).
    pub solver_timeout: Option<TimeoutFault>,
    /// A voltage pulse at the amplifier input (TOML `[faults.voltage]`).
    pub voltage: Option<VoltageFault>,
}

/// The campaign file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CampaignSpec {
    /// Name in the report (TOML `name`, default the file stem).
    #[serde(default)]
    pub name: Option<String>,
    /// Free text (TOML `description`, default empty).
    #[serde(default)]
    pub description: String,
    /// Base scenario, relative to the campaign file (must use the `sim` device).
    pub base: PathBuf,
    /// Number of runs.
    pub runs: u64,
    /// Master seed.
    pub seed: u64,
    /// Override of the base scenario's `duration_s`.
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// Failing runs kept as artefacts (scenario + MCAP log).
    #[serde(default = "default_keep")]
    pub keep_failures: usize,
    /// Factors of the true plant's parameters.
    #[serde(default)]
    pub scale: ParamDists,
    /// Absolute true values, turned into factors of the design value.
    #[serde(default)]
    pub absolute: ParamDists,
    /// Offsets of the initial state (TOML `[initial]`).
    #[serde(default)]
    pub initial: InitialDists,
    /// Sensor noise and stale samples (TOML `[sensor]`).
    #[serde(default)]
    pub sensor: SensorDists,
    /// Input delay and friction model (TOML `[plant]`).
    #[serde(default)]
    pub plant: PlantDists,
    /// Fault injections (TOML `[faults]`, default none).
    #[serde(default)]
    pub faults: FaultSpecs,
    /// A push on the pendulum in every run (TOML `[push]`, default none): replaces the base
    /// scenario's `[[plant.device.push]]`.
    #[serde(default)]
    pub push: Option<PushDists>,
}

/// `[push]`: one torque pulse on the pendulum per run, its time, length and size uniform in
/// the windows, its sign a coin flip.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PushDists {
    /// Window of the push's start \[s\].
    pub t_s: Window,
    /// Window of its length \[s\].
    pub duration_s: Window,
    /// Window of its size `|torque|` \[N m\].
    pub torque_nm: Window,
}

fn default_keep() -> usize {
    10
}

/// Kinds of injected faults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// Sensor dropout: the device repeats its last sample.
    Dropout,
    /// A frozen encoder count.
    StuckEncoder,
    /// A NaN pendulum measurement.
    Nan,
    /// A controller's solver times out.
    SolverTimeout,
    /// A voltage pulse at the amplifier input.
    Voltage,
}

impl FaultKind {
    /// The kind's name in reports (the TOML table's name).
    pub fn as_str(self) -> &'static str {
        match self {
            FaultKind::Dropout => "dropout",
            FaultKind::StuckEncoder => "stuck_encoder",
            FaultKind::Nan => "nan",
            FaultKind::SolverTimeout => "solver_timeout",
            FaultKind::Voltage => "voltage",
        }
    }
}

/// One fault drawn for a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FaultPlan {
    /// Which fault.
    pub kind: FaultKind,
    /// First tick of the fault.
    pub k0: u64,
    /// Ticks it lasts (voltage: pulse length in ticks).
    pub ticks: u64,
    /// Stuck encoder: 0 = arm, 1 = pendulum. Timeout: 0 swing-up, 1 balance, 2 stabiliser.
    pub which: u8,
    /// Voltage pulse \[V\] (signed).
    pub volts: f64,
}

/// Everything drawn for one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunPlan {
    /// Index of the run.
    pub index: u64,
    /// The simulator's noise/dropout seed.
    pub sim_seed: u64,
    /// Factors of the true plant's parameters.
    pub mismatch: Mismatch,
    /// Initial state `[theta, alpha, theta_dot, alpha_dot]` [rad, rad/s].
    pub x0: [f64; 4],
    /// Std of the sensor noise on theta and alpha \[rad\].
    pub noise_std: [f64; 2],
    /// Per-sample probability of a stale sample.
    pub dropout_prob: f64,
    /// Input delay \[samples\].
    pub delay_samples: usize,
    /// Friction model of the simulator.
    pub friction: FrictionModel,
    /// `stick_velocity` of the friction model [rad/s].
    pub stick_velocity: f64,
    /// The faults injected.
    pub faults: Vec<FaultPlan>,
    /// The push on the pendulum (`[push]`; None: the base scenario's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub push: Option<qube_plant::sim::Push>,
}

/// A loaded, validated campaign with its base scenario.
#[derive(Debug, Clone)]
pub struct Campaign {
    /// The campaign file.
    pub path: PathBuf,
    /// Its text (the fingerprint covers it).
    pub text: String,
    /// The parsed campaign.
    pub spec: CampaignSpec,
    /// The base scenario, loaded and validated.
    pub base: ScenarioFile,
    /// FNV-1a of the campaign and base scenario texts: shard results must agree on it.
    pub fingerprint: u64,
}

/// A campaign problem; the message names the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    /// The file could not be read.
    #[error("{file}: cannot read: {message}")]
    Io {
        /// The campaign file.
        file: String,
        /// The operating system's error.
        message: String,
    },
    /// A value out of range or inconsistent with the base scenario.
    #[error("{file}: {source}")]
    Check {
        /// The campaign file.
        file: String,
        /// The key and what is wrong with it.
        #[source]
        source: KeyError,
    },
    /// TOML error, unknown key, or a base scenario that does not load.
    #[error("{file}: {message}")]
    Invalid {
        /// The campaign file.
        file: String,
        /// What is wrong; names the key.
        message: String,
    },
    /// The base scenario is invalid.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
}

/// SplitMix64 finaliser (mixes the master seed into the per-run streams).
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The FNV-1a hash of the fingerprint and the run streams: the runtime's (one definition).
pub use qube_runtime::runner::{fnv1a, FNV_OFFSET};

/// The random stream of run `index`: ChaCha8 keyed by the mixed master seed, stream = index.
pub fn run_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(splitmix64(seed));
    r.set_stream(index);
    r
}

impl Campaign {
    /// Load, parse and validate the campaign and its base scenario.
    pub fn load(path: &Path) -> Result<Self, CampaignError> {
        let text = qube_plant::files::read_text(path, qube_plant::files::TOML_LIMIT)?;
        Self::from_str(&text, path)
    }

    /// Parse and validate `text`; `path` names the file and anchors the base path.
    pub fn from_str(text: &str, path: &Path) -> Result<Self, CampaignError> {
        let file = path.display().to_string();
        let bad = |message: String| CampaignError::Invalid {
            file: file.clone(),
            message,
        };
        let spec: CampaignSpec = toml::from_str(text).map_err(|e| {
            let loc = e.to_string();
            let first = loc
                .lines()
                .next()
                .unwrap_or("")
                .trim()
                .trim_end_matches(':');
            bad(format!(
                "{first}: {}",
                qube_plant::files::one_line(e.message())
            ))
        })?;
        let base_path = if spec.base.is_absolute() {
            spec.base.clone()
        } else {
            path.parent().unwrap_or(Path::new(".")).join(&spec.base)
        };
        let base = ScenarioFile::load(&base_path).map_err(|e| bad(format!("key `base`: {e}")))?;
        validate(&spec, &base).map_err(|source| CampaignError::Check {
            file: file.clone(),
            source,
        })?;
        let fingerprint = fnv1a(base.text.as_bytes(), fnv1a(text.as_bytes(), FNV_OFFSET));
        Ok(Campaign {
            path: path.to_path_buf(),
            text: text.to_string(),
            spec,
            base,
            fingerprint,
        })
    }

    /// The campaign's name (the `name` key or the file stem).
    pub fn name(&self) -> String {
        self.spec.name.clone().unwrap_or_else(|| {
            self.path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "campaign".into())
        })
    }

    fn base_sim(&self) -> &SimConfig {
        let DeviceSpec::Sim(c) = &self.base.scenario.plant.device;
        c
    }

    /// Duration of each run \[s\].
    pub fn duration_s(&self) -> f64 {
        self.spec
            .duration_s
            .unwrap_or(self.base.scenario.duration_s)
    }

    /// Ticks of each run.
    pub fn n_ticks(&self) -> u64 {
        (self.duration_s() / self.base.design.Ts).round() as u64
    }

    /// Draw run `index` (deterministic in `(seed, index)`).
    pub fn plan(&self, index: u64) -> RunPlan {
        let s = &self.spec;
        let base = self.base_sim();
        let design = &self.base.design;
        let mut rng = run_rng(s.seed, index);
        let sim_seed: u64 = rng.random();
        let mut m = base.mismatch;
        let set = |name: &str, f: f64, m: &mut Mismatch| match name {
            "Jp" => m.Jp = f,
            "Jtot" => m.Jtot = f,
            "Br" => m.Br = f,
            "Bp" => m.Bp = f,
            "Ks" => m.Ks = f,
            "Km" => m.Km = f,
            "Rm" => m.Rm = f,
            "mp" => m.mp = f,
            _ => m.tau_s = f,
        };
        for (name, d) in s.scale.entries() {
            if let Some(d) = d {
                let f = d.sample(&mut rng);
                set(name, f, &mut m);
            }
        }
        for (name, d) in s.absolute.entries() {
            if let Some(d) = d {
                let v = d.sample(&mut rng);
                let nominal = design_value(design, name);
                set(name, v / nominal, &mut m);
            }
        }
        let mut x0 = base.x0;
        let ini = [
            s.initial.theta,
            s.initial.alpha,
            s.initial.theta_dot,
            s.initial.alpha_dot,
        ];
        for (i, d) in ini.iter().enumerate() {
            if let Some(d) = d {
                x0[i] += d.sample(&mut rng);
            }
        }
        let mut noise_std = base.noise_std;
        if let Some(d) = s.sensor.noise_theta {
            noise_std[0] = d.sample(&mut rng).max(0.0);
        }
        if let Some(d) = s.sensor.noise_alpha {
            noise_std[1] = d.sample(&mut rng).max(0.0);
        }
        let mut dropout_prob = base.dropout_prob;
        if let Some(d) = s.sensor.dropout_prob {
            dropout_prob = d.sample(&mut rng).clamp(0.0, 0.999);
        }
        let mut delay_samples = base.delay_samples;
        if let Some([lo, hi]) = s.plant.delay_samples {
            delay_samples = rng.random_range(lo..=hi) as usize;
        }
        let mut friction = base.friction;
        if let Some(list) = &s.plant.friction {
            friction = list[rng.random_range(0..list.len())];
        }
        let mut stick_velocity = base.stick_velocity;
        if let Some(d) = s.plant.stick_velocity {
            stick_velocity = d.sample(&mut rng).max(1e-6);
        }
        let ts = design.Ts;
        let mut faults = Vec::new();
        let timed = |rng: &mut ChaCha8Rng, prob: f64, w: Window, t: IntRange| {
            let hit = rng.random::<f64>() < prob;
            let t0 = w[0] + (w[1] - w[0]) * rng.random::<f64>();
            let n = rng.random_range(t[0]..=t[1]);
            (hit, (t0 / ts).round() as u64, n)
        };
        if let Some(f) = &s.faults.dropout {
            let (hit, k0, n) = timed(&mut rng, f.prob, f.window_s, f.ticks);
            if hit {
                faults.push(FaultPlan {
                    kind: FaultKind::Dropout,
                    k0,
                    ticks: n,
                    which: 0,
                    volts: 0.0,
                });
            }
        }
        if let Some(f) = &s.faults.stuck_encoder {
            let (hit, k0, n) = timed(&mut rng, f.prob, f.window_s, f.ticks);
            let coin: bool = rng.random();
            let which = match f.encoder {
                EncoderChoice::Arm => 0,
                EncoderChoice::Pendulum => 1,
                EncoderChoice::Any => coin as u8,
            };
            if hit {
                faults.push(FaultPlan {
                    kind: FaultKind::StuckEncoder,
                    k0,
                    ticks: n,
                    which,
                    volts: 0.0,
                });
            }
        }
        if let Some(f) = &s.faults.nan {
            let (hit, k0, n) = timed(&mut rng, f.prob, f.window_s, f.ticks);
            if hit {
                faults.push(FaultPlan {
                    kind: FaultKind::Nan,
                    k0,
                    ticks: n,
                    which: 1,
                    volts: 0.0,
                });
            }
        }
        if let Some(f) = &s.faults.solver_timeout {
            let (hit, k0, n) = timed(&mut rng, f.prob, f.window_s, f.ticks);
            if hit {
                faults.push(FaultPlan {
                    kind: FaultKind::SolverTimeout,
                    k0,
                    ticks: n,
                    which: f.controller as u8,
                    volts: 0.0,
                });
            }
        }
        if let Some(f) = &s.faults.voltage {
            let hit = rng.random::<f64>() < f.prob;
            let w = f.window_s;
            let t0 = w[0] + (w[1] - w[0]) * rng.random::<f64>();
            let d = f.duration_s[0] + (f.duration_s[1] - f.duration_s[0]) * rng.random::<f64>();
            let a = f.amplitude_v[0] + (f.amplitude_v[1] - f.amplitude_v[0]) * rng.random::<f64>();
            let neg: bool = rng.random();
            if hit {
                faults.push(FaultPlan {
                    kind: FaultKind::Voltage,
                    k0: (t0 / ts).round() as u64,
                    ticks: ((d / ts).round() as u64).max(1),
                    which: 0,
                    volts: if neg { -a } else { a },
                });
            }
        }
        // Drawn last, so campaigns without `[push]` draw what they always drew.
        let push = s.push.map(|p| {
            let mut u = |w: Window| w[0] + (w[1] - w[0]) * rng.random::<f64>();
            let t_s = u(p.t_s);
            let duration_s = u(p.duration_s);
            let size = u(p.torque_nm);
            let neg: bool = rng.random();
            qube_plant::sim::Push {
                t_s,
                duration_s,
                torque_nm: if neg { -size } else { size },
            }
        });
        RunPlan {
            index,
            sim_seed,
            mismatch: m,
            x0,
            noise_std,
            dropout_prob,
            delay_samples,
            friction,
            stick_velocity,
            faults,
            push,
        }
    }

    /// The scenario of run `plan` (the base with its simulator settings replaced). `text` is
    /// the scenario as TOML (with absolute paths), for logs and artefacts; pass `false` on
    /// the hot path to skip serialising it.
    pub fn scenario_for(&self, plan: &RunPlan, with_text: bool) -> ScenarioFile {
        let mut sf = self.base.clone();
        let DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
        cfg.seed = plan.sim_seed;
        cfg.mismatch = plan.mismatch;
        cfg.x0 = plan.x0;
        cfg.noise_std = plan.noise_std;
        cfg.dropout_prob = plan.dropout_prob;
        cfg.delay_samples = plan.delay_samples;
        cfg.friction = plan.friction;
        cfg.stick_velocity = plan.stick_velocity;
        if let Some(p) = plan.push {
            cfg.push = vec![p];
        }
        sf.scenario.duration_s = self.duration_s();
        sf.scenario.name = Some(format!("{}_run{}", self.name(), plan.index));
        if with_text {
            let mut s = sf.scenario.clone();
            if let Some(p) = &s.plant.params {
                s.plant.params = Some(absolute(&sf.resolve(p)));
            }
            if let Some(qube_runtime::scenario::SwingUpSpec::Replay { file }) =
                &mut s.controller.swingup
            {
                *file = absolute(&sf.resolve(file));
            }
            let body = toml::to_string(&s).unwrap_or_else(|e| format!("# cannot serialise: {e}\n"));
            sf.text = format!(
                "# Run {} of campaign {} (seed {}): the plant, initial state and simulator seed\n\
                 # of that run. The injected faults are not expressible in a scenario file; replay\n\
                 # them with `qube run --from-campaign {} --index {}`.\n{body}",
                plan.index,
                self.path.display(),
                self.spec.seed,
                self.path.display(),
                plan.index
            );
        } else {
            sf.text.clear();
        }
        sf
    }
}

fn absolute(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}

fn design_value(p: &qube_plant::Params, name: &str) -> f64 {
    match name {
        "Jp" => p.Jp,
        "Jtot" => p.jtot(),
        "Br" => p.Br,
        "Bp" => p.Bp,
        "Ks" => p.Ks,
        "Km" => p.Km,
        "Rm" => p.Rm,
        "mp" => p.mp,
        _ => p.tau_s,
    }
}

fn check_prob(key: &str, p: f64) -> Result<(), KeyError> {
    if !(0.0..=1.0).contains(&p) {
        return Err(KeyError::new(
            key,
            format!("must be in [0, 1], got {}", qube_plant::limits::short(p)),
        ));
    }
    Ok(())
}

fn check_window(key: &str, w: Window, dur: f64) -> Result<(), KeyError> {
    if !(w[0].is_finite() && w[1].is_finite() && w[0] >= 0.0 && w[0] <= w[1] && w[1] <= dur) {
        return Err(KeyError::new(
            key,
            format!(
                "need 0 <= lo <= hi <= duration ({dur} s), got [{}, {}]",
                w[0], w[1]
            ),
        ));
    }
    Ok(())
}

fn check_range(key: &str, r: IntRange, min: u64) -> Result<(), KeyError> {
    if r[0] > r[1] || r[0] < min {
        return Err(KeyError::new(
            key,
            format!("need {min} <= lo <= hi, got [{}, {}]", r[0], r[1]),
        ));
    }
    Ok(())
}

fn validate(s: &CampaignSpec, base: &ScenarioFile) -> Result<(), KeyError> {
    if s.runs == 0 || s.runs > 100_000_000 {
        return Err(KeyError::new(
            "runs",
            format!("must be in 1..=1e8, got {}", s.runs),
        ));
    }
    let dur = s.duration_s.unwrap_or(base.scenario.duration_s);
    if let Some(d) = s.duration_s {
        if !(d > 0.0 && d.is_finite() && d <= 3600.0) {
            return Err(KeyError::new(
                "duration_s",
                format!(
                    "must be in (0, 3600] s, got {}",
                    qube_plant::limits::short(d)
                ),
            ));
        }
    }
    if base.scenario.clock == qube_runtime::rt::ClockKind::Realtime {
        return Err(KeyError::new(
            "base",
            "the base scenario must run on the simulated clock",
        ));
    }
    for (table, dists) in [("scale", &s.scale), ("absolute", &s.absolute)] {
        for (name, d) in dists.entries() {
            if let Some(d) = d {
                let key = || format!("{table}.{name}");
                d.validate()
                    .map_err(|e| KeyError::new(key(), e.to_string()))?;
                let (lo, _) = d.support();
                if !(lo > 0.0) {
                    return Err(KeyError::new(
                        key(),
                        format!("must stay > 0 (bound it: lo > 0), lower end {lo}"),
                    ));
                }
            }
        }
        for (name, _) in dists.entries() {
            let both = s
                .scale
                .entries()
                .iter()
                .any(|(n, d)| *n == name && d.is_some())
                && s.absolute
                    .entries()
                    .iter()
                    .any(|(n, d)| *n == name && d.is_some());
            if both {
                return Err(KeyError::new(
                    format!("absolute.{name}"),
                    "also in [scale]; give one of the two",
                ));
            }
        }
    }
    let ini = [
        ("initial.theta", s.initial.theta),
        ("initial.alpha", s.initial.alpha),
        ("initial.theta_dot", s.initial.theta_dot),
        ("initial.alpha_dot", s.initial.alpha_dot),
        ("sensor.noise_theta", s.sensor.noise_theta),
        ("sensor.noise_alpha", s.sensor.noise_alpha),
        ("sensor.dropout_prob", s.sensor.dropout_prob),
        ("plant.stick_velocity", s.plant.stick_velocity),
    ];
    for (k, d) in ini {
        if let Some(d) = d {
            d.validate().map_err(|e| KeyError::new(k, e.to_string()))?;
        }
    }
    if let Some(r) = s.plant.delay_samples {
        check_range("plant.delay_samples", r, 0)?;
        if r[1] > 1000 {
            return Err(KeyError::new(
                "plant.delay_samples",
                format!("at most 1000, got {}", r[1]),
            ));
        }
    }
    if let Some(f) = &s.plant.friction {
        if f.is_empty() {
            return Err(KeyError::new("plant.friction", "give at least one model"));
        }
    }
    let f = &s.faults;
    let timed = [
        ("faults.dropout", f.dropout.as_ref()),
        ("faults.nan", f.nan.as_ref()),
    ];
    for (k, t) in timed {
        if let Some(t) = t {
            check_prob(&format!("{k}.prob"), t.prob)?;
            check_window(&format!("{k}.window_s"), t.window_s, dur)?;
            check_range(&format!("{k}.ticks"), t.ticks, 1)?;
        }
    }
    if let Some(t) = &f.stuck_encoder {
        check_prob("faults.stuck_encoder.prob", t.prob)?;
        check_window("faults.stuck_encoder.window_s", t.window_s, dur)?;
        check_range("faults.stuck_encoder.ticks", t.ticks, 1)?;
    }
    if let Some(t) = &f.solver_timeout {
        check_prob("faults.solver_timeout.prob", t.prob)?;
        check_window("faults.solver_timeout.window_s", t.window_s, dur)?;
        check_range("faults.solver_timeout.ticks", t.ticks, 1)?;
        let c = &base.scenario.controller;
        let ok = match t.controller {
            TimeoutTarget::Swingup => c.swingup.is_some(),
            TimeoutTarget::Balance => false,
            TimeoutTarget::Stabiliser => c.stabiliser.is_some(),
        };
        if !ok {
            return Err(KeyError::new(
                "faults.solver_timeout.controller",
                format!("the base scenario has no {:?} controller", t.controller),
            ));
        }
    }
    if let Some(p) = &s.push {
        check_window("push.t_s", p.t_s, dur)?;
        let ok = |w: Window, hi: f64| w[0].is_finite() && w[0] > 0.0 && w[0] <= w[1] && w[1] <= hi;
        if !ok(p.duration_s, 1.0) {
            return Err(KeyError::new(
                "push.duration_s",
                format!(
                    "need 0 < lo <= hi <= 1 s, got [{}, {}]",
                    p.duration_s[0], p.duration_s[1]
                ),
            ));
        }
        if !ok(p.torque_nm, 1.0) {
            return Err(KeyError::new(
                "push.torque_nm",
                format!(
                    "need 0 < lo <= hi <= 1 N m, got [{}, {}]",
                    p.torque_nm[0], p.torque_nm[1]
                ),
            ));
        }
    }
    if let Some(v) = &f.voltage {
        check_prob("faults.voltage.prob", v.prob)?;
        check_window("faults.voltage.window_s", v.window_s, dur)?;
        let ok = |w: Window| w[0].is_finite() && w[1].is_finite() && w[0] >= 0.0 && w[0] <= w[1];
        if !ok(v.duration_s) || v.duration_s[1] <= 0.0 {
            return Err(KeyError::new(
                "faults.voltage.duration_s",
                "need 0 <= lo <= hi, hi > 0",
            ));
        }
        if !ok(v.amplitude_v) || v.amplitude_v[1] > 24.0 {
            return Err(KeyError::new(
                "faults.voltage.amplitude_v",
                "need 0 <= lo <= hi <= 24 V",
            ));
        }
    }
    Ok(())
}
