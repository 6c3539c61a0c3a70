//! Minimum time: the smallest horizon `T` in which `x_N = target` is reachable under the
//! bounds (the free-final-time problem), on `[min_time] intervals` intervals of `T / N`.
//!
//! [`min_time`] searches on `T` in two phases, every solve warm-started from the last
//! feasible one on the same grid (the nodes stay, the grid scales with `T`):
//!
//! 1. **Square-root law, from the feasible side.** Let `J(T)` be the optimum of the
//!    fixed-`T` minimum-energy problem (voltage weight `voltage_weight`). As `T` falls to
//!    `T*` the feasible set shrinks to the bang-bang solution and `J(T) = J* - c sqrt(T -
//!    T*)` (`c` nearly constant close to `T*` on the report's problem: `docs/benchmarks.md`,
//!    "Figures from the code comments"), so `g(T) = J'(T)^-2 = 4 (T - T*) / c^2` is linear in `T` and vanishes at
//!    `T*`: a secant step on `g` through the last two horizons estimates `T*` without
//!    solving an infeasible horizon. `J'(T)` is the envelope derivative
//!    `sum_k lam_{k+1}' dPhi_k/dT` ([`horizon_slope`]), so a horizon costs one SQP solve.
//!    Each next horizon is a quarter of the way from the estimate back to the last one; the
//!    phase ends within [`PHASE1_GAP`] of the estimate. Its solves use the terminal cost
//!    [`TERMINAL_WEIGHT`] `|x_N - target|^2` instead of the equality.
//! 2. **Bisection with a fast infeasibility oracle** between the estimate (minus the same
//!    gap) and the last feasible horizon, to `rel_tol`: each horizon is the
//!    terminal-constrained problem with hard state bounds on the native interior-point
//!    solver, at most [`PHASE2_MAX_ITER`] iterations. Below `T*` the first linearised
//!    subproblem is infeasible (the terminal state is out of the linearised reach), which
//!    ends the solve after one QP instead of hundreds of SQP iterations.
//!
//! The estimate's own error is a few 1e-4 relative (the discrete input grid makes `J'`
//! piecewise smooth), which is why phase 2 brackets it instead of trusting it. Every
//! reported `T` has a verified trajectory (terminal equality to the KKT tolerance, bounds on
//! the re-simulation): `min_time_s` is an upper bound on the grid's `T*`, within `rel_tol`
//! of a horizon found infeasible. The plain bisection ([`super::min_time_bisection`]) is kept
//! as the independent check.

use super::problem::{Problem, TerminalWeights};
use super::trajectory::Trajectory;
use super::{FhocpError, Init};
use crate::nlp::shooting::simulate_interval;
use crate::nlp::{IntervalSpec, MsOcp, Sqp, SqpSettings, SqpStatus};
use crate::qp::RiccatiIpm;
use nalgebra::Vector4;
use qube_plant::Params;
use std::time::Instant;

/// `J'(T)` at the current solution of `sqp` by the envelope theorem: the cost has no
/// explicit `T` (node costs), so `dJ/dT = sum_k lam_{k+1}' dPhi_k/dT`, each `dPhi_k/dT` a
/// central difference of the interval map in its RK4 step `h = T / (N M)`.
pub fn horizon_slope<S: crate::qp::QpSolver<4, 1>>(sqp: &Sqp<S>) -> f64 {
    let ocp: &MsOcp = &sqp.ocp;
    let spec = ocp.spec;
    let rel = 1e-6;
    let at = |h: f64| IntervalSpec { h, ..spec };
    let (sp, sm) = (at(spec.h * (1.0 + rel)), at(spec.h * (1.0 - rel)));
    let dh_dt = 1.0 / (ocp.n * spec.substeps) as f64;
    let (x, u, lam) = (sqp.x(), sqp.u(), sqp.lam());
    let mut slope = 0.0;
    for k in 0..ocp.n {
        let (xp, _) = simulate_interval(&ocp.model, &sp, &ocp.stage_cost, &x[k], u[k]);
        let (xm, _) = simulate_interval(&ocp.model, &sm, &ocp.stage_cost, &x[k], u[k]);
        let dphi = (xp - xm) / (2.0 * rel * spec.h);
        slope += lam[k + 1].dot(&dphi) * dh_dt;
    }
    slope
}

/// The fixed-horizon problem of the search at `t`: [`Problem::min_time_problem`] with the
/// terminal equality replaced by the terminal cost `w |x_N - target|^2`.
pub fn soft_problem(problem: &Problem, t: f64, w: f64) -> Problem {
    Problem {
        terminal_constraint: false,
        terminal_weights: TerminalWeights {
            theta: w,
            alpha: w,
            theta_dot: w,
            alpha_dot: w,
        },
        ..problem.min_time_problem(t)
    }
}

