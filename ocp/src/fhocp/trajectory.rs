//! The trajectory file: an FHOCP solution as JSON, for replay (runtime) and tracking (MPC).
//!
//! # Schema (all SI: s, rad, rad/s, V)
//! ```text
//! {
//!   "status": "Solved" | "MaxIterations" | "TimeLimit" | "LineSearchFailed" | "QpInfeasible" | "QpFailed" | "NumericalError",
//!   "iterations": int,              // SQP iterations
//!   "solve_time_s": float,          // wall time of the solve
//!   "cost": float | null,           // objective at the solution (null: not finite)
//!   "kkt": { "stationarity": f, "feasibility": f, "complementarity": f },
//!   "init": "zero" | "ramp" | "file:<path>" | "multistart:<k>" | "min-time"
//!         | "replan:{shifted|library|brake}[:<the CLI's init>]",
//!   "qp_solver": "clarabel" | "riccati-ipm" | ...,
//!   "min_time_s": float | null,     // T* of the minimum-time variant, else null
//!   "dt": float,                    // control interval [s]
//!   "t": [float; N+1],              // node times, t[0] = 0, t[N] = horizon
//!   "u": [float; N],                // voltage held over [t[k], t[k+1])
//!   "x": [[theta, alpha, theta_dot, alpha_dot]; N+1],   // shooting nodes
//!   "resim": {                      // re-simulation from x0 with u held, on the RK4 substep
//!                                   //   (optional when read: re-derived from u if absent)
//!     "dt": float,                  //   grid (2 ms for the report's problem)
//!     "t": [float; N*M+1], "u": [float; N*M], "x": [[f64; 4]; N*M+1],
//!     "max_abs_theta": float, "max_abs_voltage": float
//!   },
//!   "params": { ... qube_plant::Params ... },
//!   "problem": { ... super::Problem ... }
//! }
//! ```
//! [`Trajectory::voltage_at`] and [`Trajectory::state_at`] answer "what to apply / where the
//! plant should be" at any time; [`Trajectory::summary`] is the object minus the arrays.

use super::export::Format;
use super::problem::Problem;
use crate::nlp::{KktResiduals, SqpStatus};
use qube_plant::Params;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors from reading or writing a trajectory file.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    /// The file could not be written.
    #[error(transparent)]
    Write(#[from] qube_plant::files::WriteError),
    /// The file is not a trajectory (JSON error or wrong schema).
    #[error("{file}: not a trajectory file: {message}")]
    Parse {
        /// The trajectory file.
        file: PathBuf,
        /// The JSON error.
        message: String,
    },
    /// The trajectory's arrays do not fit together.
    #[error("{file}: inconsistent trajectory: {problem}")]
    Invalid {
        /// The trajectory file.
        file: PathBuf,
        /// What is inconsistent (array lengths, grid, times).
        problem: String,
    },
}

/// What is inconsistent in a trajectory's arrays ([`Trajectory::check`]; the `problem` of
/// [`TrajectoryError::Invalid`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryProblem {
    /// No intervals (`u` is empty).
    #[error("no intervals")]
    NoIntervals,
    /// The node arrays' lengths do not fit (`N` inputs need `N + 1` times and states).
    #[error("{inputs} inputs but {times} times and {states} states")]
    Lengths {
        /// Inputs `u`.
        inputs: usize,
        /// Times `t`.
        times: usize,
        /// States `x`.
        states: usize,
    },
    /// The node time step is not positive \[s\].
    #[error("time step dt = {0:e} s is not positive")]
    TimeStep(f64),
    /// A node time is off the `k dt` grid.
    #[error(
        "t[{k}] = {t:e} s, expected k dt = {want:e} s (times must run forward on the dt grid)"
    )]
    OffGrid {
        /// The node.
        k: usize,
        /// Its time \[s\].
        t: f64,
        /// `k dt` \[s\].
        want: f64,
    },
    /// A NaN or infinity in `u` or `x`.
    #[error("non-finite values in u or x")]
    NonFiniteNodes,
    /// The re-simulation's time step is not positive.
    #[error("non-positive resim time step")]
    ResimTimeStep,
    /// The re-simulation's arrays' lengths do not fit.
    #[error("resim arrays have inconsistent lengths")]
    ResimLengths,
    /// A NaN or infinity in the re-simulation.
    #[error("non-finite values in resim")]
    NonFiniteResim,
}

