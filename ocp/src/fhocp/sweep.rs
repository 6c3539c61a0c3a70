//! Families of swing-up sequences (`qube fhocp --sweep KEY=LO:HI:N ...`): a grid over plant
//! parameters and problem keys, solved in parallel (rayon), each point warm-started from a
//! solved neighbour.
//!
//! Order: the grid's centre point is solved cold (the problem's initial guess with the horizon
//! continuation of [`super::solve`]); then the points at Manhattan distance 1, 2, ... from it,
//! each generation in parallel, each point from the solution of its *parent*, the neighbour one
//! step closer to the centre along the first axis on which they differ. So every point but the
//! centre starts from a solved plan of a problem one grid step away. A warm start that does not
//! end `Solved` is solved again cold, and the point says so ([`Point::cold_fallback`]).
//!
//! Warm start: the parent's nodes, inputs *and dynamics multipliers* ([`Point::lam`]) through
//! [`Sqp::solve_from`], the path the [`super::Replanner`] uses as well, in a workspace each
//! rayon worker keeps. Why the multipliers: the SQP's Hessian is the exact Lagrangian's, so
//! a primal-only start takes its first steps with the cost Hessian alone and needs about as
//! many iterations as a cold solve (`docs/benchmarks.md` has both). Each point depends only on
//! its problem and its parent, so the grid is the same on any number of threads.
//!
//! Keys ([`ALLOWED_PROBLEM_KEYS`] and every numeric field of [`qube_plant::Params`]):
//! `horizon` changes the number of intervals at the problem's control interval `dt`; the other
//! problem keys and every parameter are set as given. Each value of the grid is checked
//! against the documented ranges before any solve.

use super::{
    initial_guess, solve_keeping, FhocpError, Init, NativeWithFallback, Problem, Trajectory,
};
use crate::nlp::{Sqp, SqpSettings, SqpStatus, WarmStart};
use nalgebra::Vector4;
use qube_plant::limits::OutOfRange;
use qube_plant::Params;
use rayon::prelude::*;

/// The problem keys a sweep may vary.
pub const ALLOWED_PROBLEM_KEYS: [&str; 12] = [
    "horizon",
    "voltage_max",
    "theta_max_deg",
    "weights.theta",
    "weights.alpha",
    "weights.theta_dot",
    "weights.alpha_dot",
    "weights.voltage",
    "terminal_weights.theta",
    "terminal_weights.alpha",
    "terminal_weights.theta_dot",
    "terminal_weights.alpha_dot",
];

/// More points than this are refused (each is a full SQP solve of seconds at worst).
pub const MAX_POINTS: usize = 10_000;

/// A sweep specification that cannot be used; the message names the flag's text and key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SweepError {
    /// Not of the form `KEY=LO:HI:N`.
    #[error("--sweep `{spec}`: expected KEY=LO:HI:N (N >= 1 points from LO to HI)")]
    Syntax {
        /// The flag's text.
        spec: String,
    },
    /// A key that is neither a problem key nor a parameter.
    #[error("--sweep `{spec}`: unknown key `{key}` (allowed: {allowed})")]
    UnknownKey {
        /// The flag's text.
        spec: String,
        /// The key given.
        key: String,
        /// The allowed keys, comma-separated.
        allowed: String,
    },
    /// An end of the range outside the key's documented range.
    #[error("--sweep `{spec}`: {source}")]
    OutOfRange {
        /// The flag's text.
        spec: String,
        /// The key, value and allowed range.
        #[source]
        source: Box<OutOfRange>,
    },
    /// The same key in two flags.
    #[error("--sweep: key `{key}` given twice")]
    Duplicate {
        /// The key.
        key: String,
    },
    /// A grid of more than [`MAX_POINTS`] points.
    #[error("--sweep: {points} points, at most {MAX_POINTS}")]
    TooMany {
        /// The grid's size.
        points: usize,
    },
}

