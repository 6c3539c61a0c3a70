//! The simulator: the "true" plant of every closed-loop test.
//!
//! It is the nonlinear model of [`crate::model`] integrated by explicit Runge-Kutta at
//! `substeps` substeps per sample period `Ts`, plus effects the design model does not have,
//! each switchable in [`SimConfig`] and driven by seeded `ChaCha8` generators:
//!
//! - **static friction on theta** ([`FrictionModel`]): the report's *dead-zone* model (2.3.3: a
//!   voltage dead-zone of `+-tau_s Rm / Km` applied only while `|theta_dot| < stick_velocity`)
//!   or a *Coulomb / stiction* model (stick while `|theta_dot| < stick_velocity` and the torque
//!   needed to hold the arm is below `tau_s`, otherwise `-tau_s sign(theta_dot)`). The friction
//!   mode is decided at the start of each substep and held over it (an event-free Karnopp
//!   scheme), so each substep integrates a smooth right-hand side; the substep bounds the error;
//! - **encoder quantisation**: 2048 counts/rev (from the [`SignMap`]), the reported count is the
//!   floor of the exact position in raw counts, as an incremental encoder reports it;
//! - **measurement noise**: Gaussian, added to the angles before quantisation;
//! - **sensor dropouts**: with a given probability a sample repeats the previous one (stale);
//! - **input saturation** at `+-Vsat` of the true parameters;
//! - **input delay** of `delay_samples` sample periods (a ring buffer allocated at setup);
//! - **parameter mismatch**: the simulator runs on its own `Params` (the "true" set), and
//!   [`Mismatch`] scales the identified parameters of a design set to build one;
//! - **disturbances**: a [`Disturbance`] hook adds a voltage at the amplifier input (before
//!   saturation) and torques on theta and alpha, evaluated at the start of each substep.
//!
//! Timing: [`Simulator::step`] applies the command over `[t, t + Ts)` (zero-order hold, as the
//! DAC does) and then samples the sensors at `t + Ts`. The same seed and configuration give
//! the same trajectory bit for bit; noise and dropouts use separate random streams, so
//! switching dropouts on does not change the noise sequence.
//!
//! Stepping does not allocate (tested with a counting allocator in `tests/sim_alloc.rs`).
//!
//! Accuracy (unit test `substep_accuracy`: 3 s of +-10 V bang-bang at 1 Hz from rest, which
//! swings the pendulum over the top, RK4, against 64 substeps; max angle / rate error):
//!
//! | substeps (Ts = 2 ms) | angle error \[rad\] | rate error \[rad/s\] |
//! |---|---|---|
//! | 1 (2 ms)    | 7.2e-3 | 1.1e-1 |
//! | 2 (1 ms)    | 1.0e-3 | 1.6e-2 |
//! | 4 (0.5 ms)  | 8.4e-5 | 1.3e-3 |
//! | 8 (0.25 ms) | 5.8e-6 | 9.2e-5 |
//!
//! One encoder count is 3.1e-3 rad: 4 substeps (the default) keep the integration error at
//! 1/37 of a count on this violent trajectory; 2 are a third of a count.

mod device;

pub use device::{SimDevice, DEVICE_CLIP_V};

