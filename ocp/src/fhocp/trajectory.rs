//! The trajectory file: an FHOCP solution as JSON, for replay (runtime) and tracking (MPC).
//!
//! # Schema (all SI: s, rad, rad/s, V)
//! ```text
//! {
//!   "status": "Solved" | "MaxIterations" | "TimeLimit" | "LineSearchFailed" | "QpInfeasible" | "QpFailed" | "NumericalError",
//!   "iterations": int,              // SQP iterations
//!   "solve_time_s": float,          // wall time of the solve
//!   "cost": float,                  // objective at the solution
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

use super::problem::Problem;
use crate::nlp::{KktResiduals, SqpStatus};
use qube_plant::Params;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors from reading or writing a trajectory file.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("{file}: cannot read or write: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not a trajectory file: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: inconsistent trajectory: {problem}")]
    Invalid { file: PathBuf, problem: String },
}

/// The re-simulation on the substep grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resim {
    pub dt: f64,
    pub t: Vec<f64>,
    pub u: Vec<f64>,
    pub x: Vec<[f64; 4]>,
    pub max_abs_theta: f64,
    pub max_abs_voltage: f64,
}

/// An FHOCP solution (see the module docs for the file schema).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Trajectory {
    pub status: SqpStatus,
    pub iterations: usize,
    pub solve_time_s: f64,
    pub cost: f64,
    pub kkt: KktResiduals,
    pub init: String,
    pub qp_solver: String,
    pub min_time_s: Option<f64>,
    pub dt: f64,
    pub t: Vec<f64>,
    pub u: Vec<f64>,
    pub x: Vec<[f64; 4]>,
    pub resim: Resim,
    pub params: Params,
    pub problem: Problem,
}

impl Trajectory {
    /// Horizon length [s].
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

    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), TrajectoryError> {
        let path = path.as_ref();
        let text = serde_json::to_string(self).expect("Trajectory always serialises");
        std::fs::write(path, text).map_err(|source| TrajectoryError::Io {
            file: path.to_path_buf(),
            source,
        })
    }

    /// Read and check a trajectory file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, TrajectoryError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let tr: Trajectory = serde_json::from_str(&text).map_err(|e| TrajectoryError::Parse {
            file: path.to_path_buf(),
            message: e.to_string(),
        })?;
        tr.check().map_err(|problem| TrajectoryError::Invalid {
            file: path.to_path_buf(),
            problem,
        })?;
        Ok(tr)
    }

    /// Consistency of the array sizes and values.
    pub fn check(&self) -> Result<(), String> {
        let n = self.u.len();
        if n == 0 {
            return Err("no intervals".into());
        }
        if self.t.len() != n + 1 || self.x.len() != n + 1 {
            return Err(format!(
                "{} inputs but {} times and {} states",
                n,
                self.t.len(),
                self.x.len()
            ));
        }
        if self.dt.is_nan() || self.dt <= 0.0 || self.resim.dt.is_nan() || self.resim.dt <= 0.0 {
            return Err("non-positive time step".into());
        }
        if self.resim.x.len() != self.resim.u.len() + 1 || self.resim.t.len() != self.resim.x.len()
        {
            return Err("resim arrays have inconsistent lengths".into());
        }
        let finite = self
            .u
            .iter()
            .chain(self.x.iter().flatten())
            .chain(self.resim.x.iter().flatten())
            .all(|v| v.is_finite());
        if !finite {
            return Err("non-finite values".into());
        }
        Ok(())
    }
}
