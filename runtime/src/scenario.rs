//! Scenarios: a TOML file describing one run (plant, controller stack and gains source,
//! reference, disturbances, duration, clock), validated with errors that name the file and
//! the key. The schema is documented in `scenarios/README.md`.
//!
//! The scenario only holds the TOML shapes of its controllers and estimators (`*Spec`, every
//! key optional) and turns them into `qube_mpc::design`'s typed designs, the keys left out
//! taking the design file's defaults ([`qube_mpc::spec::DesignSpec::default`], the report's);
//! `qube_mpc` computes the gains and observers from the *design* parameters, and the runtime
//! builds its controllers from what it returns. A scenario may instead give explicit gains,
//! which are then data, not code.

use crate::control::{
    Controller, EnergySwingUp, EnergySwingUpConfig, OpenLoop, OpenLoopSpec, Pid, PidGains,
    PidPlusStateFeedback, Replay, StateFeedback, Trajectory,
};
use crate::rt::{Clock, ClockKind, Engine, RtOptions};
use crate::safety::{Safety, SafetyConfig};
use crate::signal::{Disturbance, Signal, Sines};
use crate::supervisor::{Controllers, StartMode, Supervisor, SupervisorConfig};
use crate::telemetry::Telemetry;
use crate::validate::MeasurementValidator;
use qube_mpc::design::{
    DesignFailure, DesignedEstimator, EstimatorDesign, FeedbackDesign, IntegralDesign, PidDesign,
    StabiliserDesign, StabiliserGains,
};
use qube_mpc::estimators::Estimator;
use qube_mpc::pid::PidSpec;
use qube_mpc::spec::{DesignSpec, LqrSpec};
use qube_plant::files::KeyError;
use qube_plant::lti::C64;
use qube_plant::sim::{SimConfig, SimDevice, Simulator};
use qube_plant::Params;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A scenario problem; the message names the key.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: cannot read: {message}")]
    Io {
        /// The scenario file.
        file: String,
        /// The operating system's error.
        message: String,
    },
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    /// The controller stack cannot be built.
    #[error("{file}: {source}")]
    Build {
        /// The scenario file.
        file: String,
        /// What cannot be built (boxed: a large error on a rarely taken path).
        #[source]
        source: Box<BuildError>,
    },
    /// A value out of range or inconsistent, or a section that cannot be used.
    #[error("{file}: {source}")]
    Check {
        /// The scenario file.
        file: String,
        /// What is wrong (boxed: a large error on a rarely taken path).
        #[source]
        source: Box<CheckError>,
    },
    /// TOML error, unknown key, or a value given on the command line out of range.
    #[error("{file}: {message}")]
    Invalid {
        /// The scenario file.
        file: String,
        /// What is wrong; names the key.
        message: String,
    },
}

