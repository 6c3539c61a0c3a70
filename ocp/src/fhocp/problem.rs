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
use qube_plant::limits::{short, Limit, OutOfRange};
use qube_plant::{Model, Params};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Errors from loading or validating a problem file (the one settings-file error).
pub type ProblemError = qube_plant::files::SettingsError;

/// Running-cost weights on `(x - target)^2` and `V^2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Weights {
    /// Weight on `theta^2` [1/rad^2] (TOML `[weights] theta`, default 1).
    pub theta: f64,
    /// Weight on `(alpha - target)^2` [1/rad^2] (TOML `[weights] alpha`, default 1).
    pub alpha: f64,
    /// Weight on `theta_dot^2` [s^2/rad^2] (TOML `[weights] theta_dot`, default 0).
    pub theta_dot: f64,
    /// Weight on `alpha_dot^2` [s^2/rad^2] (TOML `[weights] alpha_dot`, default 0).
    pub alpha_dot: f64,
    /// Weight on `V^2` [1/V^2] (TOML `[weights] voltage`, default 10).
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
    /// Terminal weight on `theta^2` (TOML `[terminal_weights] theta`, default 10).
    pub theta: f64,
    /// Terminal weight on `(alpha - pi)^2` (TOML `[terminal_weights] alpha`, default 1e4).
    pub alpha: f64,
    /// Terminal weight on `theta_dot^2` (TOML `[terminal_weights] theta_dot`, default 0).
    pub theta_dot: f64,
    /// Terminal weight on `alpha_dot^2` (TOML `[terminal_weights] alpha_dot`, default 0).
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
    /// Control intervals of each fixed-`T` solve (TOML `[min_time] intervals`, default 50).
    pub intervals: usize,
    /// RK4 substeps per interval (TOML `[min_time] substeps`, default 4).
    pub substeps: usize,
    /// Bisection bracket \[s\]; `t_hi` must be feasible.
    pub t_lo: f64,
    /// Upper end of the bracket \[s\] (TOML `[min_time] t_hi`, default 1.0; `t_lo` default 0.2).
    pub t_hi: f64,
    /// Bracket width at which the bisection stops \[s\].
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
    /// Horizon `T` \[s\] (TOML `horizon`, default 5, the report's section 12).
    pub horizon: f64,
    /// Control intervals `N`; the voltage is held over each `T / N` (TOML `intervals`,
    /// default 250, i.e. 20 ms).
    pub intervals: usize,
    /// RK4 substeps per interval (TOML `substeps`, default 10, i.e. 2 ms: the loop's `Ts`).
    pub substeps: usize,
    /// Initial state `[theta, alpha, theta_dot, alpha_dot]` [rad, rad/s] (TOML `x0`, default
    /// hanging at rest, all zero).
    pub x0: [f64; 4],
    /// Target state (TOML `target`, default upright at rest `[0, pi, 0, 0]`).
    pub target: [f64; 4],
    /// Count the running cost at every substep instead of at the nodes only (TOML
    /// `cost_on_substeps`, default false).
    pub cost_on_substeps: bool,
    /// Input bound `|V| <= voltage_max` \[V\] (TOML `voltage_max`, default 10, the amplifier's).
    pub voltage_max: f64,
    /// Arm bound `|theta| <= theta_max_deg` \[deg\] on every node (TOML `theta_max_deg`, default
    /// 120, the report's).
    pub theta_max_deg: f64,
    /// Impose `x_N = target` as a constraint, not only through the terminal cost (TOML
    /// `terminal_constraint`, default false).
    pub terminal_constraint: bool,
    /// Running-cost weights (TOML table `[weights]`).
    pub weights: Weights,
    /// Terminal-cost weights (TOML table `[terminal_weights]`).
    pub terminal_weights: TerminalWeights,
    /// The minimum-time variant's settings (TOML table `[min_time]`).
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
        let p: Problem = toml::from_str(text)
            .map_err(|e| ProblemError::parse(file, qube_plant::params::toml_error_line(&e)))?;
        p.validate(file)?;
        Ok(p)
    }

    /// Read and validate a problem file (TOML; every key optional, defaults as above).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ProblemError> {
        let path = path.as_ref();
        let text = qube_plant::files::read_text(path, qube_plant::files::TOML_LIMIT)?;
        Self::from_toml_str(&text, path)
    }

    /// The problem as TOML (the file [`Problem::load`] reads back to the same value).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("Problem always serialises")
    }

    /// Check every value against its documented range ([`qube_plant::limits`]), before any
    /// allocation: voltages no higher than the driver applies, the arm bound within its
    /// travel, a grid whose NLP fits in memory and solves in minutes. The error names the
    /// file, the table, the key, the value in short form and the allowed range.
    pub fn validate(&self, file: &Path) -> Result<(), ProblemError> {
        self.check()
            .map_err(|source| ProblemError::invalid(file, source))
    }

    /// [`Problem::validate`] without a file: the first key out of its range.
    pub fn check(&self) -> Result<(), OutOfRange> {
        use qube_plant::limits::common::{THETA_DEG, VOLTAGE, WEIGHT};
        /// Horizons and times [s]: a swing-up takes seconds; a minute is generous.
        const HORIZON: Limit = Limit::above(0.0, 60.0).unit("s");
        /// Control intervals: the NLP holds a few dense blocks per interval, and the SQP's
        /// KKT systems grow with it; 5000 is 20 times the report's 250.
        const INTERVALS: Limit = Limit::closed(1.0, 5000.0).why("the NLP would not fit in memory");
        const SUBSTEPS: Limit = Limit::closed(1.0, 1000.0).why("unbounded work per interval");
        /// Integration steps of one NLP evaluation (intervals x substeps).
        const STEPS: f64 = 1e6;
        /// A state entry (angles in rad, rates in rad/s): the motor's no-load speed is about
        /// 570 rad/s.
        const STATE: Limit = Limit::closed(-1e3, 1e3);
        const TOL: Limit = Limit::above(0.0, 1.0);
        HORIZON.check("horizon", self.horizon)?;
        INTERVALS.check_int("intervals", self.intervals)?;
        SUBSTEPS.check_int("substeps", self.substeps)?;
        let steps = |key: &str, n: usize, k: usize| {
            if (n as f64) * (k as f64) > STEPS {
                Err(OutOfRange::new(
                    key,
                    k.to_string(),
                    format!("{n} intervals x {k} substeps is more than 1e6 steps per evaluation"),
                    "intervals x substeps <= 1e6",
                ))
            } else {
                Ok(())
            }
        };
        steps("substeps", self.intervals, self.substeps)?;
        STATE.check_each("x0", &self.x0)?;
        STATE.check_each("target", &self.target)?;
        VOLTAGE.check("voltage_max", self.voltage_max)?;
        THETA_DEG.check("theta_max_deg", self.theta_max_deg)?;
        if self.x0[0].abs() > self.theta_max_deg.to_radians() {
            return Err(OutOfRange::new(
                "x0[0]",
                short(self.x0[0]),
                "theta of x0 violates theta_max_deg",
                format!("|x0[0]| <= {} rad", short(self.theta_max_deg.to_radians())),
            ));
        }
        let w = &self.weights;
        let tw = |e: OutOfRange| e.in_table("weights");
        for (key, v) in [
            ("theta", w.theta),
            ("alpha", w.alpha),
            ("theta_dot", w.theta_dot),
            ("alpha_dot", w.alpha_dot),
            ("voltage", w.voltage),
        ] {
            WEIGHT.check(key, v).map_err(tw)?;
        }
        let t = &self.terminal_weights;
        let tt = |e: OutOfRange| e.in_table("terminal_weights");
        for (key, v) in [
            ("theta", t.theta),
            ("alpha", t.alpha),
            ("theta_dot", t.theta_dot),
            ("alpha_dot", t.alpha_dot),
        ] {
            WEIGHT.check(key, v).map_err(tt)?;
        }
        let m = &self.min_time;
        let tm = |e: OutOfRange| e.in_table("min_time");
        INTERVALS.check_int("intervals", m.intervals).map_err(tm)?;
        SUBSTEPS.check_int("substeps", m.substeps).map_err(tm)?;
        steps("substeps", m.intervals, m.substeps).map_err(tm)?;
        HORIZON.check("t_lo", m.t_lo).map_err(tm)?;
        HORIZON.check("t_hi", m.t_hi).map_err(tm)?;
        if m.t_hi <= m.t_lo {
            return Err(OutOfRange::new(
                "t_hi",
                short(m.t_hi),
                format!("must exceed t_lo = {}", short(m.t_lo)),
                "t_lo < t_hi <= 60 s",
            )
            .in_table("min_time"));
        }
        TOL.check("tol", m.tol).map_err(tm)?;
        TOL.check("rel_tol", m.rel_tol).map_err(tm)?;
        WEIGHT
            .check("voltage_weight", m.voltage_weight)
            .map_err(tm)?;
        Ok(())
    }

    /// Control interval length \[s\].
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
        assert_eq!(e, "fh.toml: horizon = -1: must be > 0 (allowed (0, 60] s)");
        let e = parse("[weights]\nvoltage = -2.0").unwrap_err().to_string();
        assert!(e.contains("[weights] voltage = -2: must be >= 0"), "{e}");
        let e = parse("horizn = 5.0").unwrap_err().to_string();
        assert!(e.contains("fh.toml") && e.contains("horizn"), "{e}");
        let e = parse("[min_time]\nt_lo = 2.0\nt_hi = 1.0")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[min_time] t_hi = 1: must exceed t_lo = 2"),
            "{e}"
        );
    }

    /// Issue 15: huge grids (which allocated until the process aborted), a voltage the
    /// driver cannot apply (a plan of 27 V) and an arm bound beyond its travel are refused
    /// before any work, one line each.
    #[test]
    fn out_of_range_problems_are_refused_before_any_work() {
        for (text, want) in [
            (
                "intervals = 100000000000",
                "fh.toml: intervals = 100000000000: the NLP would not fit in memory (allowed [1, 5000])",
            ),
            (
                "substeps = 9223372036854775807",
                "fh.toml: substeps = 9223372036854775807: unbounded work per interval (allowed [1, 1000])",
            ),
            (
                "intervals = 5000\nsubsteps = 1000",
                "fh.toml: substeps = 1000: 5000 intervals x 1000 substeps is more than 1e6 steps per evaluation (allowed intervals x substeps <= 1e6)",
            ),
            (
                "voltage_max = 27.0",
                "fh.toml: voltage_max = 27: above the QUBE-Servo 2 driver's 15 V (allowed (0, 15] V)",
            ),
            (
                "theta_max_deg = 1e300",
                "fh.toml: theta_max_deg = 1e300: beyond the arm's half-turn travel (allowed (0, 180] deg)",
            ),
            (
                "horizon = 1e300",
                "fh.toml: horizon = 1e300: too large (allowed (0, 60] s)",
            ),
            (
                "[min_time]\nintervals = 0",
                "fh.toml: [min_time] intervals = 0: too small (allowed [1, 5000])",
            ),
        ] {
            assert_eq!(parse(text).unwrap_err().to_string(), want);
        }
    }
}
