//! A small library of swing-up plans, queried by nearest node, for warm re-plans from states
//! no current plan fits (a fall, a push, a start from a swinging state).
//!
//! The library holds solved plans (nodes and inputs on one control grid). A query is answered
//! with the node of any plan, at any time along it, nearest to the query state, together with
//! the frame that maps that plan onto the query: the pendulum's model is invariant under
//! `alpha -> alpha + 2 pi` and odd under the mirror `(x, V) -> (-x, -V)`, so each plan also
//! stands for its shifted and mirrored copies (with the upright target moved alike). The tail
//! of the plan from that node is the warm start ([`fill_guess`]).
//!
//! Why nodes along plans rather than the plans' initial states only: by the principle of
//! optimality the tail of an optimal swing-up from one of its states is (up to the horizon)
//! optimal from that state, so every node is a usable neighbour; a grid of a few initial
//! states yields thousands of them. The search is brute force over every node (a few
//! thousand distance evaluations, allocation-free) because the metric wraps in alpha and
//! includes the mirror, which a k-d tree does not express directly.

use super::trajectory::Trajectory;
use nalgebra::Vector4;
use qube_plant::State;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// Errors of the plan library (bad input; files).
#[derive(Debug, thiserror::Error)]
pub enum LibraryError {
    /// The library file could not be read or written.
    #[error("{file}: cannot read or write: {source}")]
    Io {
        /// The library file.
        file: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a plan library.
    #[error("{file}: not a plan library: {message}")]
    Parse {
        /// The library file.
        file: PathBuf,
        /// What is wrong with it (JSON error, or an inconsistent plan).
        message: String,
    },
    /// Inconsistent settings or plans (the message says which).
    #[error("plan library: {0}")]
    Invalid(String),
    /// The metric is invalid.
    #[error("plan library: {0}")]
    Metric(#[from] MetricError),
}

/// Errors in a [`Metric`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    /// A scale is not finite or not positive.
    #[error("metric scales must be finite and > 0")]
    Scale,
}

/// How a stored trajectory maps onto a query: mirrored (`(x, V) -> (-x, -V)`) first, then
/// alpha shifted by a multiple of `2 pi`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// The stored plan is mirrored: `(x, V) -> (-x, -V)`.
    pub mirrored: bool,
    /// Then alpha is shifted by this multiple of `2 pi` \[rad\].
    pub alpha_offset: f64,
}

impl Frame {
    /// The identity map.
    pub const IDENTITY: Frame = Frame {
        mirrored: false,
        alpha_offset: 0.0,
    };

    /// A stored state in the query's frame.
    #[inline]
    pub fn state(&self, x: &State) -> State {
        let mut y = if self.mirrored { -x } else { *x };
        y[1] += self.alpha_offset;
        y
    }

    /// A stored input in the query's frame.
    #[inline]
    pub fn input(&self, u: f64) -> f64 {
        if self.mirrored {
            -u
        } else {
            u
        }
    }
}

pub use qube_plant::angle::wrap_pi;

/// The upright `alpha = pi + 2 pi k` nearest to `alpha`.
#[inline]
pub fn nearest_upright(alpha: f64) -> f64 {
    PI + 2.0 * PI * ((alpha - PI) / (2.0 * PI)).round()
}

/// Scales of the nearest-node metric: `d^2 = sum_i ((x_i - y_i) / scale_i)^2`, the alpha
/// difference wrapped to `(-pi, pi]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Metric {
    /// [rad, rad, rad/s, rad/s]
    pub scale: [f64; 4],
}

impl Default for Metric {
    /// The pendulum's phase (alpha, alpha_dot) weighs more than the arm's state: the arm is
    /// driven directly and an arm offset is corrected within one interval or two, while a
    /// wrong pendulum phase or energy changes the whole swing.
    fn default() -> Self {
        Self {
            scale: [40f64.to_radians(), 15f64.to_radians(), 4.0, 2.0],
        }
    }
}