/// What a scenario's checks refuse (the file is added by [`ScenarioError::Check`]); the
/// message names the key or the section.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// `duration_s` out of range.
    #[error("key `duration_s`: must be in (0, 86400] s, got {}", qube_plant::limits::short(*.0))]
    Duration(f64),
    /// `[realtime]` is wrong.
    #[error("[realtime] {0}")]
    Realtime(#[source] KeyError),
    /// `[supervisor]` is wrong.
    #[error("[supervisor] {0}")]
    Supervisor(#[source] KeyError),
    /// `[safety]` is wrong.
    #[error("[safety] {0}")]
    Safety(#[source] KeyError),
    /// `[reference]` is wrong.
    #[error("[reference] {0}")]
    Reference(#[source] KeyError),
    /// `[reference_sines]` is wrong.
    #[error("[reference_sines] {0}")]
    ReferenceSines(#[source] crate::settings::TableError),
    /// A `[[disturbance]]` (counted from 1) is wrong.
    #[error("[[disturbance]] #{number}: {source}")]
    Disturbance {
        /// Its place in the file, from 1.
        number: usize,
        /// What is wrong.
        #[source]
        source: KeyError,
    },
    /// `[plant.device]` is wrong.
    #[error("[plant.device] {0}")]
    Device(#[source] qube_plant::sim::SimError),
    /// `[replan]` does not fit the stack.
    #[error(transparent)]
    Replan(#[from] crate::replan::ReplanSetupError),
    /// A section of the stack (an estimator, a controller's design) cannot be built.
    #[error(transparent)]
    Build(#[from] BuildError),
    /// `supervisor.start = "swing_up"` without a swing-up controller.
    #[error("key `supervisor.start`: \"swing_up\" needs [controller.swingup]")]
    StartNeedsSwingUp,
    /// A start that catches without a stabiliser.
    #[error("[controller.stabiliser] is required to catch and balance")]
    StartNeedsStabiliser,
    /// `supervisor.start = "track"` without a tracker.
    #[error(
        "key `supervisor.start`: \"track\" needs [controller.tracker] or [controller.openloop]"
    )]
    StartNeedsTracker,
    /// An open-loop input and a tracker both given.
    #[error("[controller.openloop] and [controller.tracker] share the tracker slot: give one")]
    OpenLoopAndTracker,
    /// An open-loop input without the track start.
    #[error("[controller.openloop] runs in the tracker slot: set `supervisor.start = \"track\"`")]
    OpenLoopNeedsTrack,
    /// `[controller.openloop]` is wrong.
    #[error("[controller.openloop] {0}")]
    OpenLoop(#[source] crate::control::openloop::OpenLoopError),
    /// A linear observer asked to estimate a swing-up.
    #[error(
        "key `controller.estimator`: a linear observer around upright cannot estimate a swing-up; use fd or ekf \
         (and put the observer in `balance_estimator`)"
    )]
    ObserverSwingUp,
    /// The replayed swing-up's file cannot be used.
    #[error("key `controller.swingup.file`: {0}")]
    Replay(#[source] crate::control::TrajectoryError),
    /// `[live]` is wrong.
    #[error("[live] {0}")]
    Live(#[source] crate::live::config::LiveConfigError),
    /// `plant.params` cannot be loaded.
    #[error("key `plant.params`: {0}")]
    ParamsFile(#[source] qube_plant::ParamsError),
    /// The merged parameters (`[plant.overrides]`, `[plant.true]`) are refused.
    #[error(transparent)]
    Params(#[from] qube_plant::ParamsError),
    /// The parameters do not serialise to TOML.
    #[error("cannot serialise the parameters")]
    Serialise,
    /// The merged parameters do not serialise to TOML.
    #[error(transparent)]
    Toml(#[from] toml::ser::Error),
    /// A `[plant.true]` key that is no parameter.
    #[error("[plant.true]: key `{0}`: not a parameter (see `qube params`)")]
    NotAParameter(String),
    /// A `[plant.true]` value that is no number.
    #[error("[plant.true]: key `{key}`: must be a number, got {value}")]
    NotANumber {
        /// The key.
        key: String,
        /// Its value as TOML text.
        value: String,
    },
    /// A `[plant.true]` sample time other than the design's.
    #[error("[plant.true]: key `Ts`: the loop samples the simulated plant at the design's Ts = {design} s, got {got}")]
    TrueTs {
        /// The design's sample time \[s\].
        design: f64,
        /// The one given \[s\].
        got: f64,
    },
}

/// One section of the controller stack cannot be built (the section is added by
/// [`BuildError`]); the message names the key.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// A key's value is wrong.
    #[error("key `{key}`: {problem}")]
    Key {
        /// The key.
        key: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// Some but not all of a PID's explicit gains.
    #[error("keys `kp`, `ki`, `kd`: give all three explicit gains or none (to design them)")]
    PartialPidGains,
    /// The design failed (`qube_mpc::design`).
    #[error(transparent)]
    Design(#[from] DesignFailure),
    /// The outer PID of a stabiliser is wrong.
    #[error("pid: {0}")]
    OuterPid(#[source] Box<SpecError>),
    /// An MPC section is wrong.
    #[error(transparent)]
    Mpc(#[from] crate::scenario_mpc::MpcSpecError),
    /// The measurement validation's settings are wrong.
    #[error(transparent)]
    Validator(#[from] crate::validate::ValidatorError),
    /// The energy law's settings are wrong.
    #[error(transparent)]
    Energy(#[from] crate::settings::TableError),
    /// The open-loop input is wrong.
    #[error(transparent)]
    OpenLoop(#[from] crate::control::openloop::OpenLoopError),
}

impl SpecError {
    fn key(key: &'static str, problem: impl Into<String>) -> Self {
        SpecError::Key {
            key,
            problem: problem.into(),
        }
    }
}

/// The controller stack (or the estimators, the validation) of a scenario cannot be built:
/// the section and why.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// A section is wrong: `[section] problem`.
    #[error("[{section}] {source}")]
    Section {
        /// The TOML section (`controller.stabiliser`, ...).
        section: &'static str,
        /// What is wrong in it (boxed: a large error on a rarely taken path).
        #[source]
        source: Box<SpecError>,
    },
    /// A replayed trajectory cannot be loaded: `key `section.file`: problem`.
    #[error("key `{section}.file`: {source}")]
    Trajectory {
        /// The section of the replay.
        section: &'static str,
        /// Why the file cannot be used.
        #[source]
        source: Box<crate::control::TrajectoryError>,
    },
    /// The re-planning recovery cannot be built.
    #[error(transparent)]
    Replan(#[from] crate::replan::ReplanSetupError),
}

fn in_section<E: Into<SpecError>>(section: &'static str) -> impl FnOnce(E) -> BuildError {
    move |e| BuildError::Section {
        section,
        source: Box::new(e.into()),
    }
}

/// The whole scenario file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name for logs and the summary (default: the file stem).
    #[serde(default)]
    pub name: Option<String>,
    /// Free text for the summary and the log (TOML `description`, default empty).
    #[serde(default)]
    pub description: String,
    /// Length of the run \[s\].
    pub duration_s: f64,
    /// Simulated time (as fast as possible) or real time (TOML `clock`, default `simulated`).
    #[serde(default)]
    pub clock: ClockKind,
    /// Real-time set-up: priority, CPU, memory locking (TOML `[realtime]`).
    #[serde(default)]
    pub realtime: RtOptions,
    /// Design parameters and the device (TOML `[plant]`).
    #[serde(default)]
    pub plant: PlantSpec,
    /// The controller stack and its gains (TOML `[controller]`).
    pub controller: ControllerSpec,
    /// Mode machine settings: catch window, fall and settle thresholds (TOML `[supervisor]`).
    #[serde(default)]
    pub supervisor: SupervisorConfig,
    /// Safety limits (default: `vsat` from the parameters' `Vsat`, trip at 120 deg).
    #[serde(default)]
    pub safety: Option<SafetyConfig>,
    /// Arm reference theta_ref(t) \[rad\].
    #[serde(default)]
    pub reference: Signal,
    /// Constant-frequency sines added to `reference`, one per segment: a closed-loop
    /// frequency sweep in one run (`qube freq closed LOG --segment segment_s`).
    #[serde(default)]
    pub reference_sines: Option<Sines>,
    /// Input disturbances added to the plant's voltage (TOML `[[disturbance]]`, default none).
    #[serde(default)]
    pub disturbance: Vec<Disturbance>,
    /// Serve the run live to Foxglove (`qube run --live` without the table uses the defaults).
    #[serde(default)]
    pub live: Option<crate::live::LiveSpec>,
    /// Re-plan the swing-up online (TOML `[replan]`, default off): [`crate::replan`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replan: Option<crate::replan::ReplanConfig>,
}

/// The plant: the design parameter set and the device.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Parameter file (relative to the scenario file); default: `Params::default()`.
    #[serde(default)]
    pub params: Option<PathBuf>,
    /// Inline overrides of parameter keys (e.g. `mp = 0.0264`) applied to the design set.
    #[serde(default)]
    pub overrides: toml::Table,
    /// `[plant.true]`: the simulated plant by absolute values (parameter keys, e.g.
    /// `Jp = 1.9e-5`), the design set's values for the keys not given; the device's
    /// `mismatch` factors then multiply them. This is how a scenario rehearses an experiment
    /// on a given unit (`qube run FILE --params TRUE.toml` fills it with every key of a
    /// parameter file). Empty: the simulated plant is the design set.
    #[serde(default, rename = "true")]
    pub true_plant: toml::Table,
    /// What the loop talks to (TOML `[plant.device]`, default the simulator).
    #[serde(default)]
    pub device: DeviceSpec,
}

/// What the loop talks to. `sim` now; hardware backends are opened by the CLI from
/// `qube-hw`'s device configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DeviceSpec {
    /// The simulator (`qube_plant::sim::SimConfig`: friction, quantisation, noise, delay,
    /// dropouts, initial state `x0`, parameter `mismatch` factors of the true plant, seed).
    Sim(SimConfig),
}

impl Default for DeviceSpec {
    fn default() -> Self {
        DeviceSpec::Sim(SimConfig::default())
    }
}

/// The controller stack and its gains sources.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSpec {
    /// The estimator that runs every tick (must work at any angle in swing-up stacks).
    #[serde(default)]
    pub estimator: EstimatorSpec,
    /// An upright observer used while catching/balancing, reset from `estimator` at hand-over.
    #[serde(default)]
    pub balance_estimator: Option<EstimatorSpec>,
    /// Swing-up controller (TOML `[controller.swingup]`); required when the run starts with
    /// `swing_up` (`[supervisor] start`, the default).
    #[serde(default)]
    pub swingup: Option<SwingUpSpec>,
    /// The swing-up after a fall (or after the swing-up failed outside the catch window).
    /// Default: the energy law with designed gains when `swingup` is a replay or an MPC
    /// (planned from rest hanging down), the swing-up itself when it is the energy law.
    #[serde(default)]
    pub recovery: Option<SwingUpSpec>,
    /// The catcher, balance controller and last fallback (TOML `[controller.stabiliser]`);
    /// required when the run starts with `swing_up` or `balance`.
    #[serde(default)]
    pub stabiliser: Option<StabiliserSpec>,
    /// Balance controller once the catch has settled (`kind = "mpc"`); the stabiliser when
    /// absent.
    #[serde(default)]
    pub balance: Option<crate::scenario_mpc::BalanceSpec>,
    /// Arm tracker with the pendulum hanging (TOML `[controller.tracker]`).
    #[serde(default)]
    pub tracker: Option<TrackerSpec>,
    /// Open-loop voltage input `V(t)` for identification experiments; runs in the tracker's
    /// slot (`supervisor.start = "track"`), through the same safety layer and log.
    #[serde(default)]
    pub openloop: Option<OpenLoopSpec>,
}

/// Estimator choice.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum EstimatorSpec {
    /// Filtered derivative (8.2.1).
    Fd {
        /// Filter cutoff \[Hz\] (default 100, the report's).
        #[serde(default = "default_fd_cutoff")]
        cutoff_hz: f64,
    },
    /// Luenberger observer around upright (8.2.2); poles `[re, im]` (default the report's).
    Luenberger {
        /// Observer poles `[re, im]` [1/s] (default the report's section 8.2.2 poles).
        #[serde(default)]
        poles: Option<Vec<[f64; 2]>>,
    },
    /// Steady-state Kalman filter around upright with the report's Q and R (8.2.3): by default
    /// the offset-free variant (an input-disturbance state the state feedback cancels);
    /// `variant = "report"` is the report's plain filter.
    Kalman {
        /// `offset_free` (default) or `report`.
        #[serde(default)]
        variant: KalmanVariant,
        /// Process-noise density of the disturbance state [V^2/s] (offset-free variant only;
        /// default [`qube_mpc::kalman::DEFAULT_Q_DISTURBANCE`]).
        #[serde(default)]
        q_disturbance: Option<f64>,
    },
    /// Continuous-discrete EKF with the report's section-11 covariances.
    Ekf {},
}

/// Which steady-state Kalman filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KalmanVariant {
    /// The report's filter augmented with a constant input disturbance (volts at the
    /// amplifier input), which the state feedback cancels: balances with static friction.
    #[default]
    OffsetFree,
    /// The report's plain filter (8.2.3).
    Report,
}

fn default_fd_cutoff() -> f64 {
    defaults().filter.cutoff_hz
}

impl Default for EstimatorSpec {
    fn default() -> Self {
        EstimatorSpec::Fd {
            cutoff_hz: default_fd_cutoff(),
        }
    }
}

/// Swing-up controller.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SwingUpSpec {
    /// Energy swing-up; gains designed from the parameters, each key optional to override.
    Energy {
        /// Energy gain [rad/s^2 per J] (default: designed from the parameters).
        #[serde(default)]
        k_e: Option<f64>,
        /// Saturation of the energy term [rad/s^2] (default: designed).
        #[serde(default)]
        acc_max: Option<f64>,
        /// Arm-centring natural frequency [rad/s] (default: designed).
        #[serde(default)]
        w_c: Option<f64>,
        /// Arm-centring damping ratio (default: designed).
        #[serde(default)]
        zeta_c: Option<f64>,
        /// Target energy as a multiple of the upright energy (1.0 = exactly upright; default:
        /// designed).
        #[serde(default)]
        energy_ratio: Option<f64>,
        /// `"adaptive"` (default: the target learns from the swings that were not caught, the
        /// energy term fades out near the arm's travel limit) or `"fixed"` (the constant
        /// `energy_ratio`, the law as first shipped).
        #[serde(default)]
        law: Option<crate::control::energy::EnergyLaw>,
        /// Fraction of an observed energy miss corrected per swing (`law = "adaptive"`).
        #[serde(default)]
        adapt_gain: Option<f64>,
        /// `|theta|` \[deg\] where the energy term starts to fade and where it is off
        /// (`law = "adaptive"`).
        #[serde(default)]
        arm_gate_deg: Option<[f64; 2]>,
    },
    /// Open-loop replay of a trajectory JSON (`t`, `u`, `x`), path relative to the scenario.
    Replay {
        /// The trajectory JSON, relative to the scenario file.
        file: PathBuf,
    },
    /// LTV-MPC tracking a trajectory (`file`) or holding a set-point (`theta_ref`), see
    /// [`crate::scenario_mpc`].
    Mpc(crate::scenario_mpc::MpcSpec),
}

impl SwingUpSpec {
    /// The energy swing-up with every gain designed from the parameters.
    pub fn default_energy() -> Self {
        SwingUpSpec::Energy {
            k_e: None,
            acc_max: None,
            w_c: None,
            zeta_c: None,
            energy_ratio: None,
            law: None,
            adapt_gain: None,
            arm_gate_deg: None,
        }
    }
}

/// Stabiliser (balance) controller and its gains source.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StabiliserSpec {
    /// LQR (8.1.2): `Q = diag(q)`, `R = r` (default the report's weights), or explicit `k`.
    Lqr {
        /// Diagonal of `Q` on `[theta, alpha, theta_dot, alpha_dot]` (default the report's).
        #[serde(default)]
        q: Option<[f64; 4]>,
        /// Input weight `R` (default 1).
        #[serde(default)]
        r: Option<f64>,
        /// Explicit gain `K` [V/rad, V s/rad] instead of the design.
        #[serde(default)]
        k: Option<[f64; 4]>,
    },
    /// Pole placement (8.1.1): poles `[re, im]` (default the report's), or explicit `k`.
    Pp {
        /// Closed-loop poles `[re, im]` [1/s] (default the report's section 8.1.1 poles).
        #[serde(default)]
        poles: Option<Vec<[f64; 2]>>,
        /// Explicit gain `K` instead of the design.
        #[serde(default)]
        k: Option<[f64; 4]>,
    },
    /// Integral-extended LQR (9.2), or explicit `k5 = [K, k_z]` (`z_dot = theta_ref - theta`).
    LqrIntegral {
        /// Diagonal of `Q` (default the report's).
        #[serde(default)]
        q: Option<[f64; 4]>,
        /// Weight on the integral state (default 20, the report's).
        #[serde(default)]
        q_integral: Option<f64>,
        /// Input weight `R` (default 1).
        #[serde(default)]
        r: Option<f64>,
        /// Explicit gain `[K, k_z]` instead of the design.
        #[serde(default)]
        k5: Option<[f64; 5]>,
    },
    /// Integral-extended pole placement (9.1): the four poles plus `extra` (default -20).
    PpIntegral {
        /// The four poles `[re, im]` [1/s] (default the report's).
        #[serde(default)]
        poles: Option<Vec<[f64; 2]>>,
        /// Pole of the integral state [1/s] (default -20).
        #[serde(default)]
        extra: Option<f64>,
        /// Explicit gain `[K, k_z]` instead of the design.
        #[serde(default)]
        k5: Option<[f64; 5]>,
    },
    /// Plain PP plus the section-6 PID on the arm (9.6).
    PpPid {
        /// Poles `[re, im]` of the inner state feedback (default the report's).
        #[serde(default)]
        poles: Option<Vec<[f64; 2]>>,
        /// The outer arm PID.
        #[serde(default)]
        pid: PidSource,
    },
    /// Plain LQR plus the section-6 PID on the arm (9.6).
    LqrPid {
        /// Diagonal of `Q` of the inner LQR (default the report's).
        #[serde(default)]
        q: Option<[f64; 4]>,
        /// Input weight `R` of the inner LQR (default 1).
        #[serde(default)]
        r: Option<f64>,
        /// The outer arm PID.
        #[serde(default)]
        pid: PidSource,
    },
}

/// Arm position controller with the pendulum hanging (section 6).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TrackerSpec {
    /// The report's IFB PID on the arm angle (section 6).
    Pid {
        /// Its gains (TOML keys of [`PidSource`]).
        #[serde(default)]
        pid: PidSource,
    },
}

/// PID gains: designed by the Bode criterion on the hanging model (default: the report's spec
/// `wc = 4 rad/s`, `phi_m = 75 deg`, `Ti = 4 Td`, `N = 20`), or explicit.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidSource {
    /// Wanted crossover [rad/s] (default 4).
    #[serde(default)]
    pub crossover_rad_s: Option<f64>,
    /// Wanted phase margin \[deg\] (default 75).
    #[serde(default)]
    pub phase_margin_deg: Option<f64>,
    /// `Ti / Td` (default 4: coincident real PID zeros).
    #[serde(default)]
    pub ti_over_td: Option<f64>,
    /// Derivative filter factor `N` (default 20).
    #[serde(default)]
    pub n: Option<f64>,
    /// Explicit gains (all three), instead of the design.
    #[serde(default)]
    pub kp: Option<f64>,
    /// Explicit integral gain `Ki` [V/(rad s)].
    #[serde(default)]
    pub ki: Option<f64>,
    /// Explicit derivative gain `Kd` [V s/rad].
    #[serde(default)]
    pub kd: Option<f64>,
}

/// The always-running estimator and the optional upright observer.
pub type EstimatorPair = (Box<dyn Estimator>, Option<Box<dyn Estimator>>);

/// A loaded, validated scenario file.
#[derive(Debug, Clone)]
pub struct ScenarioFile {
    /// The file it was loaded from.
    pub path: PathBuf,
    /// The file's text (written into the log's metadata).
    pub text: String,
    /// The parsed scenario.
    pub scenario: Scenario,
    /// The design parameters (file + overrides).
    pub design: Params,
}

impl ScenarioFile {
    /// Load, parse and validate.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = qube_plant::files::read_text(path, qube_plant::files::TOML_LIMIT)?;
        Self::from_str(&text, path)
    }

    /// Parse and validate `text`; `path` names the file and anchors relative paths.
    pub fn from_str(text: &str, path: &Path) -> Result<Self, ScenarioError> {
        let file = path.display().to_string();
        let bad = |message: String| ScenarioError::Invalid {
            file: file.clone(),
            message,
        };
        let scenario: Scenario =
            toml::from_str(text).map_err(|e| bad(qube_plant::params::toml_error_line(&e)))?;
        if let Some(name) = &scenario.name {
            // out/<name>.mcap and out/<name>.png must stay inside out/.
            qube_plant::files::output_stem(name).map_err(|e| bad(format!("key `name`: {e}")))?;
        }
        let check = |e: CheckError| ScenarioError::Check {
            file: file.clone(),
            source: Box::new(e),
        };
        let design = design_params(&scenario.plant, path).map_err(check)?;
        true_params(&design, &scenario.plant.true_plant).map_err(check)?;
        let sf = ScenarioFile {
            path: path.to_path_buf(),
            text: text.to_string(),
            scenario,
            design,
        };
        sf.validate().map_err(check)?;
        Ok(sf)
    }

    /// Relative paths in the scenario are relative to its directory.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.path.parent().unwrap_or(Path::new(".")).join(p)
        }
    }

    /// The scenario's name (the `name` key or the file stem).
    pub fn name(&self) -> String {
        self.scenario.name.clone().unwrap_or_else(|| {
            self.path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "scenario".into())
        })
    }

    /// The safety settings (Vsat of the design parameters by default).
    pub fn safety(&self) -> SafetyConfig {
        self.scenario.safety.unwrap_or(SafetyConfig {
            vsat: self.design.Vsat,
            ..SafetyConfig::default()
        })
    }

    /// The same scenario run for `duration_s` instead (`qube run --duration`, e.g. a
    /// ten-minute soak of a shipped scenario without editing it).
    pub fn with_duration(mut self, duration_s: f64) -> Result<Self, ScenarioError> {
        if !(duration_s > 0.0 && duration_s.is_finite() && duration_s <= 24.0 * 3600.0) {
            return Err(ScenarioError::Invalid {
                file: self.path.display().to_string(),
                message: format!(
                    "--duration: must be in (0, 86400] s, got {}",
                    qube_plant::limits::short(duration_s)
                ),
            });
        }
        self.scenario.duration_s = duration_s;
        Ok(self)
    }

    /// The same scenario on a simulated plant given by absolute values (`qube run --params
    /// TRUE.toml`): every key of `p` goes into `[plant.true]`, replacing what the file had.
    /// The design set (and so every controller designed from it) stays the file's.
    pub fn with_true_params(mut self, p: &Params) -> Result<Self, ScenarioError> {
        let bad = |message: String| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            message,
        };
        let table = match toml::Value::try_from(*p) {
            Ok(toml::Value::Table(t)) => t,
            _ => return Err(bad("cannot serialise the true parameters".into())),
        };
        true_params(&self.design, &table).map_err(|e| ScenarioError::Check {
            file: self.path.display().to_string(),
            source: Box::new(e),
        })?;
        self.scenario.plant.true_plant = table;
        Ok(self)
    }

    /// The simulated plant's parameters before the device's `mismatch` factors: the design
    /// set with the `[plant.true]` keys written in (validated when the file was loaded).
    pub fn sim_params(&self) -> Params {
        true_params(&self.design, &self.scenario.plant.true_plant)
            .expect("[plant.true] is validated when the scenario is built")
    }

    /// Number of ticks of the run.
    pub fn n_ticks(&self) -> u64 {
        (self.scenario.duration_s / self.design.Ts).round() as u64
    }

    fn validate(&self) -> Result<(), CheckError> {
        let s = &self.scenario;
        if !(s.duration_s > 0.0 && s.duration_s.is_finite() && s.duration_s <= 24.0 * 3600.0) {
            return Err(CheckError::Duration(s.duration_s));
        }
        s.realtime
            .validate(self.design.Ts)
            .map_err(CheckError::Realtime)?;
        s.supervisor.validate().map_err(CheckError::Supervisor)?;
        self.safety().validate().map_err(CheckError::Safety)?;
        s.reference.validate().map_err(CheckError::Reference)?;
        if let Some(r) = &s.reference_sines {
            r.validate().map_err(CheckError::ReferenceSines)?;
        }
        for (i, d) in s.disturbance.iter().enumerate() {
            d.signal
                .validate()
                .map_err(|source| CheckError::Disturbance {
                    number: i + 1,
                    source,
                })?;
        }
        match &s.plant.device {
            DeviceSpec::Sim(c) => c.validate().map_err(CheckError::Device)?,
        }
        if let Some(r) = &s.replan {
            crate::replan::check_stack(r, s.controller.swingup.as_ref())?;
        }
        let c = &s.controller;
        validate_estimator(&c.estimator).map_err(in_section("controller.estimator"))?;
        if let Some(b) = &c.balance_estimator {
            validate_estimator(b).map_err(in_section("controller.balance_estimator"))?;
        }
        match s.supervisor.start {
            StartMode::SwingUp if c.swingup.is_none() => return Err(CheckError::StartNeedsSwingUp),
            StartMode::SwingUp | StartMode::Balance if c.stabiliser.is_none() => {
                return Err(CheckError::StartNeedsStabiliser)
            }
            StartMode::Track if c.tracker.is_none() && c.openloop.is_none() => {
                return Err(CheckError::StartNeedsTracker)
            }
            _ => {}
        }
        if let Some(o) = &c.openloop {
            if c.tracker.is_some() {
                return Err(CheckError::OpenLoopAndTracker);
            }
            if s.supervisor.start != StartMode::Track {
                return Err(CheckError::OpenLoopNeedsTrack);
            }
            o.validate().map_err(CheckError::OpenLoop)?;
        }
        if c.swingup.is_some()
            && matches!(
                c.estimator,
                EstimatorSpec::Luenberger { .. } | EstimatorSpec::Kalman { .. }
            )
        {
            return Err(CheckError::ObserverSwingUp);
        }
        if let Some(SwingUpSpec::Replay { file }) = &c.swingup {
            let p = self.resolve(file);
            Trajectory::load(&p).map_err(CheckError::Replay)?;
        }
        if let Some(l) = &s.live {
            l.validate(self).map_err(CheckError::Live)?;
        }
        // Designing the gains is the final check (an infeasible design names its section).
        self.build_controllers()?;
        Ok(())
    }

    /// The estimators (main, balance).
    pub fn build_estimators(&self) -> Result<EstimatorPair, BuildError> {
        let c = &self.scenario.controller;
        let main = build_estimator(&c.estimator, &self.design)
            .map_err(in_section("controller.estimator"))?;
        let bal = match &c.balance_estimator {
            Some(b) => Some(
                build_estimator(b, &self.design)
                    .map_err(in_section("controller.balance_estimator"))?,
            ),
            None => None,
        };
        Ok((main, bal))
    }

    /// The controllers, with gains designed from the design parameters.
    pub fn build_controllers(&self) -> Result<Controllers, BuildError> {
        self.build_controllers_with_artefacts().map(|(c, _)| c)
    }

    /// The controllers and the receivers of the MPC's failed-tick QP artefacts (empty without
    /// an MPC); the logger drains them into MCAP attachments.
    pub fn build_controllers_with_artefacts(
        &self,
    ) -> Result<(Controllers, Vec<crate::control::mpc::ArtefactReceiver>), BuildError> {
        self.build_controllers_for(self.scenario.clock == ClockKind::Realtime)
    }

    /// [`Self::build_controllers_with_artefacts`] for a run on the real-time clock or not
    /// (`realtime`: the MPC's default for its `realtime` setting, i.e. whether it enforces its
    /// QP budget on the wall clock; `qube run --realtime` forces it on).
    pub fn build_controllers_for(
        &self,
        realtime: bool,
    ) -> Result<(Controllers, Vec<crate::control::mpc::ArtefactReceiver>), BuildError> {
        let mut artefacts = Vec::new();
        let p = &self.design;
        let ts = p.Ts;
        let c = &self.scenario.controller;
        let mut swingup_of = |spec: &SwingUpSpec,
                              section: &'static str,
                              mpc_name: &'static str|
         -> Result<Box<dyn Controller>, BuildError> {
            Ok(match spec {
                SwingUpSpec::Energy {
                    k_e,
                    acc_max,
                    w_c,
                    zeta_c,
                    energy_ratio,
                    law,
                    adapt_gain,
                    arm_gate_deg,
                } => {
                    let mut cfg = EnergySwingUpConfig::design(p);
                    cfg.k_e = k_e.unwrap_or(cfg.k_e);
                    cfg.acc_max = acc_max.unwrap_or(cfg.acc_max);
                    cfg.w_c = w_c.unwrap_or(cfg.w_c);
                    cfg.zeta_c = zeta_c.unwrap_or(cfg.zeta_c);
                    cfg.energy_ratio = energy_ratio.unwrap_or(cfg.energy_ratio);
                    cfg.law = law.unwrap_or(cfg.law);
                    cfg.adapt_gain = adapt_gain.unwrap_or(cfg.adapt_gain);
                    cfg.arm_gate_deg = arm_gate_deg.unwrap_or(cfg.arm_gate_deg);
                    cfg.validate().map_err(|e| in_section(section)(e))?;
                    Box::new(EnergySwingUp::new(cfg, p))
                }
                SwingUpSpec::Replay { file } => {
                    let tr = Trajectory::load(&self.resolve(file)).map_err(|e| {
                        BuildError::Trajectory {
                            section,
                            source: Box::new(e),
                        }
                    })?;
                    Box::new(Replay::new(tr))
                }
                SwingUpSpec::Mpc(spec) => {
                    let (c, rx) = crate::scenario_mpc::build(
                        spec,
                        p,
                        realtime,
                        |f| self.resolve(f),
                        mpc_name,
                    )
                    .map_err(in_section(section))?;
                    artefacts.push(rx);
                    c
                }
            })
        };
        let swingup = match &c.swingup {
            None => None,
            Some(s) => Some(swingup_of(s, "controller.swingup", "mpc-swingup")?),
        };
        let recovery = match (&c.recovery, &c.swingup) {
            (Some(r), _) => Some(swingup_of(r, "controller.recovery", "mpc-recovery")?),
            // A replay or a trajectory-tracking MPC starts from rest hanging down: after a
            // fall the energy law (designed gains) swings up from whatever state it is in.
            (None, Some(SwingUpSpec::Replay { .. } | SwingUpSpec::Mpc(_))) => Some(swingup_of(
                &SwingUpSpec::default_energy(),
                "controller.recovery",
                "",
            )?),
            (None, _) => None,
        };
        let stabiliser = match &c.stabiliser {
            None => None,
            Some(s) => Some(build_stabiliser(s, p).map_err(in_section("controller.stabiliser"))?),
        };
        let tracker: Option<Box<dyn Controller>> = match &c.tracker {
            None if c.openloop.is_some() => Some(Box::new(
                OpenLoop::new(c.openloop.clone().unwrap_or_default())
                    .map_err(|e| in_section("controller.openloop")(e))?,
            )),
            None => None,
            Some(TrackerSpec::Pid { pid }) => Some(Box::new(Pid::new(
                pid.arm_design()
                    .and_then(|d| Ok(d.arm(p)?))
                    .map_err(in_section("controller.tracker.pid"))?,
                ts,
            ))),
        };
        let balance = match &c.balance {
            None => None,
            Some(b) => {
                let (c, rx) = crate::scenario_mpc::build_balance(b, p, realtime)
                    .map_err(in_section("controller.balance"))?;
                artefacts.push(rx);
                Some(c)
            }
        };
        let (recovery, replan) = match &self.scenario.replan {
            Some(r) if r.enabled => {
                let (c, rx, tr) =
                    crate::replan::build_recovery(r, p, c.swingup.as_ref(), recovery, realtime)?;
                artefacts.push(rx);
                (Some(c), Some(tr))
            }
            _ => (recovery, None),
        };
        Ok((
            Controllers {
                swingup,
                stabiliser,
                balance,
                tracker,
                recovery,
                replan,
            },
            artefacts,
        ))
    }

    /// The simulator device of a `sim` scenario (true plant = [`Self::sim_params`] x
    /// mismatch).
    pub fn build_sim(&self) -> Result<SimDevice, ScenarioError> {
        let DeviceSpec::Sim(cfg) = &self.scenario.plant.device;
        let sim = Simulator::new(&self.sim_params(), cfg).map_err(|e| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            message: format!("[plant.device] {e}"),
        })?;
        Ok(SimDevice::new(sim))
    }

    /// The engine (everything but the device). `check_budget`: enforce controller budgets
    /// (real time only).
    pub fn build_engine(
        &self,
        telemetry: Telemetry,
        check_budget: bool,
    ) -> Result<Engine, ScenarioError> {
        self.build_engine_with_artefacts(telemetry, check_budget)
            .map(|(e, _)| e)
    }

    /// [`Self::build_engine`] and the MPC artefact receivers (see
    /// [`Self::build_controllers_with_artefacts`]).
    pub fn build_engine_with_artefacts(
        &self,
        telemetry: Telemetry,
        check_budget: bool,
    ) -> Result<(Engine, Vec<crate::control::mpc::ArtefactReceiver>), ScenarioError> {
        let (ctl, artefacts) =
            self.build_controllers_for(check_budget)
                .map_err(|source| ScenarioError::Build {
                    file: self.path.display().to_string(),
                    source: Box::new(source),
                })?;
        Ok((
            self.build_engine_from(ctl, telemetry, check_budget)?,
            artefacts,
        ))
    }

    /// The engine around a given controller stack (the scenario's estimators, supervisor
    /// settings, safety, reference and disturbances): for runs whose controllers are altered
    /// after [`Self::build_controllers_for`], e.g. a fault-injecting QP solver in tests.
    pub fn build_engine_from(
        &self,
        ctl: Controllers,
        telemetry: Telemetry,
        check_budget: bool,
    ) -> Result<Engine, ScenarioError> {
        let bad = |message: String| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            message,
        };
        let built = |source| ScenarioError::Build {
            file: self.path.display().to_string(),
            source: Box::new(source),
        };
        let (est, bal) = self.build_estimators().map_err(built)?;
        let sup = Supervisor::new(self.scenario.supervisor, ctl, check_budget)
            .map_err(|e| bad(format!("[supervisor] {e}")))?;
        let signmap = match &self.scenario.plant.device {
            DeviceSpec::Sim(c) => c.sign_map,
        };
        Engine::builder()
            .sample_time(self.design.Ts)
            .sign_map(signmap)
            .estimator(est)
            .balance_estimator(bal)
            .supervisor(sup)
            .safety(Safety::new(self.safety(), self.design.Ts))
            .validator(self.build_validator().map_err(built)?)
            .reference(self.scenario.reference)
            .reference_sines(self.scenario.reference_sines.clone())
            .disturbances(self.scenario.disturbance.clone())
            .telemetry(telemetry)
            .capacity_ticks(self.n_ticks() as usize + 1)
            .build()
            .map_err(|e| bad(e.to_string()))
    }

    /// The measurement validation (`[safety]` `ride_through_ticks` and `[safety.validation]`)
    /// on the design parameters and the device's encoder resolution.
    pub fn build_validator(&self) -> Result<MeasurementValidator, BuildError> {
        let (signmap, hold) = match &self.scenario.plant.device {
            DeviceSpec::Sim(c) => (c.sign_map, c.hold),
        };
        let s = self.safety();
        MeasurementValidator::new(
            s.validation,
            s.ride_through_ticks,
            &self.design,
            self.design.Ts,
            signmap.rad_per_count(),
        )
        .map(|v| v.with_link_held(hold))
        .map_err(in_section("safety"))
    }

    /// The clock, with `realtime` forcing real time.
    pub fn clock(&self, force_realtime: bool) -> Clock {
        if force_realtime || self.scenario.clock == ClockKind::Realtime {
            Clock::RealTime(self.scenario.realtime)
        } else {
            Clock::Simulated
        }
    }

    /// Metadata records for the log: the design parameters and the scenario text.
    pub fn metadata(&self) -> Vec<(String, BTreeMap<String, String>)> {
        let mut params = BTreeMap::new();
        if let Ok(toml::Value::Table(t)) = toml::Value::try_from(self.design) {
            for (k, v) in t {
                params.insert(k, v.to_string());
            }
        }
        let mut sc = BTreeMap::new();
        sc.insert("name".into(), self.name());
        sc.insert("file".into(), self.path.display().to_string());
        sc.insert("toml".into(), self.text.clone());
        let mut out = vec![("params".into(), params), ("scenario".into(), sc)];
        if !self.scenario.plant.true_plant.is_empty() {
            // The simulated unit, so a log says which plant it was recorded on.
            let mut tp = BTreeMap::new();
            if let Ok(toml::Value::Table(t)) = toml::Value::try_from(self.sim_params()) {
                for (k, v) in t {
                    tp.insert(k, v.to_string());
                }
            }
            out.push(("plant_true".into(), tp));
        }
        out
    }
}

