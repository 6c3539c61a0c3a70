//! The report's FHOCP (section 12) as data: a TOML file, every key optional, defaults = the
//! report's problem.
//!
//! ```toml
//! horizon = 5.0             # s
//! intervals = 250           # control intervals (voltage held over each)
//! substeps = 10             # RK4 substeps per interval (2 ms)
//! x0 = [0.0, 0.0, 0.0, 0.0] # [theta, alpha, theta_dot, alpha_dot], rad, rad/s
//! target = [0.0, 3.141592653589793, 0.0, 0.0]
//! cost_on_substeps = false  # true: running cost summed on the 2 ms grid
//! voltage_max = 10.0        # |V| <= voltage_max
//! theta_max_deg = 120.0     # |theta| <= theta_max_deg at the nodes
//! terminal_constraint = false  # true: x_N = target (equality)
//! [weights]                 # running cost sum_k w . (x_k - target)^2 + voltage V_k^2
//! theta = 1.0
//! alpha = 1.0
//! theta_dot = 0.0
//! alpha_dot = 0.0
//! voltage = 10.0
//! [terminal_weights]        # terminal cost w . (x_N - target)^2
//! theta = 10.0
//! alpha = 10000.0
//! theta_dot = 0.0
//! alpha_dot = 0.0
//! [min_time]                # the free-final-time variant (`qube fhocp --min-time`)
//! intervals = 50
//! substeps = 4
//! t_lo = 0.2
//! t_hi = 1.0
//! tol = 0.002             # bracket width of the bisection (min_time_bisection)
//! rel_tol = 0.0005          # the search stops within this fraction of its T* estimate
//! voltage_weight = 0.001
//! ```

use crate::nlp::{IntervalSpec, MsOcp, QuadCost};
use nalgebra::Vector4;
use qube_plant::{Model, Params};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors from loading or validating a problem file.
#[derive(Debug, thiserror::Error)]
pub enum ProblemError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: key `{key}`: {problem}")]
    Invalid {
        file: PathBuf,
        key: &'static str,
        problem: String,
    },
}

/// Running-cost weights on `(x - target)^2` and `V^2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Weights {
    pub theta: f64,
    pub alpha: f64,
    pub theta_dot: f64,
    pub alpha_dot: f64,
    pub voltage: f64,
}

impl Default for Weights {
    fn default() -> Self {
        Self {
            theta: 1.0,
            alpha: 1.0,
            theta_dot: 0.0,
            alpha_dot: 0.0,
            voltage: 10.0,
        }
    }
}

/// Terminal-cost weights on `(x_N - target)^2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TerminalWeights {
    pub theta: f64,
    pub alpha: f64,
    pub theta_dot: f64,
    pub alpha_dot: f64,
}

impl Default for TerminalWeights {
    fn default() -> Self {
        Self {
            theta: 10.0,
            alpha: 10000.0,
            theta_dot: 0.0,
            alpha_dot: 0.0,
        }
    }
}

/// The minimum-time variant: smallest horizon `T` for which `x_N = target` is reachable
/// under the bounds, found by bisection on `T` (each `T` a terminal-constrained solve on
/// `intervals` intervals of `T / intervals`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MinTime {
    pub intervals: usize,
    pub substeps: usize,
    /// Bisection bracket [s]; `t_hi` must be feasible.
    pub t_lo: f64,
    pub t_hi: f64,
    /// Bracket width at which the bisection stops [s].
    pub tol: f64,
    /// The search stops when its last feasible horizon is within this fraction of its
    /// `T*` estimate.
    pub rel_tol: f64,
    /// Small voltage weight that keeps each fixed-T problem well posed.
    pub voltage_weight: f64,
}

impl Default for MinTime {
    fn default() -> Self {
        Self {
            intervals: 50,
            substeps: 4,
            t_lo: 0.2,
            t_hi: 1.0,
            tol: 2e-3,
            rel_tol: 5e-4,
            voltage_weight: 1e-3,
        }
    }
}