/// The re-simulation on the substep grid.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resim {
    /// Substep \[s\] of the re-simulation grid (2 ms for the report's problem).
    pub dt: f64,
    /// Times \[s\] of the substep grid, `N M + 1` of them.
    pub t: Vec<f64>,
    /// Voltage \[V\] held over each substep.
    pub u: Vec<f64>,
    /// States `[theta, alpha, theta_dot, alpha_dot]` [rad, rad/s] on the substep grid.
    pub x: Vec<[f64; 4]>,
    /// Largest `|theta|` \[rad\] of the re-simulation (the arm-bound check).
    pub max_abs_theta: f64,
    /// Largest `|V|` \[V\] of the re-simulation (the input-bound check).
    pub max_abs_voltage: f64,
}

/// An FHOCP solution (see the module docs for the file schema).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Trajectory {
    /// How the SQP ended.
    pub status: SqpStatus,
    /// SQP iterations.
    pub iterations: usize,
    /// Wall time of the solve \[s\].
    pub solve_time_s: f64,
    /// NaN after a failed solve: written as `null` (JSON has no NaN) and read back as NaN.
    #[serde(deserialize_with = "f64_or_null")]
    pub cost: f64,
    /// KKT residuals at the returned point.
    pub kkt: KktResiduals,
    /// Where the initial guess came from (`zero`, `ramp`, `file:<path>`, `multistart:<k>`,
    /// `min-time`, `replan:...`).
    pub init: String,
    /// The QP backend of the SQP (`riccati-ipm`, `clarabel`, ...).
    pub qp_solver: String,
    /// `T*` \[s\] of the minimum-time variant; `None` for a fixed horizon.
    pub min_time_s: Option<f64>,
    /// Control interval \[s\].
    pub dt: f64,
    /// Node times \[s\], `t[0] = 0`, `t[N]` = the horizon.
    pub t: Vec<f64>,
    /// Voltage \[V\] held over `[t[k], t[k+1])`.
    pub u: Vec<f64>,
    /// Shooting nodes `[theta, alpha, theta_dot, alpha_dot]` [rad, rad/s].
    pub x: Vec<[f64; 4]>,
    /// Absent in compact files (`scenarios/data/fhocp_default.json`): [`Trajectory::load`]
    /// re-derives it from `u`, the problem and the parameters.
    #[serde(default)]
    pub resim: Resim,
    /// The plant parameters the problem was solved for.
    pub params: Params,
    /// The problem that was solved.
    pub problem: Problem,
}

impl Trajectory {
    /// Horizon length \[s\].
    pub fn horizon(&self) -> f64 {
        *self.t.last().unwrap_or(&0.0)
    }

    /// The voltage to apply at time `t`: `u[k]` on `[t_k, t_{k+1})`, 0 before 0 and from the
    /// end of the horizon on (the sequence is over; a stabiliser takes it from there).
    pub fn voltage_at(&self, t: f64) -> f64 {
        if t.is_nan() || t < 0.0 || t >= self.horizon() || self.u.is_empty() {
            return 0.0;
        }
        let k = ((t / self.dt) as usize).min(self.u.len() - 1);
        // Guard against rounding at interval boundaries.
        let k = if k + 1 < self.t.len() && t >= self.t[k + 1] {
            k + 1
        } else {
            k
        };
        self.u[k.min(self.u.len() - 1)]
    }

    /// The planned state at time `t`, linearly interpolated on the re-simulation grid and
    /// clamped to its ends.
    pub fn state_at(&self, t: f64) -> [f64; 4] {
        let r = &self.resim;
        if r.x.is_empty() {
            return [0.0; 4];
        }
        if t.is_nan() || t <= 0.0 {
            return r.x[0];
        }
        let last = r.x.len() - 1;
        let s = t / r.dt;
        if s >= last as f64 {
            return r.x[last];
        }
        let i = s.floor() as usize;
        let w = s - i as f64;
        let (a, b) = (r.x[i], r.x[i + 1]);
        [
            a[0] + w * (b[0] - a[0]),
            a[1] + w * (b[1] - a[1]),
            a[2] + w * (b[2] - a[2]),
            a[3] + w * (b[3] - a[3]),
        ]
    }

    /// The summary object: the file minus its arrays (what `qube fhocp --json` prints).
    pub fn summary(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("Trajectory always serialises");
        if let Some(o) = v.as_object_mut() {
            for k in ["t", "u", "x"] {
                o.remove(k);
            }
            if let Some(r) = o.get_mut("resim").and_then(|r| r.as_object_mut()) {
                for k in ["t", "u", "x"] {
                    r.remove(k);
                }
            }
            o.insert("intervals".into(), serde_json::json!(self.u.len()));
            o.insert("horizon_s".into(), serde_json::json!(self.horizon()));
        }
        v
    }