fn design_params(spec: &PlantSpec, scenario_path: &Path) -> Result<Params, CheckError> {
    let base = match &spec.params {
        Some(f) => {
            let f = if f.is_absolute() {
                f.clone()
            } else {
                scenario_path.parent().unwrap_or(Path::new(".")).join(f)
            };
            Params::load(&f).map_err(CheckError::ParamsFile)?
        }
        None => Params::default(),
    };
    if spec.overrides.is_empty() {
        return Ok(base);
    }
    let mut t = match toml::Value::try_from(base) {
        Ok(toml::Value::Table(t)) => t,
        _ => return Err(CheckError::Serialise),
    };
    for (k, v) in &spec.overrides {
        t.insert(k.clone(), v.clone());
    }
    let text = toml::to_string(&t)?;
    Ok(Params::from_toml_str(
        &text,
        Path::new("[plant.overrides]"),
    )?)
}

/// The design set with the absolute `[plant.true]` keys written in; errors name the key.
fn true_params(design: &Params, keys: &toml::Table) -> Result<Params, CheckError> {
    if keys.is_empty() {
        return Ok(*design);
    }
    let mut t = match toml::Value::try_from(*design) {
        Ok(toml::Value::Table(t)) => t,
        _ => return Err(CheckError::Serialise),
    };
    for (k, v) in keys {
        if !(t.contains_key(k) || k == "Jtot") {
            return Err(CheckError::NotAParameter(k.clone()));
        }
        let v = match v {
            toml::Value::Integer(i) => toml::Value::Float(*i as f64),
            toml::Value::Float(_) => v.clone(),
            _ => {
                return Err(CheckError::NotANumber {
                    key: k.clone(),
                    value: v.to_string(),
                })
            }
        };
        t.insert(k.clone(), v);
    }
    let text = toml::to_string(&t)?;
    let p = Params::from_toml_str(&text, Path::new("[plant.true]"))?;
    if p.Ts != design.Ts {
        return Err(CheckError::TrueTs {
            design: design.Ts,
            got: p.Ts,
        });
    }
    Ok(p)
}