impl Metric {
    /// Every scale finite and positive.
    pub fn check(&self) -> Result<(), MetricError> {
        if self.scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(MetricError::Scale);
        }
        Ok(())
    }

    /// Squared distance of `x` from `node` seen through `frame`.
    #[inline]
    fn distance2(&self, x: &State, node: &State, frame: &Frame) -> f64 {
        let d = x - frame.state(node);
        let s = &self.scale;
        (d[0] / s[0]).powi(2)
            + (d[1] / s[1]).powi(2)
            + (d[2] / s[2]).powi(2)
            + (d[3] / s[3]).powi(2)
    }
}

/// One stored plan: nodes and inputs on the library's grid, the upright it goes to, its cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LibraryPlan {
    /// Shooting nodes `[theta, alpha, theta_dot, alpha_dot]` [rad, rad/s], `N + 1` of them.
    pub x: Vec<[f64; 4]>,
    /// Voltages \[V\] held over each of the `N` intervals.
    pub u: Vec<f64>,
    /// The upright state the plan ends at (alpha = pi plus a multiple of `2 pi`).
    pub target: [f64; 4],
    /// The plan's FHOCP cost (for choosing between equally near plans).
    pub cost: f64,
}

/// The answer to a query: which node of which plan, in which frame, how far.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Index of the plan in [`PlanLibrary::plans`].
    pub plan: usize,
    /// Index of the nearest node within that plan.
    pub node: usize,
    /// How the stored plan maps onto the query's state.
    pub frame: Frame,
    /// In units of [`Metric::scale`].
    pub distance: f64,
}

/// A set of plans on one control grid (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanLibrary {
    /// Control interval of every plan \[s\].
    pub dt: f64,
    /// Distance metric of [`PlanLibrary::nearest`] (weights on the state's components).
    pub metric: Metric,
    /// Use the mirrored copies (only valid for a target with `theta = 0`, zero rates).
    pub mirror: bool,
    /// The stored plans, all on the grid `dt`.
    pub plans: Vec<LibraryPlan>,
}

impl PlanLibrary {
    /// An empty library on the control grid `dt`.
    pub fn new(dt: f64, metric: Metric, mirror: bool) -> Self {
        Self {
            dt,
            metric,
            mirror,
            plans: Vec::new(),
        }
    }

    /// Add a solved trajectory (its nodes and inputs; its grid must be the library's).
    pub fn push(&mut self, tr: &Trajectory) -> Result<(), LibraryError> {
        tr.check()
            .map_err(|e| LibraryError::Invalid(e.to_string()))?;
        if (tr.dt - self.dt).abs() > 1e-9 * self.dt {
            return Err(LibraryError::Invalid(format!(
                "plan interval {} s differs from the library's {} s",
                tr.dt, self.dt
            )));
        }
        self.plans.push(LibraryPlan {
            x: tr.x.clone(),
            u: tr.u.clone(),
            target: tr.problem.target,
            cost: tr.cost,
        });
        Ok(())
    }

    /// Number of nodes over all plans.
    pub fn nodes(&self) -> usize {
        self.plans.iter().map(|p| p.x.len()).sum()
    }