use crate::device::{Measurement, RawSample, SignMap};
use crate::integrate::Method;
use crate::model::{Model, State};
use crate::params::{Params, ParamsError};
use nalgebra::{Vector2, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Static friction on the arm joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrictionModel {
    /// No static friction (the design model).
    #[default]
    None,
    /// Report 2.3.3: a voltage dead-zone `+-tau_s Rm / Km` (Simulink semantics: zero inside,
    /// shifted by the threshold outside), active only while `|theta_dot| < stick_velocity`.
    DeadZone,
    /// Coulomb friction with stiction: while `|theta_dot| < stick_velocity`, the arm sticks
    /// (`theta_dot = 0`, `theta_ddot = 0`) if holding it takes at most `tau_s`; otherwise it
    /// breaks away against `tau_s`. When moving, `-tau_s sign(theta_dot)`.
    Coulomb,
}

/// Multiplicative factors that turn a design parameter set into the simulator's "true" one.
#[allow(non_snake_case)]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mismatch {
    /// Factor on `Jp` (TOML key `Jp`, default 1).
    pub Jp: f64,
    /// Factor on `Jtot` (TOML key `Jtot`, default 1).
    pub Jtot: f64,
    /// Factor on the arm damping `Br` (TOML key `Br`, default 1).
    pub Br: f64,
    /// Factor on the pendulum damping `Bp` (TOML key `Bp`, default 1).
    pub Bp: f64,
    /// Factor on the cable stiffness `Ks` (TOML key `Ks`, default 1).
    pub Ks: f64,
    /// Scales `Km` and `Kt` together (one motor constant in the model).
    pub Km: f64,
    /// Factor on the motor resistance `Rm` (TOML key `Rm`, default 1).
    pub Rm: f64,
    /// Factor on the pendulum mass `mp` (TOML key `mp`, default 1).
    pub mp: f64,
    /// Factor on the static friction torque `tau_s` (TOML key `tau_s`, default 1).
    pub tau_s: f64,
}

impl Default for Mismatch {
    fn default() -> Self {
        Self {
            Jp: 1.0,
            Jtot: 1.0,
            Br: 1.0,
            Bp: 1.0,
            Ks: 1.0,
            Km: 1.0,
            Rm: 1.0,
            mp: 1.0,
            tau_s: 1.0,
        }
    }
}

impl Mismatch {
    fn fields(&self) -> [(&'static str, f64); 9] {
        [
            ("mismatch.Jp", self.Jp),
            ("mismatch.Jtot", self.Jtot),
            ("mismatch.Br", self.Br),
            ("mismatch.Bp", self.Bp),
            ("mismatch.Ks", self.Ks),
            ("mismatch.Km", self.Km),
            ("mismatch.Rm", self.Rm),
            ("mismatch.mp", self.mp),
            ("mismatch.tau_s", self.tau_s),
        ]
    }

    /// The design set with these factors applied (`Jtot` becomes explicit unless its factor is 1).
    pub fn apply(&self, design: &Params) -> Params {
        let mut p = *design;
        p.Jp *= self.Jp;
        if self.Jtot != 1.0 {
            p.Jtot = Some(design.jtot() * self.Jtot);
        }
        p.Br *= self.Br;
        p.Bp *= self.Bp;
        p.Ks *= self.Ks;
        p.Km *= self.Km;
        p.Kt *= self.Km;
        p.Rm *= self.Rm;
        p.mp *= self.mp;
        p.tau_s *= self.tau_s;
        p
    }

    /// True when every factor is 1.
    pub fn is_identity(&self) -> bool {
        self.fields().iter().all(|(_, v)| *v == 1.0)
    }
}

/// Simulator settings. Every field has a default (`SimConfig::default()` is an ideal plant
/// with encoder quantisation, input saturation, RK4 at Ts/4); unknown keys are rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Integration substeps per sample period (the substep is `Ts / substeps`).
    pub substeps: usize,
    /// Integration scheme for each substep.
    pub method: Method,
    /// Static friction on theta.
    pub friction: FrictionModel,
    /// `|theta_dot|` below which the arm counts as still (friction models) \[rad/s\].
    pub stick_velocity: f64,
    /// Quantise the angles to encoder counts in [`Simulator::measurement`]. The raw device
    /// sample ([`Simulator::raw`], [`SimDevice`]) is always in integer counts.
    pub quantize: bool,
    /// Standard deviations of the Gaussian noise on `[theta, alpha]` \[rad\].
    pub noise_std: [f64; 2],
    /// Probability that a sample is stale (repeats the previous one).
    pub dropout_prob: f64,
    /// Clip the motor voltage to `+-Vsat` of the true parameters.
    pub saturate: bool,
    /// Input delay in whole sample periods.
    pub delay_samples: usize,
    /// Seed of the noise and dropout streams.
    pub seed: u64,
    /// Initial state `[theta, alpha, theta_dot, alpha_dot]`.
    pub x0: [f64; 4],
    /// Factors applied to the parameters handed to [`Simulator::new`] (true = design x factor).
    pub mismatch: Mismatch,
    /// Raw-count and sign conventions of the simulated device.
    pub sign_map: SignMap,
    /// Report a tachometer reading (counts/s, exact theta_dot) in the raw sample, as the HIL
    /// backend does.
    pub tachometer: bool,
    /// A link held by hand or a rubber band, as in the report's identification experiments
    /// (2.3.4: arm held for the pendulum's free response; 2.3.5: pendulum held for the arm
    /// step). Default: nothing held.
    pub hold: Hold,
    /// Pushes on the pendulum (TOML `[[plant.device.push]]`, default none): torque pulses a
    /// hand or a flick would give, the disturbance a recovery is tested against. Simulator
    /// only.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub push: Vec<Push>,
}