fn validate_estimator(e: &EstimatorSpec) -> Result<(), SpecError> {
    match e {
        EstimatorSpec::Fd { cutoff_hz } if !(*cutoff_hz > 0.0 && cutoff_hz.is_finite()) => {
            Err(SpecError::key(
                "cutoff_hz",
                format!("must be > 0, got {}", qube_plant::limits::short(*cutoff_hz)),
            ))
        }
        EstimatorSpec::Luenberger { poles: Some(p) } if p.len() != 4 => Err(SpecError::key(
            "poles",
            format!("need 4 poles, got {}", p.len()),
        )),
        _ => Ok(()),
    }
}

fn poles4(p: &Option<Vec<[f64; 2]>>, default: &[[f64; 2]; 4]) -> Result<[C64; 4], SpecError> {
    match p {
        None => Ok(DesignSpec::poles(default)),
        Some(v) if v.len() == 4 => {
            if v.iter().flatten().any(|x| !x.is_finite()) {
                return Err(SpecError::key("poles", "must be finite"));
            }
            Ok([
                C64::new(v[0][0], v[0][1]),
                C64::new(v[1][0], v[1][1]),
                C64::new(v[2][0], v[2][1]),
                C64::new(v[3][0], v[3][1]),
            ])
        }
        Some(v) => Err(SpecError::key(
            "poles",
            format!("need 4 poles [re, im], got {}", v.len()),
        )),
    }
}