    /// The node nearest to `x` over every plan, node, alpha shift and (if enabled) mirror;
    /// `None` for an empty library. With `target = Some(alpha_t)` only the frames that move
    /// the plan's upright onto `alpha_t` count (a swing-up to that upright); otherwise the
    /// alpha difference is wrapped (any upright). `skip` excludes plans.
    pub fn nearest(
        &self,
        x: &State,
        target: Option<f64>,
        skip: impl Fn(usize) -> bool,
    ) -> Option<Neighbour> {
        let mut best: Option<Neighbour> = None;
        let mut best_d2 = f64::INFINITY;
        let mirrors: &[bool] = if self.mirror {
            &[false, true]
        } else {
            &[false]
        };
        for (p, plan) in self.plans.iter().enumerate() {
            if skip(p) {
                continue;
            }
            for &m in mirrors {
                let sign = if m { -1.0 } else { 1.0 };
                let fixed = target.map(|t| t - sign * plan.target[1]);
                if fixed.is_some_and(|o| (wrap_pi(o)).abs() > 1e-9) {
                    continue;
                }
                for (j, node) in plan.x.iter().enumerate() {
                    let node = Vector4::from(*node);
                    let alpha_offset = fixed.unwrap_or_else(|| {
                        let y = sign * node[1];
                        x[1] - y - wrap_pi(x[1] - y)
                    });
                    let frame = Frame {
                        mirrored: m,
                        alpha_offset,
                    };
                    let d2 = self.metric.distance2(x, &node, &frame);
                    if d2 < best_d2 {
                        best_d2 = d2;
                        best = Some(Neighbour {
                            plan: p,
                            node: j,
                            frame,
                            distance: d2.sqrt(),
                        });
                    }
                }
            }
        }
        best
    }

    /// The state of a neighbour in the query's frame.
    pub fn state(&self, nb: &Neighbour) -> State {
        nb.frame
            .state(&Vector4::from(self.plans[nb.plan].x[nb.node]))
    }

    /// The target of a neighbour's plan in the query's frame.
    pub fn target(&self, nb: &Neighbour) -> State {
        nb.frame.state(&Vector4::from(self.plans[nb.plan].target))
    }

    /// Write the library as JSON (the file [`PlanLibrary::load`] reads).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), LibraryError> {
        let path = path.as_ref();
        let text = serde_json::to_string(self).expect("PlanLibrary always serialises");
        std::fs::write(path, text).map_err(|source| LibraryError::Io {
            file: path.to_path_buf(),
            source,
        })
    }

    /// Read and check a library file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, LibraryError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| LibraryError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let lib: PlanLibrary = serde_json::from_str(&text).map_err(|e| LibraryError::Parse {
            file: path.to_path_buf(),
            message: e.to_string(),
        })?;
        lib.check().map_err(|e| LibraryError::Parse {
            file: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Ok(lib)
    }

    /// Consistency of the sizes and values.
    pub fn check(&self) -> Result<(), LibraryError> {
        let bad = |s: String| Err(LibraryError::Invalid(s));
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return bad(format!("dt must be > 0, got {}", self.dt));
        }
        self.metric.check()?;
        for (i, p) in self.plans.iter().enumerate() {
            if p.u.is_empty() || p.x.len() != p.u.len() + 1 {
                return bad(format!(
                    "plan {i}: {} nodes and {} inputs",
                    p.x.len(),
                    p.u.len()
                ));
            }
            let finite = p.x.iter().flatten().chain(&p.u).chain(&p.target);
            if !finite.into_iter().all(|v| v.is_finite()) {
                return bad(format!("plan {i}: non-finite values"));
            }
        }
        Ok(())
    }
}

/// `count` states spread evenly over the box `|theta| <= theta_max`, any alpha in
/// `[-pi, pi)`, `|theta_dot|, |alpha_dot| <= rate_max` (the Halton sequence in bases 2, 3, 5,
/// 7, deterministic): initial states for [`super::Replanner::extend_library`], so that every
/// region of the box has plans through it. Why a low-discrepancy sequence rather than random
/// states: for a few tens of anchors it leaves no large hole in four dimensions.
pub fn anchor_states(count: usize, theta_max: f64, rate_max: f64) -> Vec<State> {
    fn halton(mut i: usize, base: usize) -> f64 {
        let (mut f, mut r) = (1.0, 0.0);
        while i > 0 {
            f /= base as f64;
            r += f * (i % base) as f64;
            i /= base;
        }
        r
    }
    (1..=count)
        .map(|i| {
            let s = |b: usize| 2.0 * halton(i, b) - 1.0;
            Vector4::new(
                s(2) * theta_max,
                s(3) * PI,
                s(5) * rate_max,
                s(7) * rate_max,
            )
        })
        .collect()
}