/// The plant-parameter keys (the numeric fields of [`Params`], `Jtot` included).
pub fn param_keys() -> Vec<String> {
    let p = Params {
        Jtot: Some(0.0),
        ..Params::default()
    };
    match serde_json::to_value(p) {
        Ok(serde_json::Value::Object(o)) => o
            .into_iter()
            .filter(|(_, v)| v.is_number())
            .map(|(k, _)| k)
            .collect(),
        _ => Vec::new(),
    }
}

/// One swept key and its values.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// The key (a problem key or a parameter).
    pub key: String,
    /// Its values, `LO` to `HI`, evenly spaced.
    pub values: Vec<f64>,
}

/// Set `key` to `value` in the problem or the parameters, and check the result against the
/// documented ranges (the error names the key, the value and the allowed range).
pub fn apply(
    key: &str,
    value: f64,
    problem: &mut Problem,
    params: &mut Params,
) -> Result<(), OutOfRange> {
    let (table, field) = key.split_once('.').unwrap_or(("", key));
    match (table, field) {
        ("", "horizon") => {
            let dt = problem.dt();
            problem.horizon = value;
            if value.is_finite() && value > 0.0 {
                problem.intervals = ((value / dt).round() as usize).max(1);
            }
        }
        ("", "voltage_max") => problem.voltage_max = value,
        ("", "theta_max_deg") => problem.theta_max_deg = value,
        ("weights", f) => {
            let w = &mut problem.weights;
            *match f {
                "theta" => &mut w.theta,
                "alpha" => &mut w.alpha,
                "theta_dot" => &mut w.theta_dot,
                "alpha_dot" => &mut w.alpha_dot,
                _ => &mut w.voltage,
            } = value;
        }
        ("terminal_weights", f) => {
            let w = &mut problem.terminal_weights;
            *match f {
                "theta" => &mut w.theta,
                "alpha" => &mut w.alpha,
                "theta_dot" => &mut w.theta_dot,
                _ => &mut w.alpha_dot,
            } = value;
        }
        _ => {
            let mut v = serde_json::to_value(*params).expect("Params always serialises");
            v[key] = serde_json::json!(value);
            // Non-finite values become null and are refused here.
            *params = serde_json::from_value(v).map_err(|_| {
                OutOfRange::new(
                    key,
                    qube_plant::limits::short(value),
                    "not a finite number",
                    "finite",
                )
            })?;
            return params.check();
        }
    }
    problem.check()
}

/// Parse `KEY=LO:HI:N` flags into axes, checking every key and both ends of every range on
/// the base problem and parameters.
pub fn parse_axes(
    specs: &[String],
    problem: &Problem,
    params: &Params,
) -> Result<Vec<Axis>, SweepError> {
    let pkeys = param_keys();
    let mut axes: Vec<Axis> = Vec::new();
    let mut points = 1usize;
    for spec in specs {
        let syntax = || SweepError::Syntax { spec: spec.clone() };
        let (key, range) = spec.split_once('=').ok_or_else(syntax)?;
        let key = key.trim();
        let parts: Vec<&str> = range.split(':').collect();
        let [lo, hi, n] = parts[..] else {
            return Err(syntax());
        };
        let lo: f64 = lo.trim().parse().map_err(|_| syntax())?;
        let hi: f64 = hi.trim().parse().map_err(|_| syntax())?;
        let n: usize = n.trim().parse().map_err(|_| syntax())?;
        if n == 0 || !lo.is_finite() || !hi.is_finite() {
            return Err(syntax());
        }
        if !ALLOWED_PROBLEM_KEYS.contains(&key) && !pkeys.iter().any(|k| k == key) {
            return Err(SweepError::UnknownKey {
                spec: spec.clone(),
                key: key.to_string(),
                allowed: format!("{}, {}", ALLOWED_PROBLEM_KEYS.join(", "), pkeys.join(", ")),
            });
        }
        if axes.iter().any(|a| a.key == key) {
            return Err(SweepError::Duplicate {
                key: key.to_string(),
            });
        }
        for v in [lo, hi] {
            apply(key, v, &mut problem.clone(), &mut params.clone()).map_err(|e| {
                SweepError::OutOfRange {
                    spec: spec.clone(),
                    source: Box::new(e),
                }
            })?;
        }
        points = points.saturating_mul(n);
        if points > MAX_POINTS {
            return Err(SweepError::TooMany { points });
        }
        let values = (0..n)
            .map(|i| {
                if n == 1 {
                    lo
                } else {
                    lo + (hi - lo) * i as f64 / (n - 1) as f64
                }
            })
            .collect();
        axes.push(Axis {
            key: key.to_string(),
            values,
        });
    }
    Ok(axes)
}

