//! The LTV-MPC of `qube_mpc::ltv` as a scenario controller (`[controller.swingup] kind = "mpc"`).
//!
//! The reference is either a trajectory file (the FHOCP output, or any JSON with `t`, `u`, `x`)
//! or an upright set-point `theta_ref`. A trajectory is resimulated on the loop's 2 ms grid from
//! its first state with its inputs held (RK4 on the *design* model, the integrator the FHOCP
//! itself uses), so the MPC sees a dynamically consistent reference at every tick and the
//! compact trajectory files need no stored resimulation.
//!
//! The `[controller.swingup.settings]` table holds [`LtvSettings`] keys (unknown keys and bad
//! values are errors naming the key). `realtime` defaults to the scenario's clock: in simulated
//! time the wall clock says nothing about the plant, so the budget is not enforced unless the
//! file sets `realtime = true` explicitly (which is how a timeout is injected in tests).

use crate::control::mpc::{ArtefactReceiver, MpcController};
use crate::control::{Controller, Trajectory, TrajectoryError};
use qube_mpc::ltv::{
    BudgetedSolver, LtvError, LtvMpc, LtvSettings, NativeWithRescue, RefTrajectory, Reference,
    ReferenceError,
};
use qube_plant::integrate::step;
use qube_plant::limits::{short, OutOfRange};
use qube_plant::{Method, Model, Params, State};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `[controller.swingup] kind = "mpc"`: reference and settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MpcSpec {
    /// Trajectory reference (`t`, `u`, `x` JSON), relative to the scenario file.
    #[serde(default)]
    pub file: Option<PathBuf>,
    /// Set-point reference: the arm at `theta_ref` \[rad\] with the pendulum up.
    #[serde(default)]
    pub theta_ref: Option<f64>,
    /// [`LtvSettings`] keys; missing keys take the defaults.
    #[serde(default)]
    pub settings: toml::Table,
}

/// A trajectory whose input intervals are not whole ticks ([`resimulate`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("interval {k} lasts {len} s, not a whole number of {ts} s ticks")]
pub struct ResimulateError {
    /// The interval.
    pub k: usize,
    /// Its length \[s\].
    pub len: f64,
    /// The tick \[s\].
    pub ts: f64,
}