/// The defaults of every design a scenario leaves open: the design file's (the report's),
/// the same `qube design` prints.
fn defaults() -> DesignSpec {
    DesignSpec::default()
}

impl EstimatorSpec {
    /// Resolve the design (explicit keys or the design file's defaults), validated.
    pub fn design(&self) -> Result<EstimatorDesign, SpecError> {
        let mut d = defaults();
        Ok(match self {
            EstimatorSpec::Fd { cutoff_hz } => EstimatorDesign::Fd {
                cutoff_hz: *cutoff_hz,
            },
            EstimatorSpec::Luenberger { poles } => EstimatorDesign::Luenberger {
                poles: poles4(poles, &d.luenberger.poles)?,
            },
            EstimatorSpec::Kalman {
                variant: KalmanVariant::Report,
                q_disturbance: Some(_),
            } => {
                return Err(SpecError::key(
                    "q_disturbance",
                    "only the offset-free variant has a disturbance state",
                ))
            }
            EstimatorSpec::Kalman {
                variant: KalmanVariant::Report,
                q_disturbance: None,
            } => EstimatorDesign::kalman(&d),
            EstimatorSpec::Kalman {
                variant: KalmanVariant::OffsetFree,
                q_disturbance,
            } => {
                let q_d = q_disturbance.unwrap_or(d.kalman.q_disturbance);
                if !(q_d.is_finite() && q_d > 0.0) {
                    return Err(SpecError::key(
                        "q_disturbance",
                        format!("must be > 0, got {}", qube_plant::limits::short(q_d)),
                    ));
                }
                d.kalman.q_disturbance = q_d;
                EstimatorDesign::kalman_offset_free(&d)
            }
            EstimatorSpec::Ekf {} => EstimatorDesign::Ekf(d.ekf),
        })
    }
}