/// Terminal weight of phase 1's fixed-`T` problems.
pub const TERMINAL_WEIGHT: f64 = 1e4;
/// Largest terminal error (max-norm) a phase-1 solve may leave and count as feasible.
pub const FEASIBLE_TERMINAL_ERROR: f64 = 1e-3;
/// Fraction of the way from the current `T*` estimate back to the last horizon at which
/// phase 1 solves next.
pub const APPROACH: f64 = 0.25;
/// Phase 1 ends when the last feasible horizon is within `2 PHASE1_GAP` of the estimate and
/// the estimate moved by at most `PHASE1_GAP` (relative) since the previous one; phase 2
/// starts from `estimate (1 - PHASE1_GAP)`.
pub const PHASE1_GAP: f64 = 0.05;
/// Iteration cap of each phase-2 solve.
pub const PHASE2_MAX_ITER: usize = 30;

/// One horizon of the search, for the log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchStep {
    /// 1 or 2.
    pub phase: u8,
    /// Horizon `T` tried \[s\].
    pub t: f64,
    /// The SQP's status at this horizon.
    pub status: SqpStatus,
    /// SQP iterations of this solve.
    pub iterations: usize,
    /// `x_N = target` was reached under the bounds (the bisection's test).
    pub feasible: bool,
    /// `J'(t)` (phase 1).
    pub slope: f64,
    /// Terminal error (max-norm).
    pub terminal_error: f64,
    /// The `T*` estimate after this step (phase 1).
    pub t_star: Option<f64>,
}

/// Minimum time by the two-phase search (module docs). `log` sees every horizon of phase
/// 2 with its trajectory.
pub fn min_time(
    problem: &Problem,
    params: &Params,
    settings: SqpSettings,
    mut log: impl FnMut(f64, &Trajectory),
) -> Result<Trajectory, FhocpError> {
    min_time_search(problem, params, settings, |_| {}, &mut log)
}

/// The last feasible solution of the search.
struct Best {
    t: f64,
    x: Vec<nalgebra::Vector4<f64>>,
    u: Vec<f64>,
}