/// An MPC section that cannot be built; the message names the key.
#[derive(Debug, thiserror::Error)]
pub enum MpcSpecError {
    /// The `settings` table does not parse as [`LtvSettings`] (unknown key, wrong type).
    #[error("key `settings`: {0}")]
    SettingsTable(String),
    /// A setting is out of its range (the key is `settings.KEY`).
    #[error(transparent)]
    Settings(OutOfRange),
    /// `settings.ts` is not the loop's sample time.
    #[error("settings.ts = {}: must equal the loop's sample time (allowed {})", short(*ts), short(*loop_ts))]
    SampleTime {
        /// The settings' sample time \[s\].
        ts: f64,
        /// The loop's \[s\].
        loop_ts: f64,
    },
    /// The trajectory file cannot be loaded.
    #[error("key `file`: {0}")]
    File(#[source] Box<TrajectoryError>),
    /// The trajectory is not on whole ticks.
    #[error("key `file`: {0}")]
    Resimulate(#[source] ResimulateError),
    /// The trajectory is not a usable reference.
    #[error("key `file`: {0}")]
    Reference(#[source] ReferenceError),
    /// The set point is not a usable reference.
    #[error("key `theta_ref`: {0}")]
    SetPoint(#[source] ReferenceError),
    /// Neither or both of `file` and `theta_ref`.
    #[error("give exactly one reference: `file` (trajectory) or `theta_ref` (set-point)")]
    OneReference,
    /// The MPC cannot be built on this reference (boxed: a large error on a rarely taken
    /// path).
    #[error(transparent)]
    Mpc(Box<LtvError>),
}

impl From<LtvError> for MpcSpecError {
    fn from(e: LtvError) -> Self {
        MpcSpecError::Mpc(Box::new(e))
    }
}

/// A trajectory on the tick grid: times, states (one more than inputs), inputs.
pub type Resimulated = (Vec<f64>, Vec<State>, Vec<f64>);

/// Resimulate `tr` on the `ts` grid: `u[k]` held over `[t[k], t[k+1])` (each interval must be
/// a whole number of ticks), RK4 steps of `ts` on `model` from `x[0]` (or rest when `x` is
/// empty). Returns (t, x, u) with one input per tick.
pub fn resimulate(model: &Model, tr: &Trajectory, ts: f64) -> Result<Resimulated, ResimulateError> {
    let n = tr.u.len();
    let mut x = match tr.x.first() {
        Some(x0) => State::from(*x0),
        None => State::zeros(),
    };
    let mut ts_out = vec![0.0];
    let mut xs = vec![x];
    let mut us = Vec::new();
    let end = tr.t[0] + tr.duration();
    for k in 0..n {
        let t1 = if k + 1 < tr.t.len() { tr.t[k + 1] } else { end };
        let len = t1 - tr.t[k];
        let ticks = (len / ts).round();
        if ticks < 1.0 || (ticks * ts - len).abs() > 1e-6 * ts {
            return Err(ResimulateError { k, len, ts });
        }
        for _ in 0..ticks as usize {
            x = step(model, Method::Rk4, &x, tr.u[k], ts);
            us.push(tr.u[k]);
            ts_out.push(us.len() as f64 * ts);
            xs.push(x);
        }
    }
    Ok((ts_out, xs, us))
}

/// The settings of `spec` with the clock's default for `realtime`.
pub fn settings(spec: &MpcSpec, realtime_clock: bool) -> Result<LtvSettings, MpcSpecError> {
    let mut s: LtvSettings = spec
        .settings
        .clone()
        .try_into()
        .map_err(|e: toml::de::Error| {
            MpcSpecError::SettingsTable(e.message().trim().to_string())
        })?;
    if !spec.settings.contains_key("realtime") {
        s.realtime = realtime_clock;
    }
    s.validate().map_err(|e| match e {
        qube_mpc::ltv::LtvSettingsError::Invalid(e) => {
            MpcSpecError::Settings(e.under_key("settings"))
        }
    })?;
    Ok(s)
}

/// Build the MPC controller of `spec` on the design parameters; `resolve` maps the file path;
/// `name` is the controller's name in the log.
pub fn build(
    spec: &MpcSpec,
    p: &Params,
    realtime_clock: bool,
    resolve: impl Fn(&Path) -> PathBuf,
    name: &'static str,
) -> Result<(Box<dyn Controller>, ArtefactReceiver), MpcSpecError> {
    build_with_solver(
        spec,
        p,
        realtime_clock,
        resolve,
        name,
        NativeWithRescue::new,
    )
}

/// [`build`] with the QP solver made by `solver(horizon)` (the default is
/// [`NativeWithRescue`]; tests wrap it, e.g. in a fault-injecting solver).
pub fn build_with_solver<S: BudgetedSolver + Send + 'static>(
    spec: &MpcSpec,
    p: &Params,
    realtime_clock: bool,
    resolve: impl Fn(&Path) -> PathBuf,
    name: &'static str,
    solver: impl FnOnce(usize) -> S,
) -> Result<(Box<dyn Controller>, ArtefactReceiver), MpcSpecError> {
    let s = settings(spec, realtime_clock)?;
    let model = Model::new(p);
    if (s.ts - p.Ts).abs() > 1e-12 {
        return Err(MpcSpecError::SampleTime {
            ts: s.ts,
            loop_ts: p.Ts,
        });
    }
    let reference = match (&spec.file, spec.theta_ref) {
        (Some(f), None) => {
            let tr = Trajectory::load(&resolve(f)).map_err(|e| MpcSpecError::File(Box::new(e)))?;
            let (t, x, u) = resimulate(&model, &tr, s.ts).map_err(MpcSpecError::Resimulate)?;
            Reference::Trajectory(
                RefTrajectory::new(&model, &t, &x, &u).map_err(MpcSpecError::Reference)?,
            )
        }
        (None, Some(th)) => Reference::set_point(&model, th).map_err(MpcSpecError::SetPoint)?,
        _ => return Err(MpcSpecError::OneReference),
    };
    let mpc = LtvMpc::new(model, s, reference, solver(s.horizon))?;
    let (c, rx) = MpcController::new(name, mpc);
    Ok((Box::new(c), rx))
}

/// `[controller.balance] kind = "mpc"`: the balance controller after the catch has settled
/// (the stabiliser stays the catcher and the fallback). A set-point MPC (`theta_ref`, default
/// 0) that follows the scenario's `[reference]` on theta.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum BalanceSpec {
    /// The set-point LTV-MPC.
    Mpc {
        /// The set-point arm angle \[rad\] (TOML `theta_ref`, default 0).
        #[serde(default)]
        theta_ref: Option<f64>,
        /// The MPC's settings (TOML keys of `qube_mpc::ltv::LtvSettings`, default its defaults).
        #[serde(default)]
        settings: toml::Table,
    },
}

/// Build the balance MPC of `spec`.
pub fn build_balance(
    spec: &BalanceSpec,
    p: &Params,
    realtime_clock: bool,
) -> Result<(Box<dyn Controller>, ArtefactReceiver), MpcSpecError> {
    build_balance_with_solver(spec, p, realtime_clock, NativeWithRescue::new)
}

/// [`build_balance`] with the QP solver made by `solver(horizon)`.
pub fn build_balance_with_solver<S: BudgetedSolver + Send + 'static>(
    spec: &BalanceSpec,
    p: &Params,
    realtime_clock: bool,
    solver: impl FnOnce(usize) -> S,
) -> Result<(Box<dyn Controller>, ArtefactReceiver), MpcSpecError> {
    let BalanceSpec::Mpc {
        theta_ref,
        settings,
    } = spec;
    let s = MpcSpec {
        file: None,
        theta_ref: Some(theta_ref.unwrap_or(0.0)),
        settings: settings.clone(),
    };
    build_with_solver(
        &s,
        p,
        realtime_clock,
        |f| f.to_path_buf(),
        "mpc-balance",
        solver,
    )
}