    /// Write the trajectory as JSON (the schema above; `cost` NaN as `null`).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), TrajectoryError> {
        let text = serde_json::to_string(self).expect("Trajectory always serialises");
        Ok(qube_plant::files::write_file(path.as_ref(), text)?)
    }

    /// Write in `format` ([`super::export`]: JSON, CSV, NPZ, MAT).
    pub fn save_as(&self, path: impl AsRef<Path>, format: Format) -> Result<(), TrajectoryError> {
        super::export::save(self, path.as_ref(), format)
    }

    /// Read and check a trajectory file (at most [`qube_plant::files::JSON_LIMIT`]); the
    /// embedded parameters and problem are validated, and a missing `resim` is re-derived.
    /// The reader follows the extension (`.csv`, `.npz`, `.mat`: the exports of
    /// [`super::export`]); any other file is JSON.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, TrajectoryError> {
        let path = path.as_ref();
        super::export::load(path, Format::from_path(path).unwrap_or(Format::Json))
    }

    /// [`Self::load`] of JSON text; `file` names the source in error messages.
    pub fn from_json(text: &str, file: &Path) -> Result<Self, TrajectoryError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let tr: Trajectory =
            serde_path_to_error::deserialize(de).map_err(|e| TrajectoryError::Parse {
                file: file.to_path_buf(),
                message: match e.path().to_string().as_str() {
                    "." | "" => e.into_inner().to_string(),
                    key => format!("key `{key}`: {}", e.into_inner()),
                },
            })?;
        tr.validated(file)
    }

    /// The checks of [`Self::load`] on a parsed trajectory (every reader ends here, see
    /// [`super::export`]): the embedded parameters and problem validated, a missing `resim`
    /// re-derived from `u`, the arrays consistent.
    pub fn validated(mut self, file: &Path) -> Result<Self, TrajectoryError> {
        let invalid = |problem: String| TrajectoryError::Invalid {
            file: file.to_path_buf(),
            problem,
        };
        let tr = &mut self;
        tr.params.validate(file).map_err(|e| {
            invalid(format!(
                "embedded params: {}",
                strip_file(&e.to_string(), file)
            ))
        })?;
        tr.problem.validate(file).map_err(|e| {
            invalid(format!(
                "embedded problem: {}",
                strip_file(&e.to_string(), file)
            ))
        })?;
        if tr.resim.x.is_empty() && tr.resim.u.is_empty() && tr.resim.t.is_empty() {
            tr.check_nodes().map_err(|e| invalid(e.to_string()))?;
            tr.resim = super::resimulate(&tr.problem.ocp(&tr.params), &tr.u);
        }
        tr.check().map_err(|e| invalid(e.to_string()))?;
        Ok(self)
    }

    /// The node arrays alone (sizes, time running forward on the `dt` grid, finite values).
    fn check_nodes(&self) -> Result<(), TrajectoryProblem> {
        let n = self.u.len();
        if n == 0 {
            return Err(TrajectoryProblem::NoIntervals);
        }
        if self.t.len() != n + 1 || self.x.len() != n + 1 {
            return Err(TrajectoryProblem::Lengths {
                inputs: n,
                times: self.t.len(),
                states: self.x.len(),
            });
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(TrajectoryProblem::TimeStep(self.dt));
        }
        // t[k] = k dt to rounding: reversed, shuffled or unevenly spaced times are refused
        // (voltage_at indexes u by t / dt).
        for (k, &t) in self.t.iter().enumerate() {
            let want = k as f64 * self.dt;
            if !t.is_finite() || (t - want).abs() > 1e-6 * self.dt.max(want.abs()) {
                return Err(TrajectoryProblem::OffGrid { k, t, want });
            }
        }
        let finite = self
            .u
            .iter()
            .chain(self.x.iter().flatten())
            .all(|v| v.is_finite());
        if !finite {
            return Err(TrajectoryProblem::NonFiniteNodes);
        }
        Ok(())
    }

    /// Consistency of the array sizes and values.
    pub fn check(&self) -> Result<(), TrajectoryProblem> {
        self.check_nodes()?;
        if !(self.resim.dt.is_finite() && self.resim.dt > 0.0) {
            return Err(TrajectoryProblem::ResimTimeStep);
        }
        if self.resim.x.len() != self.resim.u.len() + 1 || self.resim.t.len() != self.resim.x.len()
        {
            return Err(TrajectoryProblem::ResimLengths);
        }
        if !self.resim.x.iter().flatten().all(|v| v.is_finite()) {
            return Err(TrajectoryProblem::NonFiniteResim);
        }
        Ok(())
    }
}

/// `text` without a leading `file: ` (an embedded section's error names the file already).
fn strip_file(text: &str, file: &Path) -> String {
    let prefix = format!("{}: ", file.display());
    text.strip_prefix(&prefix).unwrap_or(text).to_string()
}

/// An `f64` that may be written as `null` (serde_json writes NaN and infinities so).
fn f64_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}