/// A torque pulse on the pendulum joint: `torque_nm` held over `[t_s, t_s + duration_s)` (in
/// the direction of positive alpha). Its impulse `torque_nm * duration_s` \[N m s\] changes
/// the pendulum's angular momentum by as much.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// Start of the pulse \[s\] (>= 0).
    pub t_s: f64,
    /// Length of the pulse \[s\] (> 0, at most 1 s).
    pub duration_s: f64,
    /// Torque on the pendulum \[N m\] (signed, |torque| <= 1).
    pub torque_nm: f64,
}

impl Push {
    /// The torque at time `t` \[N m\].
    #[inline]
    pub fn torque_at(&self, t: f64) -> f64 {
        if t >= self.t_s && t < self.t_s + self.duration_s {
            self.torque_nm
        } else {
            0.0
        }
    }

    /// Check the push (start, duration and torque in range).
    pub fn check(&self) -> Result<(), PushError> {
        if !(self.t_s >= 0.0 && self.t_s.is_finite()) {
            return Err(PushError::Start(self.t_s));
        }
        if !(self.duration_s > 0.0 && self.duration_s <= 1.0) {
            return Err(PushError::Duration(self.duration_s));
        }
        if self.torque_nm.is_nan() || self.torque_nm.abs() > 1.0 {
            return Err(PushError::Torque(self.torque_nm));
        }
        Ok(())
    }
}

/// What is wrong with a [`Push`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PushError {
    /// The start time \[s\] is negative or not finite.
    #[error("t_s must be finite and >= 0, got {0}")]
    Start(f64),
    /// The duration \[s\] is outside (0, 1].
    #[error("duration_s must be in (0, 1], got {0}")]
    Duration(f64),
    /// The torque \[N m\] is outside [-1, 1] (or NaN).
    #[error("torque_nm must be in [-1, 1] N m, got {0}")]
    Torque(f64),
}

/// Which link of the rig is immobilised (the held link keeps its initial angle from `x0`,
/// at zero rate). The static friction model acts on the arm only while nothing is held:
/// with the arm held it has nothing to act on, and the pendulum-held arm step of 2.3.5 is
/// modelled, as in the report, as a linear second-order system (no static friction).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Hold {
    /// The full rig, both links free.
    #[default]
    None,
    /// The arm is held at `x0[0]`: the pendulum swings about a fixed pivot.
    Arm,
    /// The pendulum is held to the arm at `x0[1]`: one rigid body on the motor shaft with
    /// inertia `M(alpha0)[0, 0]` (`Jtot` at `alpha0 = 0`) and the cable spring.
    Pendulum,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            substeps: 4,
            method: Method::Rk4,
            friction: FrictionModel::None,
            stick_velocity: 1e-2,
            quantize: true,
            noise_std: [0.0, 0.0],
            dropout_prob: 0.0,
            saturate: true,
            delay_samples: 0,
            seed: 0,
            x0: [0.0; 4],
            mismatch: Mismatch::default(),
            sign_map: SignMap::default(),
            tachometer: true,
            hold: Hold::None,
            push: Vec::new(),
        }
    }
}