/// A finite-horizon swing-up problem. `Default` is the report's section-12 problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Problem {
    pub horizon: f64,
    pub intervals: usize,
    pub substeps: usize,
    pub x0: [f64; 4],
    pub target: [f64; 4],
    pub cost_on_substeps: bool,
    pub voltage_max: f64,
    pub theta_max_deg: f64,
    pub terminal_constraint: bool,
    pub weights: Weights,
    pub terminal_weights: TerminalWeights,
    pub min_time: MinTime,
}

/// The report's arm bound `|theta| <= 120 deg` (section 12).
pub const REPORT_THETA_MAX_DEG: f64 = 120.0;

impl Default for Problem {
    fn default() -> Self {
        Self {
            horizon: 5.0,
            intervals: 250,
            substeps: 10,
            x0: [0.0; 4],
            target: [0.0, std::f64::consts::PI, 0.0, 0.0],
            cost_on_substeps: false,
            voltage_max: 10.0,
            theta_max_deg: REPORT_THETA_MAX_DEG,
            terminal_constraint: false,
            weights: Weights::default(),
            terminal_weights: TerminalWeights::default(),
            min_time: MinTime::default(),
        }
    }
}

impl Problem {
    /// Parse and validate TOML; `file` names the source in errors.
    pub fn from_toml_str(text: &str, file: &Path) -> Result<Self, ProblemError> {
        let p: Problem = toml::from_str(text).map_err(|e| ProblemError::Parse {
            file: file.to_path_buf(),
            message: qube_plant::params::toml_error_line(&e),
        })?;
        p.validate(file)?;
        Ok(p)
    }