/// A solved grid point.
#[derive(Debug, Clone)]
pub struct Point {
    /// Index along each axis.
    pub index: Vec<usize>,
    /// The swept values, in the order of the axes.
    pub values: Vec<f64>,
    /// The point's problem.
    pub problem: Problem,
    /// The point's plant parameters.
    pub params: Params,
    /// The point (flat index into the result) whose solution started this one; `None` for
    /// the centre, solved cold.
    pub warm_from: Option<usize>,
    /// The warm start did not end `Solved` and the point was solved again cold.
    pub cold_fallback: bool,
    /// The solution.
    pub tr: Trajectory,
    /// The dynamics multipliers at the solution ([`Sqp::lam`], `N + 1`): with the nodes and
    /// inputs of [`Point::tr`], the warm start of the point's neighbours.
    pub lam: Vec<Vector4<f64>>,
}

/// The grid's flat index of a multi-index (last axis fastest).
fn flat(index: &[usize], dims: &[usize]) -> usize {
    index.iter().zip(dims).fold(0, |acc, (i, n)| acc * n + i)
}

fn unflat(mut k: usize, dims: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; dims.len()];
    for (i, n) in dims.iter().enumerate().rev() {
        idx[i] = k % n;
        k /= n;
    }
    idx
}

/// The SQP workspace a rayon worker reuses from point to point (a new one when a point's
/// horizon does not fit it).
type Workspace = Option<Sqp<NativeWithFallback>>;

/// Solve `p` from the solved neighbour `nb` through [`Sqp::solve_from`] (the warm-start path
/// the [`super::Replanner`] uses too): its nodes, inputs and multipliers when the two share
/// the control grid (every key but `horizon`), else its plan resampled onto `p`'s grid
/// ([`super::initial_guess`]) with zero multipliers (a costate does not carry over to
/// another horizon).
fn solve_warm(
    p: &Problem,
    pa: &Params,
    nb: &Point,
    settings: SqpSettings,
    ws: &mut Workspace,
) -> Result<(Trajectory, Vec<Vector4<f64>>), FhocpError> {
    let t0 = std::time::Instant::now();
    let ocp = p.ocp(pa);
    let fits = |s: &Sqp<NativeWithFallback>| {
        let (n, m) = s.capacity();
        p.intervals <= n && ocp.spec.substeps <= m
    };
    if !ws.as_ref().is_some_and(fits) {
        let qp = NativeWithFallback::new(p.intervals);
        *ws = Some(Sqp::new(ocp.clone(), settings, qp)?);
    }
    let sqp = ws.as_mut().expect("a workspace was just made");
    sqp.settings = settings;
    let (x, u) = initial_guess(p, &Init::Trajectory(Box::new(nb.tr.clone())))?;
    let same_grid = nb.lam.len() == x.len() && nb.tr.u.len() == u.len();
    let from = WarmStart {
        x: &x,
        u: &u,
        lam: same_grid.then_some(&nb.lam[..]),
    };
    // The search on the coarse integrator of the horizon continuation, the polish on the
    // problem's own from the coarse solution and its multipliers (as the Replanner does);
    // if either does not solve, the problem's own integrator from the neighbour.
    let coarse = super::coarsened(p, super::CONTINUATION_SUBSTEP_S);
    let mut its = 0;
    let mut polished = None;
    if coarse.substeps < p.substeps {
        let r = sqp.solve_from(coarse.ocp(pa), from, |_| {})?;
        its += r.iterations;
        if r.status == SqpStatus::Solved {
            let (xc, uc, lc) = (sqp.x().to_vec(), sqp.u().to_vec(), sqp.lam().to_vec());
            let polish = WarmStart {
                x: &xc,
                u: &uc,
                lam: Some(&lc),
            };
            let r = sqp.solve_from(ocp.clone(), polish, |_| {})?;
            its += r.iterations;
            polished = (r.status == SqpStatus::Solved).then_some(r);
        }
    }
    let res = match polished {
        Some(r) => r,
        None => {
            let r = sqp.solve_from(ocp, from, |_| {})?;
            its += r.iterations;
            r
        }
    };
    let tr = super::finish_solve(sqp, res, p, pa, its, t0, |_| {});
    Ok((tr, sqp.lam().to_vec()))
}