/// [`min_time`] with every step of both phases reported to `step_log`.
pub fn min_time_search(
    problem: &Problem,
    params: &Params,
    settings: SqpSettings,
    mut step_log: impl FnMut(&SearchStep),
    mut log: impl FnMut(f64, &Trajectory),
) -> Result<Trajectory, FhocpError> {
    let t0 = Instant::now();
    let m = problem.min_time;
    let n = m.intervals;
    let target = Vector4::from(problem.target);
    let soft_settings = SqpSettings {
        max_iter: settings.max_iter.min(300),
        retry_infeasible_qp: true,
        stop_when_feasible: false,
        ..settings
    };
    // Phase 1: from the middle of the bracket (then t_hi) on the ramp, down the square-root
    // law.
    let start = soft_problem(problem, 0.5 * (m.t_lo + m.t_hi), TERMINAL_WEIGHT);
    let mut sqp = Sqp::new(start.ocp(params), soft_settings, RiccatiIpm::<4, 1>::new(n))?;
    let mut best: Option<Best> = None;
    let mut pts: Vec<(f64, f64)> = Vec::with_capacity(32);
    let mut t = start.horizon;
    let mut est: Option<f64> = None;
    let mut prev_est: Option<f64> = None;
    let mut tried_hi = false;
    for _ in 0..40 {
        let p = soft_problem(problem, t, TERMINAL_WEIGHT);
        match &best {
            Some(b) => sqp
                .set_problem(p.ocp(params))
                .and_then(|_| sqp.set_guess(&b.x, &b.u, None))?,
            None => {
                let (x, u) = super::initial_guess(&p, &Init::Ramp)?;
                sqp.set_problem(p.ocp(params))?;
                sqp.set_guess(&x, &u, None)?;
            }
        }
        let res = sqp.solve(|_| {});
        let err = (sqp.x()[n] - target).amax();
        let slope = horizon_slope(&sqp);
        let ok = res.status == SqpStatus::Solved && err <= FEASIBLE_TERMINAL_ERROR && slope < 0.0;
        if ok {
            pts.push((t, slope.powi(-2)));
            best = Some(Best {
                t,
                x: sqp.x().to_vec(),
                u: sqp.u().to_vec(),
            });
            prev_est = est;
            est = match pts.as_slice() {
                [.., (t1, g1), (t2, g2)] if g1 != g2 => Some((g2 * t1 - g1 * t2) / (g2 - g1)),
                _ => None,
            };
        }
        step_log(&SearchStep {
            phase: 1,
            t,
            status: res.status,
            iterations: res.iterations,
            feasible: ok,
            slope,
            terminal_error: err,
            t_star: est,
        });
        let Some(b) = &best else {
            if tried_hi {
                return Err(FhocpError::MinTime(format!(
                    "no feasible trajectory at the upper bracket t_hi = {} s (status {:?}); raise min_time.t_hi",
                    m.t_hi, res.status
                )));
            }
            tried_hi = true;
            t = m.t_hi;
            continue;
        };
        if !ok {
            t = 0.5 * (t + b.t);
            continue;
        }
        let settled = |e: f64| prev_est.is_some_and(|p| (p - e).abs() <= PHASE1_GAP * e);
        match est {
            Some(e) if e < b.t && b.t - e <= 2.0 * PHASE1_GAP * e && settled(e) => break,
            Some(e) if e.is_finite() && e < b.t => t = (e + APPROACH * (b.t - e)).max(m.t_lo),
            _ => t = (0.8 * b.t).max(m.t_lo),
        }
    }
    let mut best = best.expect("phase 1 returns early without a feasible horizon");
    // Phase 2: bisection on the terminal-constrained problem with hard state bounds.
    let hard_settings = SqpSettings {
        max_iter: PHASE2_MAX_ITER,
        soft_state_l1: 0.0,
        stop_when_feasible: true,
        ..soft_settings
    };
    let tol = settings.kkt_tol.max(1e-9);
    let th = problem.theta_max_deg.to_radians();
    let mut hard = Sqp::new(
        problem.min_time_problem(best.t).ocp(params),
        hard_settings,
        RiccatiIpm::<4, 1>::new(n),
    )?;
    let mut resim = super::Resim {
        dt: 0.0,
        t: vec![],
        u: vec![],
        x: vec![],
        max_abs_theta: 0.0,
        max_abs_voltage: 0.0,
    };
    // One horizon of phase 2: (result, feasible).
    let attempt = |hard: &mut Sqp<RiccatiIpm<4, 1>>,
                   t: f64,
                   best: &Best,
                   resim: &mut super::Resim|
     -> Result<(crate::nlp::SqpResult, bool), FhocpError> {
        hard.set_problem(problem.min_time_problem(t).ocp(params))?;
        hard.set_guess(&best.x, &best.u, None)?;
        let res = hard.solve(|_| {});
        super::resimulate_into(&hard.ocp, hard.u(), hard.ocp.spec.substeps, None, resim);
        let ok = matches!(res.status, SqpStatus::Solved | SqpStatus::Feasible)
            && res.kkt.feasibility <= tol
            && resim.max_abs_theta <= th + 1e-6;
        Ok((res, ok))
    };
    let mut result: Option<Trajectory> = None;
    let mut lo = est.map_or(m.t_lo, |e| (e * (1.0 - PHASE1_GAP)).max(m.t_lo));
    let mut hi = best.t;
    // First the upper end (it must hold with the equality), then the lower end (it must
    // not: otherwise the bracket moves down), then bisection.
    #[derive(Clone, Copy, PartialEq)]
    enum Stage {
        Hi,
        Lo,
        Bisect,
    }
    let mut stage = Stage::Hi;
    while stage != Stage::Bisect || hi - lo > m.rel_tol * hi {
        let t = match stage {
            Stage::Hi => hi,
            Stage::Lo => lo,
            Stage::Bisect => 0.5 * (lo + hi),
        };
        let (res, ok) = attempt(&mut hard, t, &best, &mut resim)?;
        let pc = problem.min_time_problem(t);
        let tr = super::trajectory_of(&hard, &res, resim.clone(), &pc, params);
        log(t, &tr);
        step_log(&SearchStep {
            phase: 2,
            t,
            status: res.status,
            iterations: res.iterations,
            feasible: ok,
            slope: f64::NAN,
            terminal_error: (hard.x()[n] - target).amax(),
            t_star: None,
        });
        match (stage, ok) {
            (Stage::Hi, false) => {
                // Widen upwards from the phase-1 solution.
                if hi >= m.t_hi {
                    return Err(FhocpError::MinTime(format!(
                        "the terminal-constrained problem does not solve at t_hi = {} s",
                        m.t_hi
                    )));
                }
                lo = hi;
                hi = (hi * (1.0 + 4.0 * PHASE1_GAP)).min(m.t_hi);
                continue;
            }
            (Stage::Lo, true) => {
                // The estimate was high: move the bracket down.
                let w = hi - lo;
                hi = lo;
                lo = (lo - 2.0 * w).max(m.t_lo);
                best = Best {
                    t,
                    x: hard.x().to_vec(),
                    u: hard.u().to_vec(),
                };
                result = Some(tr);
                if hi <= m.t_lo {
                    break;
                }
                continue;
            }
            (_, true) => {
                best = Best {
                    t,
                    x: hard.x().to_vec(),
                    u: hard.u().to_vec(),
                };
                hi = t;
                result = Some(tr);
            }
            (_, false) => lo = t,
        }
        stage = match stage {
            Stage::Hi => Stage::Lo,
            _ => Stage::Bisect,
        };
    }
    let mut tr = result.expect("the loop ends after a feasible upper end");
    tr.min_time_s = Some(hi);
    tr.init = "min-time".into();
    tr.solve_time_s = t0.elapsed().as_secs_f64();
    Ok(tr)
}