/// Errors building a simulator (bad settings or parameters). Stepping never fails.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A setting is out of range.
    #[error("simulator setting `{key}`: {problem}")]
    Invalid {
        /// The setting's key.
        key: &'static str,
        /// What is wrong with its value.
        problem: String,
    },
    /// The settings file could not be parsed.
    #[error("{file}: {message}")]
    Parse {
        /// The settings file.
        file: String,
        /// The TOML error (line, key, problem).
        message: String,
    },
    /// The (true) parameters are invalid.
    #[error(transparent)]
    Params(#[from] ParamsError),
}

impl SimConfig {
    /// Check every setting; the error names the key.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |key: &'static str, problem: String| Err(SimError::Invalid { key, problem });
        if self.substeps == 0 || self.substeps > 10_000 {
            return bad(
                "substeps",
                format!("must be in 1..=10000, got {}", self.substeps),
            );
        }
        if !(self.stick_velocity > 0.0 && self.stick_velocity.is_finite()) {
            return bad(
                "stick_velocity",
                format!("must be > 0 and finite, got {}", self.stick_velocity),
            );
        }
        for (i, s) in self.noise_std.iter().enumerate() {
            if !(*s >= 0.0 && s.is_finite()) {
                return bad(
                    "noise_std",
                    format!("entry {i} must be >= 0 and finite, got {s}"),
                );
            }
        }
        if !(0.0..1.0).contains(&self.dropout_prob) {
            return bad(
                "dropout_prob",
                format!("must be in [0, 1), got {}", self.dropout_prob),
            );
        }
        if self.delay_samples > 10_000 {
            return bad(
                "delay_samples",
                format!("must be <= 10000, got {}", self.delay_samples),
            );
        }
        // A start the rig can be in: angles within a thousand radians (the pendulum may have
        // turned over many times), rates within 1e3 rad/s (the motor's no-load speed is about
        // 570 rad/s); 1e300 only overflows the integrator.
        const X0: crate::limits::Limit = crate::limits::Limit::closed(-1e3, 1e3);
        if let Err(e) = X0.check_each("x0", &self.x0) {
            return bad(
                "x0",
                format!(
                    "{} = {}: {} (allowed {})",
                    e.key, e.value, e.problem, e.allowed
                ),
            );
        }
        for (key, v) in self.mismatch.fields() {
            if !(v > 0.0 && v.is_finite()) {
                return bad(key, format!("must be > 0 and finite, got {v}"));
            }
        }
        if let Err(problem) = self.sign_map.validate() {
            return bad("sign_map", problem.to_string());
        }
        for (i, p) in self.push.iter().enumerate() {
            if let Err(e) = p.check() {
                return bad("push", format!("entry {i}: {e}"));
            }
        }
        Ok(())
    }

    /// Parse and validate TOML; `file` names the source in errors.
    pub fn from_toml_str(text: &str, file: &Path) -> Result<Self, SimError> {
        let cfg: SimConfig = toml::from_str(text).map_err(|e| SimError::Parse {
            file: file.display().to_string(),
            message: e.message().trim().replace('\n', " "),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }
}

/// External disturbances, evaluated at the start of every substep and held over it.
/// Implementations must not allocate (they run inside the real-time loop when the simulator
/// is the device).
pub trait Disturbance: Send {
    /// Voltage added to the (delayed) command before saturation \[V\].
    fn voltage(&mut self, _t: f64, _x: &State) -> f64 {
        0.0
    }
    /// Torques `[on theta, on alpha]` \[N m\].
    fn torque(&mut self, _t: f64, _x: &State) -> [f64; 2] {
        [0.0, 0.0]
    }
}

/// The true plant. See the module documentation.
pub struct Simulator {
    cfg: SimConfig,
    params: Params,
    model: Model,
    x: State,
    /// Sample counter; the time is `k Ts` (no accumulated round-off).
    k: u64,
    ts: f64,
    h: f64,
    /// Voltage threshold of the dead-zone model, `tau_s Rm / Km`.
    v_dead: f64,
    /// Ring buffer of delayed commands (length `delay_samples`), allocated once.
    delay: Vec<f64>,
    delay_pos: usize,
    rng_noise: ChaCha8Rng,
    rng_drop: ChaCha8Rng,
    disturbance: Option<Box<dyn Disturbance>>,
    /// Motor terminal voltage over the last period (after delay, disturbance, saturation).
    v_motor: f64,
    stuck: bool,
    raw: RawSample,
    meas: Measurement,
}

impl std::fmt::Debug for Simulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulator")
            .field("t", &self.time())
            .field("x", &self.x)
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

impl Simulator {
    /// A simulator whose true parameters are `params` scaled by `cfg.mismatch` (the default
    /// mismatch is the identity, so a given true set is used exactly as is).
    pub fn new(params: &Params, cfg: &SimConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        let p = cfg.mismatch.apply(params);
        p.validate(Path::new("simulator parameters"))?;
        let ts = p.Ts;
        let mut rng_noise = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng_noise.set_stream(0);
        let mut rng_drop = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng_drop.set_stream(1);
        let mut sim = Self {
            cfg: cfg.clone(),
            params: p,
            model: Model::new(&p),
            x: Vector4::from(cfg.x0),
            k: 0,
            ts,
            h: ts / cfg.substeps as f64,
            v_dead: p.tau_s * p.Rm / p.Km,
            delay: vec![0.0; cfg.delay_samples],
            delay_pos: 0,
            rng_noise,
            rng_drop,
            disturbance: None,
            v_motor: 0.0,
            stuck: false,
            raw: RawSample::default(),
            meas: Measurement::default(),
        };
        sim.sample(true);
        Ok(sim)
    }

    /// Install (or replace) the disturbance hook.
    pub fn set_disturbance(&mut self, d: Box<dyn Disturbance>) {
        self.disturbance = Some(d);
    }

    /// Remove the disturbance hook.
    pub fn clear_disturbance(&mut self) {
        self.disturbance = None;
    }

    /// Restart at `x0` and `t = 0` with fresh random streams (same seed), an empty delay line
    /// and a new initial sample.
    pub fn reset(&mut self, x0: &State) {
        self.x = *x0;
        self.k = 0;
        self.delay.iter_mut().for_each(|v| *v = 0.0);
        self.delay_pos = 0;
        self.rng_noise = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        self.rng_noise.set_stream(0);
        self.rng_drop = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        self.rng_drop.set_stream(1);
        self.v_motor = 0.0;
        self.stuck = false;
        self.sample(true);
    }

    /// Advance one sample period with the command `v_cmd` [model volts] held, then sample the
    /// sensors. A non-finite command is applied as 0 V (the safety layer upstream decides what
    /// a NaN means; the physics must not be poisoned by it). Returns the new measurement.
    pub fn step(&mut self, v_cmd: f64) -> Measurement {
        let v_cmd = if v_cmd.is_finite() { v_cmd } else { 0.0 };
        let v = if self.delay.is_empty() {
            v_cmd
        } else {
            let out = self.delay[self.delay_pos];
            self.delay[self.delay_pos] = v_cmd;
            self.delay_pos = (self.delay_pos + 1) % self.delay.len();
            out
        };
        let t0 = self.time();
        for j in 0..self.cfg.substeps {
            let t = t0 + j as f64 * self.h;
            self.substep(t, v);
        }
        self.k += 1;
        self.sample(false);
        self.meas
    }

    /// One substep of length `h` from time `t` with the delayed command `v`.
    fn substep(&mut self, t: f64, v: f64) {
        let (dv, mut tau) = match self.disturbance.as_mut() {
            Some(d) => (d.voltage(t, &self.x), d.torque(t, &self.x)),
            None => (0.0, [0.0, 0.0]),
        };
        for p in &self.cfg.push {
            tau[1] += p.torque_at(t);
        }
        let mut vm = v + dv;
        if !vm.is_finite() {
            vm = 0.0;
        }
        if self.cfg.saturate {
            vm = vm.clamp(-self.params.Vsat, self.params.Vsat);
        }
        self.v_motor = vm;
        let m = self.model;
        let h = self.h;
        let method = self.cfg.method;
        match self.cfg.hold {
            Hold::None => {}
            Hold::Arm => {
                self.stuck = true;
                self.x[0] = self.cfg.x0[0];
                self.x[2] = 0.0;
                self.x = rk(method, &self.x, h, |x| {
                    let (r, mass) = gen_forces(&m, x, vm, tau[0], tau[1]);
                    Vector4::new(0.0, x[3], 0.0, r[1] / mass[(1, 1)])
                });
                return;
            }
            Hold::Pendulum => {
                self.stuck = false;
                self.x[1] = self.cfg.x0[1];
                self.x[3] = 0.0;
                self.x = rk(method, &self.x, h, |x| {
                    let (r, mass) = gen_forces(&m, x, vm, tau[0], tau[1]);
                    Vector4::new(x[2], 0.0, r[0] / mass[(0, 0)], 0.0)
                });
                return;
            }
        }
        let still = self.x[2].abs() < self.cfg.stick_velocity;
        match self.cfg.friction {
            FrictionModel::None => {
                self.stuck = false;
                self.x = rk(method, &self.x, h, |x| accel_f(&m, x, vm, tau[0], tau[1]));
            }
            FrictionModel::DeadZone => {
                self.stuck = false;
                let ve = if still {
                    dead_zone(vm, self.v_dead)
                } else {
                    vm
                };
                self.x = rk(method, &self.x, h, |x| accel_f(&m, x, ve, tau[0], tau[1]));
            }
            FrictionModel::Coulomb => {
                let tau_s = self.params.tau_s;
                let tf = if still {
                    // The torque friction must supply to keep theta_ddot = 0 at theta_dot = 0.
                    let mut x0 = self.x;
                    x0[2] = 0.0;
                    let (r, mass) = gen_forces(&m, &x0, vm, tau[0], tau[1]);
                    let add = r[1] / mass[(1, 1)];
                    let tau_hold = mass[(0, 1)] * add - r[0];
                    if tau_hold.abs() <= tau_s {
                        None
                    } else {
                        Some(tau_s * tau_hold.signum())
                    }
                } else {
                    Some(-tau_s * self.x[2].signum())
                };
                match tf {
                    None => {
                        // Stuck: theta fixed, the pendulum swings about a fixed pivot.
                        self.stuck = true;
                        self.x[2] = 0.0;
                        self.x = rk(method, &self.x, h, |x| {
                            let (r, mass) = gen_forces(&m, x, vm, tau[0], tau[1]);
                            Vector4::new(0.0, x[3], 0.0, r[1] / mass[(1, 1)])
                        });
                    }
                    Some(tf) => {
                        self.stuck = false;
                        self.x = rk(method, &self.x, h, |x| {
                            accel_f(&m, x, vm, tau[0] + tf, tau[1])
                        });
                    }
                }
            }
        }
    }

    /// Sample the sensors at the current state (noise, quantisation, dropout).
    fn sample(&mut self, first: bool) {
        // Draw every random number every sample, whatever the settings, so that the streams
        // stay aligned and a trajectory depends on the seed only.
        let n0: f64 = self.rng_noise.sample(StandardNormal);
        let n1: f64 = self.rng_noise.sample(StandardNormal);
        let drop = self.rng_drop.random::<f64>() < self.cfg.dropout_prob;
        let t = self.time();
        if drop && !first {
            // Stale sample: same readings, new timestamp.
            self.raw.t_hw = Some(t);
            return;
        }
        let map = &self.cfg.sign_map;
        let theta = self.x[0] + self.cfg.noise_std[0] * n0;
        let alpha = self.x[1] + self.cfg.noise_std[1] * n1;
        let (enc0, enc1) = map.counts_from_model(theta, alpha);
        let current = (self.v_motor - self.params.Km * self.x[2]) / self.params.Rm;
        self.raw = RawSample {
            enc0,
            enc1,
            tach0_cps: if self.cfg.tachometer {
                Some(self.x[2] / (map.theta_sign * map.rad_per_count()))
            } else {
                None
            },
            current_a: map.current_sign * current,
            amp_fault: false,
            stall_detected: false,
            stall_error: false,
            t_hw: Some(t),
        };
        self.meas = if self.cfg.quantize {
            map.to_model(&self.raw)
        } else {
            Measurement {
                theta,
                alpha,
                theta_dot_tach: self.cfg.tachometer.then_some(self.x[2]),
                current,
            }
        };
    }

    /// The last measurement in model units (quantised if `quantize`).
    pub fn measurement(&self) -> Measurement {
        self.meas
    }

    /// The last sample in the device's raw conventions (integer counts).
    pub fn raw(&self) -> RawSample {
        self.raw
    }

    /// The true state.
    pub fn state(&self) -> State {
        self.x
    }

    /// Simulated time \[s\] (`k Ts`).
    pub fn time(&self) -> f64 {
        self.k as f64 * self.ts
    }

    /// Number of sample periods stepped since the start / last reset.
    pub fn steps_taken(&self) -> u64 {
        self.k
    }

    /// Motor terminal voltage during the last substep (after delay, disturbance, saturation).
    pub fn motor_voltage(&self) -> f64 {
        self.v_motor
    }

    /// True when the Coulomb model held the arm during the last substep.
    pub fn arm_stuck(&self) -> bool {
        self.stuck
    }

    /// The true parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The settings.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Sample period \[s\].
    pub fn ts(&self) -> f64 {
        self.ts
    }
}

/// Simulink dead-zone: 0 inside `[-w, w]`, shifted by `w` outside.
#[inline]
fn dead_zone(v: f64, w: f64) -> f64 {
    if v > w {
        v - w
    } else if v < -w {
        v + w
    } else {
        0.0
    }
}

/// Generalised forces `r` (so that `M qdd = r`) and the mass matrix, from the model's own
/// accelerations (`r = M a`), so the physics lives in one place (`model.rs`).
#[inline]
fn gen_forces(
    m: &Model,
    x: &State,
    v: f64,
    tau_theta: f64,
    tau_alpha: f64,
) -> (Vector2<f64>, nalgebra::Matrix2<f64>) {
    let mass = m.mass(x[1]);
    let a = m.accel_with_torque(x, v, tau_theta);
    (mass * a + Vector2::new(0.0, tau_alpha), mass)
}

/// `x_dot` with extra torques on both joints.
#[inline]
fn accel_f(m: &Model, x: &State, v: f64, tau_theta: f64, tau_alpha: f64) -> State {
    if tau_alpha == 0.0 {
        return m.f_with_torque(x, v, tau_theta);
    }
    let a = m.accel_with_torque(x, v, tau_theta);
    let mass = m.mass(x[1]);
    let det = mass[(0, 0)] * mass[(1, 1)] - mass[(0, 1)] * mass[(1, 0)];
    // M^-1 [0, tau_alpha]
    let extra = Vector2::new(
        -mass[(0, 1)] * tau_alpha / det,
        mass[(0, 0)] * tau_alpha / det,
    );
    Vector4::new(x[2], x[3], a[0] + extra[0], a[1] + extra[1])
}

/// One explicit RK step of `x' = f(x)` (input held).
#[inline]
fn rk(method: Method, x: &State, h: f64, f: impl Fn(&State) -> State) -> State {
    match method {
        Method::Rk4 => {
            let k1 = f(x);
            let k2 = f(&(x + k1 * (0.5 * h)));
            let k3 = f(&(x + k2 * (0.5 * h)));
            let k4 = f(&(x + k3 * h));
            x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
        }
        Method::Rk2 => {
            let k1 = f(x);
            let k2 = f(&(x + k1 * h));
            x + (k1 + k2) * (0.5 * h)
        }
    }
}

#[cfg(test)]
mod tests;