/// Anything a warm start can be sampled from: a state and a held input at a time from its
/// start, for times within its horizon.
pub trait GuessSource {
    /// Length of the source \[s\]: times past it are held at the end.
    fn horizon(&self) -> f64;
    /// State `[theta, alpha, theta_dot, alpha_dot]` at time `t` \[s\] from the source's start.
    fn state_at(&self, t: f64) -> State;
    /// Input \[V\] applied at time `t` \[s\] from the source's start.
    fn input_at(&self, t: f64) -> f64;
}

impl GuessSource for Trajectory {
    fn horizon(&self) -> f64 {
        Trajectory::horizon(self)
    }
    fn state_at(&self, t: f64) -> State {
        Vector4::from(Trajectory::state_at(self, t))
    }
    fn input_at(&self, t: f64) -> f64 {
        self.voltage_at(t)
    }
}

/// A library plan with its grid.
pub struct PlanView<'a> {
    /// The plan.
    pub plan: &'a LibraryPlan,
    /// Its control interval \[s\] (the library's `dt`).
    pub dt: f64,
}

impl GuessSource for PlanView<'_> {
    fn horizon(&self) -> f64 {
        self.plan.u.len() as f64 * self.dt
    }
    fn state_at(&self, t: f64) -> State {
        let x = &self.plan.x;
        let s = (t / self.dt).max(0.0);
        let i = (s.floor() as usize).min(x.len() - 1);
        if i + 1 >= x.len() {
            return Vector4::from(x[x.len() - 1]);
        }
        let w = s - i as f64;
        Vector4::from(x[i]) * (1.0 - w) + Vector4::from(x[i + 1]) * w
    }
    fn input_at(&self, t: f64) -> f64 {
        let k = ((t / self.dt).max(0.0) as usize).min(self.plan.u.len() - 1);
        self.plan.u[k]
    }
}