/// The solve of every point of `axes` around `problem` and `params`, in the order of the
/// grid (last axis fastest); `cold` is the centre's initial guess.
///
/// Each point depends only on its problem and its parent's solution (the workspace a worker
/// reuses carries nothing over, [`Sqp::solve_from`]), so the result is the same on any
/// number of threads.
pub fn solve_grid(
    problem: &Problem,
    params: &Params,
    axes: &[Axis],
    cold: &Init,
    settings: SqpSettings,
) -> Result<Vec<Point>, FhocpError> {
    let dims: Vec<usize> = axes.iter().map(|a| a.values.len()).collect();
    let total: usize = dims.iter().product();
    let centre: Vec<usize> = dims.iter().map(|n| (n - 1) / 2).collect();
    let setup = |k: usize| {
        let index = unflat(k, &dims);
        let (mut p, mut pa) = (problem.clone(), *params);
        let values: Vec<f64> = axes.iter().zip(&index).map(|(a, &i)| a.values[i]).collect();
        for (a, &v) in axes.iter().zip(&values) {
            apply(&a.key, v, &mut p, &mut pa).map_err(|e| FhocpError::Guess(e.to_string()))?;
        }
        Ok::<_, FhocpError>((index, values, p, pa))
    };
    let dist =
        |idx: &[usize]| -> usize { idx.iter().zip(&centre).map(|(a, b)| a.abs_diff(*b)).sum() };
    let parent = |idx: &[usize]| -> Option<usize> {
        let j = idx.iter().zip(&centre).position(|(a, b)| a != b)?;
        let mut q = idx.to_vec();
        q[j] = if q[j] > centre[j] { q[j] - 1 } else { q[j] + 1 };
        Some(flat(&q, &dims))
    };
    let solve_cold = |p: &Problem, pa: &Params| {
        let qp = NativeWithFallback::new(p.intervals);
        let (tr, sqp) = solve_keeping(p, pa, cold, settings, true, qp, |_| {})?;
        Ok::<_, FhocpError>((tr, sqp.lam().to_vec()))
    };
    let mut done: Vec<Option<Point>> = (0..total).map(|_| None).collect();
    let max_gen =
        dist(&vec![0; dims.len()]).max(dist(&dims.iter().map(|n| n - 1).collect::<Vec<_>>()));
    for gen in 0..=max_gen {
        let members: Vec<usize> = (0..total)
            .filter(|&k| dist(&unflat(k, &dims)) == gen)
            .collect();
        let solved: Vec<Result<Point, FhocpError>> = members
            .par_iter()
            .map_init(Workspace::default, |ws, &k| {
                let (index, values, p, pa) = setup(k)?;
                let from = parent(&index);
                let ((tr, lam), fallback) = match from.and_then(|j| done[j].as_ref()) {
                    None => (solve_cold(&p, &pa)?, false),
                    Some(nb) => {
                        let warm = solve_warm(&p, &pa, nb, settings, ws)?;
                        if warm.0.status == SqpStatus::Solved {
                            (warm, false)
                        } else {
                            (solve_cold(&p, &pa)?, true)
                        }
                    }
                };
                let mut tr = tr;
                tr.init = match from {
                    Some(j) if !fallback => format!("sweep:{j}"),
                    _ => cold.label(),
                };
                Ok(Point {
                    index,
                    values,
                    problem: p,
                    params: pa,
                    warm_from: if fallback { None } else { from },
                    cold_fallback: fallback,
                    tr,
                    lam,
                })
            })
            .collect();
        for (k, r) in members.into_iter().zip(solved) {
            done[k] = Some(r?);
        }
    }
    Ok(done
        .into_iter()
        .map(|p| p.expect("every generation is solved"))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn short() -> Problem {
        Problem {
            horizon: 1.0,
            intervals: 25,
            substeps: 4,
            ..Problem::default()
        }
    }

    #[test]
    fn keys_and_ranges_are_checked_with_one_line_errors() {
        let (p, pa) = (short(), Params::default());
        let e = parse_axes(&["mq=0:1:3".into()], &p, &pa)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("--sweep `mq=0:1:3`: unknown key `mq` (allowed: horizon,"),
            "{e}"
        );
        assert!(e.contains(" mp,") && e.contains("Km"), "{e}");
        let e = parse_axes(&["voltage_max=5:27:3".into()], &p, &pa)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "--sweep `voltage_max=5:27:3`: voltage_max = 27: above the QUBE-Servo 2 driver's 15 V (allowed (0, 15] V)"
        );
        let e = parse_axes(&["mp=-1:0.03:3".into()], &p, &pa)
            .unwrap_err()
            .to_string();
        assert!(e.contains("mp = -1"), "{e}");
        for bad in ["mp", "mp=1:2", "mp=1:2:0", "mp=a:2:3", "mp=1:2:3:4"] {
            let e = parse_axes(&[bad.into()], &p, &pa).unwrap_err().to_string();
            assert!(e.contains("expected KEY=LO:HI:N"), "{e}");
        }
        let e = parse_axes(&["mp=0.02:0.03:2".into(), "mp=0.02:0.03:2".into()], &p, &pa)
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice"), "{e}");
        let a = parse_axes(
            &["Km=0.0378:0.0462:3".into(), "horizon=1:2:2".into()],
            &p,
            &pa,
        )
        .unwrap();
        assert_eq!(a[0].values.len(), 3);
        assert!((a[0].values[1] - 0.042).abs() < 1e-15);
        let (mut q, mut qa) = (p.clone(), pa);
        apply("horizon", 2.0, &mut q, &mut qa).unwrap();
        assert_eq!(q.intervals, 50);
        assert!((q.dt() - p.dt()).abs() < 1e-15);
    }

    #[test]
    fn grid_points_warm_start_from_a_solved_neighbour_and_match_cold_solves() {
        let (p, pa) = (short(), Params::default());
        let axes = parse_axes(
            &["mp=0.0216:0.0264:3".into(), "Km=0.0378:0.0462:2".into()],
            &p,
            &pa,
        )
        .unwrap();
        let pts = solve_grid(&p, &pa, &axes, &Init::Ramp, SqpSettings::default()).unwrap();
        assert_eq!(pts.len(), 6);
        // The centre (1, 0) is the only cold start; every other point's parent is one grid
        // step closer to it.
        let cold: Vec<_> = pts.iter().filter(|q| q.warm_from.is_none()).collect();
        assert_eq!(cold.len(), 1);
        assert_eq!(cold[0].index, vec![1, 0]);
        for q in &pts {
            assert_eq!(q.tr.status, SqpStatus::Solved, "{:?}", q.index);
            assert!((q.params.mp - q.values[0]).abs() < 1e-15);
            assert!((q.params.Km - q.values[1]).abs() < 1e-15);
            if let Some(j) = q.warm_from {
                let d: usize = pts[j]
                    .index
                    .iter()
                    .zip(&q.index)
                    .map(|(a, b)| a.abs_diff(*b))
                    .sum();
                assert_eq!(d, 1);
            }
        }
        // A warm point reaches the optimum a cold solve of the same problem reaches.
        let q = &pts[5];
        let c = super::super::solve_with(
            &q.problem,
            &q.params,
            &Init::Ramp,
            SqpSettings::default(),
            true,
            NativeWithFallback::new(q.problem.intervals),
            |_| {},
        )
        .unwrap();
        assert!(
            (c.cost - q.tr.cost).abs() <= 1e-6 * c.cost,
            "{} vs {}",
            c.cost,
            q.tr.cost
        );
        assert!(
            q.tr.iterations < c.iterations,
            "{} vs {}",
            q.tr.iterations,
            c.iterations
        );
        // The point is its parent's warm start (nodes, inputs, multipliers) solved again in
        // a new workspace, bit for bit: the workspace a worker reuses carries nothing over.
        let nb = &pts[q.warm_from.unwrap()];
        let (tr, lam) =
            solve_warm(&q.problem, &q.params, nb, SqpSettings::default(), &mut None).unwrap();
        assert_eq!(tr.status, SqpStatus::Solved);
        assert_eq!(
            (tr.cost.to_bits(), tr.iterations, &tr.u),
            (q.tr.cost.to_bits(), q.tr.iterations, &q.tr.u)
        );
        assert_eq!(lam, q.lam);
    }

    #[test]
    fn a_horizon_axis_warm_starts_across_grids() {
        // Neighbours on other control grids: the plan resampled, no multipliers; a longer
        // horizon than the worker's workspace gets a new one.
        let (p, pa) = (short(), Params::default());
        let axes = parse_axes(&["horizon=0.8:1.2:3".into()], &p, &pa).unwrap();
        let pts = solve_grid(&p, &pa, &axes, &Init::Ramp, SqpSettings::default()).unwrap();
        let n: Vec<usize> = pts.iter().map(|q| q.tr.u.len()).collect();
        assert_eq!(n, vec![20, 25, 30]);
        for q in &pts {
            assert_eq!(q.tr.status, SqpStatus::Solved, "{:?}", q.index);
            assert_eq!(q.lam.len(), q.tr.x.len());
            assert!(!q.cold_fallback, "{:?}", q.index);
        }
        assert_eq!((pts[0].warm_from, pts[2].warm_from), (Some(1), Some(1)));
    }

    #[test]
    fn the_grid_is_the_same_on_one_and_on_three_threads() {
        let (p, pa) = (short(), Params::default());
        let axes = parse_axes(
            &["mp=0.0216:0.0264:3".into(), "Km=0.0378:0.0462:3".into()],
            &p,
            &pa,
        )
        .unwrap();
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| solve_grid(&p, &pa, &axes, &Init::Ramp, SqpSettings::default()))
                .unwrap()
        };
        let (one, three) = (on(1), on(3));
        assert_eq!(one.len(), 9);
        for (a, b) in one.iter().zip(&three) {
            assert_eq!(a.tr.status, SqpStatus::Solved, "{:?}", a.index);
            assert_eq!(a.tr.cost.to_bits(), b.tr.cost.to_bits(), "{:?}", a.index);
            assert_eq!((&a.tr.x, &a.tr.u), (&b.tr.x, &b.tr.u), "{:?}", a.index);
            assert_eq!(a.lam, b.lam, "{:?}", a.index);
            assert_eq!(
                (a.tr.iterations, a.warm_from, a.cold_fallback),
                (b.tr.iterations, b.warm_from, b.cold_fallback)
            );
        }
    }
}