    pub fn load(path: impl AsRef<Path>) -> Result<Self, ProblemError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ProblemError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("Problem always serialises")
    }

    /// Check every value; the error names the key.
    pub fn validate(&self, file: &Path) -> Result<(), ProblemError> {
        let bad = |key: &'static str, problem: String| ProblemError::Invalid {
            file: file.to_path_buf(),
            key,
            problem,
        };
        let pos = |key: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(key, format!("must be finite and > 0, got {v}")))
            }
        };
        let nonneg = |key: &'static str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(bad(key, format!("must be finite and >= 0, got {v}")))
            }
        };
        pos("horizon", self.horizon)?;
        if self.intervals == 0 {
            return Err(bad("intervals", "must be >= 1".into()));
        }
        if self.substeps == 0 {
            return Err(bad("substeps", "must be >= 1".into()));
        }
        if self.x0.iter().any(|v| !v.is_finite()) {
            return Err(bad("x0", "must be finite".into()));
        }
        if self.target.iter().any(|v| !v.is_finite()) {
            return Err(bad("target", "must be finite".into()));
        }
        pos("voltage_max", self.voltage_max)?;
        pos("theta_max_deg", self.theta_max_deg)?;
        if self.x0[0].abs() > self.theta_max_deg.to_radians() {
            return Err(bad("x0", "theta of x0 violates theta_max_deg".into()));
        }
        let w = &self.weights;
        nonneg("weights.theta", w.theta)?;
        nonneg("weights.alpha", w.alpha)?;
        nonneg("weights.theta_dot", w.theta_dot)?;
        nonneg("weights.alpha_dot", w.alpha_dot)?;
        nonneg("weights.voltage", w.voltage)?;
        let t = &self.terminal_weights;
        nonneg("terminal_weights.theta", t.theta)?;
        nonneg("terminal_weights.alpha", t.alpha)?;
        nonneg("terminal_weights.theta_dot", t.theta_dot)?;
        nonneg("terminal_weights.alpha_dot", t.alpha_dot)?;
        let m = &self.min_time;
        if m.intervals == 0 {
            return Err(bad("min_time.intervals", "must be >= 1".into()));
        }
        if m.substeps == 0 {
            return Err(bad("min_time.substeps", "must be >= 1".into()));
        }
        pos("min_time.t_lo", m.t_lo)?;
        pos("min_time.t_hi", m.t_hi)?;
        if m.t_hi <= m.t_lo {
            return Err(bad(
                "min_time.t_hi",
                format!("must exceed t_lo = {}", m.t_lo),
            ));
        }
        pos("min_time.tol", m.tol)?;
        pos("min_time.rel_tol", m.rel_tol)?;
        nonneg("min_time.voltage_weight", m.voltage_weight)?;
        Ok(())
    }

    /// Control interval length [s].
    pub fn dt(&self) -> f64 {
        self.horizon / self.intervals as f64
    }

    /// The multiple-shooting NLP of this problem with the given plant parameters.
    pub fn ocp(&self, params: &Params) -> MsOcp {
        let target = Vector4::from(self.target);
        let w = &self.weights;
        let tw = &self.terminal_weights;
        let th = self.theta_max_deg.to_radians();
        let inf = f64::INFINITY;
        let (xn_lo, xn_hi) = if self.terminal_constraint {
            (target, target)
        } else {
            (Vector4::repeat(-inf), Vector4::repeat(inf))
        };
        MsOcp {
            model: Model::new(params),
            n: self.intervals,
            spec: IntervalSpec {
                h: self.dt() / self.substeps as f64,
                substeps: self.substeps,
                cost_on_substeps: self.cost_on_substeps,
            },
            x0: Vector4::from(self.x0),
            stage_cost: QuadCost {
                wx: Vector4::new(w.theta, w.alpha, w.theta_dot, w.alpha_dot),
                xref: target,
                wu: w.voltage,
                uref: 0.0,
            },
            terminal_cost: QuadCost {
                wx: Vector4::new(tw.theta, tw.alpha, tw.theta_dot, tw.alpha_dot),
                xref: target,
                wu: 0.0,
                uref: 0.0,
            },
            u_lo: -self.voltage_max,
            u_hi: self.voltage_max,
            x_lo: Vector4::new(-th, -inf, -inf, -inf),
            x_hi: Vector4::new(th, inf, inf, inf),
            xn_lo,
            xn_hi,
        }
    }

    /// The problem a planner re-solves from arbitrary states ([`super::Replanner`]): the
    /// report's cost, bounds and integrator (RK4, 2 ms) on a 2 s horizon (100 intervals of
    /// 20 ms).
    ///
    /// Why shorter than the report's 5 s: an iteration costs 40 % as much, and the plans
    /// are the same where it matters, since after the swing-up (about 1.8 s from rest, less
    /// from most other states) the report's horizon only holds the upright at no cost.
    /// Figures in `docs/benchmarks.md`.
    pub fn replanning() -> Self {
        Self {
            horizon: 2.0,
            intervals: 100,
            ..Self::default()
        }
    }

    /// The fixed-horizon, terminal-constrained problem of the minimum-time search at `t`.
    pub fn min_time_problem(&self, t: f64) -> Problem {
        let m = &self.min_time;
        Problem {
            horizon: t,
            intervals: m.intervals,
            substeps: m.substeps,
            terminal_constraint: true,
            weights: Weights {
                theta: 0.0,
                alpha: 0.0,
                theta_dot: 0.0,
                alpha_dot: 0.0,
                voltage: m.voltage_weight,
            },
            terminal_weights: TerminalWeights {
                theta: 0.0,
                alpha: 0.0,
                theta_dot: 0.0,
                alpha_dot: 0.0,
            },
            ..self.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(t: &str) -> Result<Problem, ProblemError> {
        Problem::from_toml_str(t, Path::new("fh.toml"))
    }

    #[test]
    fn empty_file_is_the_report_problem_and_round_trips() {
        let p = parse("").unwrap();
        assert_eq!(p, Problem::default());
        assert_eq!(p.intervals, 250);
        assert!((p.dt() - 0.02).abs() < 1e-15);
        assert!((p.dt() / p.substeps as f64 - 2e-3).abs() < 1e-15);
        assert_eq!(parse(&p.to_toml()).unwrap(), p);
    }

    #[test]
    fn errors_name_file_and_key() {
        let e = parse("horizon = -1.0").unwrap_err().to_string();
        assert!(e.contains("fh.toml") && e.contains("`horizon`"), "{e}");
        let e = parse("[weights]\nvoltage = -2.0").unwrap_err().to_string();
        assert!(e.contains("weights.voltage"), "{e}");
        let e = parse("horizn = 5.0").unwrap_err().to_string();
        assert!(e.contains("fh.toml") && e.contains("horizn"), "{e}");
        let e = parse("[min_time]\nt_lo = 2.0\nt_hi = 1.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("min_time.t_hi"), "{e}");
    }
}