/// Fill a warm start on the grid `dt` (`x.len() = u.len() + 1` nodes) from `src` shifted by
/// `elapsed` and seen through `frame`: node `k` is the source at `elapsed + k dt`, input `k`
/// the source's input at the interval's midpoint; past the source's end, `target` held with
/// zero voltage (the target is an equilibrium). Allocation-free.
pub fn fill_guess(
    src: &dyn GuessSource,
    elapsed: f64,
    frame: Frame,
    target: &State,
    dt: f64,
    x: &mut [State],
    u: &mut [f64],
) {
    let end = src.horizon();
    for (k, xk) in x.iter_mut().enumerate() {
        let t = elapsed + k as f64 * dt;
        *xk = if t <= end + 1e-9 * dt {
            frame.state(&src.state_at(t))
        } else {
            *target
        };
    }
    for (k, uk) in u.iter_mut().enumerate() {
        let t = elapsed + (k as f64 + 0.5) * dt;
        *uk = if t < end {
            frame.input(src.input_at(t))
        } else {
            0.0
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(x: Vec<[f64; 4]>) -> LibraryPlan {
        let n = x.len() - 1;
        LibraryPlan {
            x,
            u: (0..n).map(|k| k as f64).collect(),
            target: [0.0, PI, 0.0, 0.0],
            cost: 1.0,
        }
    }

    #[test]
    fn a_bad_metric_is_a_typed_error_with_the_same_text() {
        let m = Metric {
            scale: [1.0, 0.0, 1.0, 1.0],
        };
        assert_eq!(m.check(), Err(MetricError::Scale));
        let lib = PlanLibrary::new(0.02, m, false);
        let e = lib.check().unwrap_err();
        assert!(matches!(e, LibraryError::Metric(MetricError::Scale)));
        assert_eq!(
            e.to_string(),
            "plan library: metric scales must be finite and > 0"
        );
        assert!(Metric::default().check().is_ok());
    }

    #[test]
    fn wrap_and_nearest_upright() {
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(0.3 - 4.0 * PI) - 0.3).abs() < 1e-12);
        assert!((nearest_upright(0.1) - PI).abs() < 1e-12);
        assert!((nearest_upright(-0.1) + PI).abs() < 1e-12);
        assert!((nearest_upright(7.0) - 3.0 * PI).abs() < 1e-12);
    }

    #[test]
    fn nearest_finds_shifted_and_mirrored_nodes() {
        let mut lib = PlanLibrary::new(0.02, Metric::default(), true);
        lib.plans.push(plan(vec![
            [0.0, 0.0, 0.0, 0.0],
            [0.1, 1.0, 0.5, 3.0],
            [0.0, PI, 0.0, 0.0],
        ]));
        // Node 1 shifted by 2 pi.
        let q = Vector4::new(0.1, 1.0 + 2.0 * PI, 0.5, 3.0);
        let nb = lib.nearest(&q, None, |_| false).unwrap();
        assert_eq!((nb.plan, nb.node, nb.frame.mirrored), (0, 1, false));
        assert!((nb.frame.alpha_offset - 2.0 * PI).abs() < 1e-12);
        assert!(nb.distance < 1e-12);
        assert!((lib.state(&nb) - q).amax() < 1e-12);
        assert!((lib.target(&nb)[1] - 3.0 * PI).abs() < 1e-12);
        // The mirror of node 1: target -pi.
        let m = Vector4::new(-0.1, -1.0, -0.5, -3.0);
        let nb = lib.nearest(&m, None, |_| false).unwrap();
        assert_eq!((nb.node, nb.frame.mirrored), (1, true));
        assert!((lib.state(&nb) - m).amax() < 1e-12);
        assert!((lib.target(&nb)[1] + PI).abs() < 1e-12);
        // Asked for the upright at +pi, the same query gets the hanging node 0 unmirrored
        // (every mirrored frame to +pi shifts by 2 pi, far from alpha = -1).
        let nb = lib.nearest(&m, Some(PI), |_| false).unwrap();
        assert_eq!((nb.node, nb.frame.mirrored), (0, false));
        assert!((lib.target(&nb)[1] - PI).abs() < 1e-12);
        assert_eq!(nb.frame.alpha_offset, 0.0);
        let d = (m - lib.state(&nb)).component_div(&Vector4::from(lib.metric.scale));
        assert!((d.norm() - nb.distance).abs() < 1e-12);
        // Without the mirror the nearest is another node, farther away.
        lib.mirror = false;
        assert!(lib.nearest(&m, None, |_| false).unwrap().distance > 0.5);
        assert!(lib.nearest(&m, None, |p| p == 0).is_none());
    }

    #[test]
    fn guess_is_the_tail_then_the_target_held() {
        let p = plan(vec![
            [0.0, 0.0, 0.0, 0.0],
            [0.2, 1.0, 0.0, 0.0],
            [0.0, PI, 0.0, 0.0],
        ]);
        let view = PlanView { plan: &p, dt: 0.02 };
        let target = Vector4::new(0.0, -PI, 0.0, 0.0);
        let frame = Frame {
            mirrored: true,
            alpha_offset: 0.0,
        };
        let mut x = vec![State::zeros(); 4];
        let mut u = vec![0.0; 3];
        fill_guess(&view, 0.01, frame, &target, 0.02, &mut x, &mut u);
        assert!((x[0] - Vector4::new(-0.1, -0.5, 0.0, 0.0)).amax() < 1e-12);
        assert!((x[1] - Vector4::new(-0.1, -0.5 * (1.0 + PI), 0.0, 0.0)).amax() < 1e-12);
        assert_eq!(x[2], target);
        assert_eq!(x[3], target);
        assert_eq!(u, vec![-1.0, 0.0, 0.0]);
    }
}