fn build_estimator(e: &EstimatorSpec, p: &Params) -> Result<Box<dyn Estimator>, SpecError> {
    fn boxed<E: Estimator + 'static>(e: E) -> Box<dyn Estimator> {
        Box::new(e)
    }
    Ok(match e.design()?.build(p)? {
        DesignedEstimator::Fd(o) => boxed(o),
        DesignedEstimator::Luenberger(o) | DesignedEstimator::Kalman(o) => boxed(o),
        DesignedEstimator::KalmanOffsetFree(o) => boxed(o),
        DesignedEstimator::Ekf(o) => boxed(o),
    })
}

impl PidSource {
    /// Resolve the design: all three explicit gains (with `n`), or the Bode design for the
    /// keys given and `defaults` for the rest.
    pub fn design(&self, defaults: &PidSpec) -> Result<PidDesign, SpecError> {
        match (self.kp, self.ki, self.kd) {
            (Some(kp), Some(ki), Some(kd)) => Ok(PidDesign::Given(PidGains {
                kp,
                ki,
                kd,
                n: self.n.unwrap_or(defaults.n),
            })),
            (None, None, None) => Ok(PidDesign::Bode(PidSpec {
                crossover_rad_s: self.crossover_rad_s.unwrap_or(defaults.crossover_rad_s),
                phase_margin_deg: self.phase_margin_deg.unwrap_or(defaults.phase_margin_deg),
                ti_over_td: self.ti_over_td.unwrap_or(defaults.ti_over_td),
                n: self.n.unwrap_or(defaults.n),
            })),
            _ => Err(SpecError::PartialPidGains),
        }
    }

    /// The arm PID with the pendulum hanging (`[controller.tracker]`): the design file's
    /// `[pid_spec]` defaults (the report's section 6 spec).
    pub fn arm_design(&self) -> Result<PidDesign, SpecError> {
        self.design(&defaults().pid_spec)
    }

    /// The outer arm PID around the stabilised upright loop: [`PidSpec::UPRIGHT`]'s defaults.
    pub fn upright_design(&self) -> Result<PidDesign, SpecError> {
        self.design(&PidSpec::UPRIGHT)
    }
}

impl StabiliserSpec {
    /// Resolve the design (explicit keys, explicit gains or the design file's defaults).
    pub fn design(&self) -> Result<StabiliserDesign, SpecError> {
        let d = defaults();
        let lqr = |q: &Option<[f64; 4]>, r: &Option<f64>| FeedbackDesign::Lqr {
            q: q.unwrap_or(d.lqr.q),
            r: r.unwrap_or(d.lqr.r),
        };
        let pp = |poles| -> Result<FeedbackDesign, SpecError> {
            Ok(FeedbackDesign::Place {
                poles: poles4(poles, &d.place.poles)?,
            })
        };
        let outer = |pid: &PidSource| {
            pid.upright_design()
                .map_err(|e| SpecError::OuterPid(Box::new(e)))
        };
        Ok(match self {
            StabiliserSpec::Lqr { q, r, k } => StabiliserDesign::StateFeedback(match *k {
                Some(k) => FeedbackDesign::Given { name: "lqr", k },
                None => lqr(q, r),
            }),
            StabiliserSpec::Pp { poles, k } => StabiliserDesign::StateFeedback(match *k {
                Some(k) => FeedbackDesign::Given { name: "pp", k },
                None => pp(poles)?,
            }),
            StabiliserSpec::LqrIntegral {
                q,
                q_integral,
                r,
                k5,
            } => StabiliserDesign::Integral(match *k5 {
                Some(k5) => IntegralDesign::Given {
                    name: "lqr_integral",
                    k5,
                },
                None => IntegralDesign::Lqr(LqrSpec {
                    q: q.unwrap_or(d.lqr.q),
                    r: r.unwrap_or(d.lqr.r),
                    q_integral: q_integral.unwrap_or(d.lqr.q_integral),
                }),
            }),
            StabiliserSpec::PpIntegral { poles, extra, k5 } => {
                StabiliserDesign::Integral(match *k5 {
                    Some(k5) => IntegralDesign::Given {
                        name: "pp_integral",
                        k5,
                    },
                    None => IntegralDesign::Place {
                        poles: poles4(poles, &d.place.poles)?,
                        integral_pole: extra.unwrap_or(d.place.integral_pole),
                    },
                })
            }
            StabiliserSpec::PpPid { poles, pid } => StabiliserDesign::WithPid {
                inner: pp(poles)?,
                pid: outer(pid)?,
            },
            StabiliserSpec::LqrPid { q, r, pid } => StabiliserDesign::WithPid {
                inner: lqr(q, r),
                pid: outer(pid)?,
            },
        })
    }

    /// Resolve the gains on the design parameters `p` (design or explicit), validated.
    pub fn gains(&self, p: &Params) -> Result<StabiliserGains, SpecError> {
        Ok(self.design()?.gains(p)?)
    }
}

/// The stabiliser controller of `s`, designed on `p` (also the live run's alternatives).
pub fn build_stabiliser(s: &StabiliserSpec, p: &Params) -> Result<Box<dyn Controller>, SpecError> {
    let ts = p.Ts;
    // The model the stabiliser predicts its catch on (`Controller::predicted_excursion`).
    let model = qube_plant::Model::new(p);
    Ok(match s.gains(p)? {
        StabiliserGains::StateFeedback { name, k } => {
            Box::new(StateFeedback::new(name, k, ts).with_model(model))
        }
        StabiliserGains::Integral { name, k, kz } => {
            Box::new(StateFeedback::with_integral(name, k, kz, ts).with_model(model))
        }
        StabiliserGains::WithPid { name, k, pid, sign } => Box::new(PidPlusStateFeedback::new(
            StateFeedback::new(name, k, ts),
            Pid::new(pid, ts),
            sign,
        )),
    })
}
