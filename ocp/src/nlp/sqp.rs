//! Sequential quadratic programming for the multiple-shooting NLP.
//!
//! Each iteration linearises the interval maps at the current iterate (exact first- and
//! second-order sensitivities, [`super::shooting`]), builds the shared [`OcpQp`] in deviation
//! variables, solves it with any [`QpSolver`], and globalises with an l1 merit line search
//! `phi(w) = f(w) + nu ||c(w)||_1` (c = defects; the bounds are linear and kept by the QP),
//! penalty `nu >= 1.5 ||lam_QP||_inf`, Armijo backtracking. The multipliers move with the step:
//! `lam <- lam + t (lam_QP - lam)`.
//!
//! **Hessian.** [`HessianKind::Exact`]: the Lagrangian Hessian per stage,
//! `diag(cost'') + d^2(lam_{k+1}' Phi_k)/dz_k^2`, convexified block by block: a 5 x 5 block
//! whose smallest eigenvalue is below `min_eig` is rebuilt from its eigen-decomposition with
//! the eigenvalues clipped to `min_eig` (blocks that are already positive definite are left
//! exact, so the iteration converges quadratically where the stage blocks are convex and
//! stays a descent method everywhere). [`HessianKind::GaussNewton`] drops the multiplier
//! term; on the swing-up problem it converges only linearly (the multipliers are large).
//!
//! **Termination** on the KKT residuals at `(w, lam)` ([`KktResiduals`]): stationarity of the
//! Lagrangian, primal feasibility (defects and bounds), complementarity of the bound
//! multipliers. The bound multipliers are recovered from the stationarity residual: for a
//! bounded component with Lagrangian gradient `g`, `mu = -g` is attributed to the bound on the
//! side it pushes against (so stationarity holds exactly for it) and `mu * gap` is the
//! complementarity; unbounded components contribute `|g|` to stationarity. Stationarity is
//! scaled as in IPOPT, divided by `s_d = max(1, mean |lam| / 100)`.

use super::second_order::Matrix5;
use super::shooting::{eval_interval, simulate_interval, IntervalEval, IntervalSpec, IntervalWorkspace, QuadCost};
use crate::qp::{OcpQp, OcpSolution, QpSolver, QpStatus};
use nalgebra::{Matrix4, SymmetricEigen, Vector1, Vector4};
use qube_plant::{Model, State};
use std::time::{Duration, Instant};

/// The multiple-shooting NLP: nodes `x_0..x_N` on the control grid, one input per interval
/// held over its `substeps` RK4 steps of length `h`.
///
/// ```text
/// min  sum_{k<N} l(x_k, u_k) [or sum over every substep point]  +  l_N(x_N)
/// s.t. x_0 = x0,  x_{k+1} = Phi(x_k, u_k),  u_lo <= u_k <= u_hi,
///      x_lo <= x_k <= x_hi (k = 1..N),  xn_lo <= x_N <= xn_hi.
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct MsOcp {
    pub model: Model,
    pub n: usize,
    pub spec: IntervalSpec,
    pub x0: State,
    pub stage_cost: QuadCost,
    /// Terminal cost (its `wu` is unused).
    pub terminal_cost: QuadCost,
    pub u_lo: f64,
    pub u_hi: f64,
    pub x_lo: Vector4<f64>,
    pub x_hi: Vector4<f64>,
    /// Extra bounds on the terminal node (equal bounds = terminal equality constraint).
    pub xn_lo: Vector4<f64>,
    pub xn_hi: Vector4<f64>,
}

/// Errors in building an SQP problem or settings (not convergence failures).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SqpError {
    #[error("invalid problem: {0}")]
    Problem(String),
    #[error("invalid settings: {0}")]
    Settings(String),
    #[error("initial guess has {got} nodes/inputs, expected {expected}")]
    GuessSize { got: usize, expected: usize },
}

impl MsOcp {
    pub fn validate(&self) -> Result<(), SqpError> {
        let bad = |s: String| Err(SqpError::Problem(s));
        if self.n == 0 {
            return bad("horizon must have at least one interval".into());
        }
        if self.spec.substeps == 0 {
            return bad("at least one substep per interval".into());
        }
        if !(self.spec.h.is_finite() && self.spec.h > 0.0) {
            return bad(format!("substep length must be > 0, got {}", self.spec.h));
        }
        if !(self.u_lo <= self.u_hi) || self.u_lo.is_nan() {
            return bad(format!("input bounds [{}, {}] are empty", self.u_lo, self.u_hi));
        }
        for i in 0..4 {
            if !(self.x_lo[i] <= self.x_hi[i]) || !(self.xn_lo[i].max(self.x_lo[i]) <= self.xn_hi[i].min(self.x_hi[i])) {
                return bad(format!("state bounds on component {i} are empty"));
            }
        }
        if self.x0.iter().any(|v| !v.is_finite()) {
            return bad("x0 must be finite".into());
        }
        Ok(())
    }

    fn terminal_bounds(&self) -> (Vector4<f64>, Vector4<f64>) {
        (self.x_lo.sup(&self.xn_lo), self.x_hi.inf(&self.xn_hi))
    }

    /// Clip a guess into the bounds and set `x_0 = x0` (the QP keeps bounds that hold).
    pub fn project_guess(&self, x: &mut [State], u: &mut [f64]) {
        x[0] = self.x0;
        let (tl, th) = self.terminal_bounds();
        let n = self.n;
        for (k, xk) in x.iter_mut().enumerate().skip(1) {
            let (lo, hi) = if k == n { (tl, th) } else { (self.x_lo, self.x_hi) };
            *xk = xk.sup(&lo).inf(&hi);
        }
        for uk in u.iter_mut() {
            *uk = uk.clamp(self.u_lo, self.u_hi);
        }
    }

    /// Cost and l1 / max-norm defect of a trajectory (nodes may be inconsistent).
    pub fn cost_and_defects(&self, x: &[State], u: &[f64]) -> (f64, f64, f64) {
        let (mut f, mut c1, mut cinf) = (0.0, 0.0, 0.0f64);
        for k in 0..self.n {
            let (xe, ck) = simulate_interval(&self.model, &self.spec, &self.stage_cost, &x[k], u[k]);
            f += ck;
            let d = xe - x[k + 1];
            c1 += d.abs().sum();
            cinf = cinf.max(d.amax());
        }
        f += self.terminal_cost.value(&x[self.n], 0.0);
        (f, c1, cinf)
    }

    /// Forward simulation from `x0` with the inputs `u` (nodes consistent by construction).
    pub fn rollout(&self, u: &[f64]) -> Vec<State> {
        let mut x = Vec::with_capacity(self.n + 1);
        x.push(self.x0);
        for k in 0..self.n {
            let (xe, _) = simulate_interval(&self.model, &self.spec, &self.stage_cost, &x[k], u[k]);
            x.push(xe);
        }
        x
    }
}

/// Which Hessian the QP subproblems use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HessianKind {
    /// Exact Lagrangian Hessian, convexified block by block.
    #[default]
    Exact,
    /// Cost Hessian only.
    GaussNewton,
}

/// SQP settings (validated by [`Sqp::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SqpSettings {
    pub max_iter: usize,
    /// Tolerance on every KKT residual.
    pub kkt_tol: f64,
    pub hessian: HessianKind,
    /// Smallest eigenvalue a convexified stage block may keep.
    pub min_eig: f64,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
    /// Backtracking factor.
    pub backtrack: f64,
    /// Smallest step before the line search gives up.
    pub min_step: f64,
    pub time_limit: Option<Duration>,
}

impl Default for SqpSettings {
    fn default() -> Self {
        Self {
            max_iter: 200,
            kkt_tol: 1e-6,
            hessian: HessianKind::Exact,
            min_eig: 1e-4,
            armijo: 1e-4,
            backtrack: 0.5,
            min_step: 1e-10,
            time_limit: None,
        }
    }
}

impl SqpSettings {
    pub fn validate(&self) -> Result<(), SqpError> {
        let bad = |s: &str| Err(SqpError::Settings(s.into()));
        if self.max_iter == 0 {
            return bad("max_iter must be >= 1");
        }
        if !(self.kkt_tol > 0.0 && self.kkt_tol.is_finite()) {
            return bad("kkt_tol must be > 0");
        }
        if !(self.min_eig > 0.0 && self.min_eig.is_finite()) {
            return bad("min_eig must be > 0");
        }
        if !(self.armijo > 0.0 && self.armijo < 0.5) {
            return bad("armijo must be in (0, 0.5)");
        }
        if !(self.backtrack > 0.0 && self.backtrack < 1.0) {
            return bad("backtrack must be in (0, 1)");
        }
        if !(self.min_step > 0.0 && self.min_step < 1.0) {
            return bad("min_step must be in (0, 1)");
        }
        Ok(())
    }
}

/// How an SQP solve ended. Non-convergence is a status, not an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum SqpStatus {
    /// All KKT residuals below tolerance.
    Solved,
    MaxIterations,
    TimeLimit,
    /// No step satisfied the Armijo condition.
    LineSearchFailed,
    /// The QP subproblem was infeasible (the linearised constraints cannot be met).
    QpInfeasible,
    /// The QP solver failed otherwise (max iterations, numerical trouble).
    QpFailed,
    /// NaN or infinity in the iterate.
    NumericalError,
}

/// KKT residuals (max-norms).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct KktResiduals {
    /// Scaled stationarity of the Lagrangian.
    pub stationarity: f64,
    /// Largest defect or bound violation.
    pub feasibility: f64,
    /// Largest bound multiplier times its gap.
    pub complementarity: f64,
}

impl KktResiduals {
    pub fn max(&self) -> f64 {
        self.stationarity.max(self.feasibility).max(self.complementarity)
    }
}

/// One line of the iteration log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterLog {
    pub iter: usize,
    pub cost: f64,
    /// Max-norm of the defects.
    pub infeasibility: f64,
    /// Accepted step length of the previous iteration (1 at iteration 0).
    pub step: f64,
    pub kkt: KktResiduals,
    pub qp_iterations: usize,
    pub penalty: f64,
}

/// Result of a solve (the solution itself is in [`Sqp::x`], [`Sqp::u`], [`Sqp::lam`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SqpResult {
    pub status: SqpStatus,
    pub iterations: usize,
    pub qp_iterations: usize,
    pub solve_time: Duration,
    pub cost: f64,
    pub kkt: KktResiduals,
}

/// The SQP solver with its workspace, sized once for the problem's horizon.
pub struct Sqp<S> {
    pub ocp: MsOcp,
    pub settings: SqpSettings,
    pub qp_solver: S,
    qp: OcpQp<4, 1>,
    qp_sol: OcpSolution<4, 1>,
    evals: Vec<IntervalEval>,
    ws: IntervalWorkspace,
    /// Current iterate: nodes, inputs, dynamics multipliers (QP convention, `lam[k+1]` for
    /// interval k).
    x: Vec<State>,
    u: Vec<f64>,
    lam: Vec<Vector4<f64>>,
    xt: Vec<State>,
    ut: Vec<f64>,
}

impl<S: QpSolver<4, 1>> Sqp<S> {
    pub fn new(ocp: MsOcp, settings: SqpSettings, qp_solver: S) -> Result<Self, SqpError> {
        ocp.validate()?;
        settings.validate()?;
        let n = ocp.n;
        let zero = IntervalEval {
            x_end: State::zeros(),
            a: Matrix4::zeros(),
            b: Vector4::zeros(),
            cost: 0.0,
            grad: Default::default(),
            hess: Matrix5::zeros(),
        };
        let mut s = Self {
            ws: IntervalWorkspace::new(ocp.spec.substeps),
            qp: OcpQp::new(n),
            qp_sol: OcpSolution::new(n),
            evals: vec![zero; n],
            x: vec![ocp.x0; n + 1],
            u: vec![0.0; n],
            lam: vec![Vector4::zeros(); n + 1],
            xt: vec![ocp.x0; n + 1],
            ut: vec![0.0; n],
            ocp,
            settings,
            qp_solver,
        };
        s.ocp.project_guess(&mut s.x, &mut s.u);
        Ok(s)
    }

    pub fn x(&self) -> &[State] {
        &self.x
    }
    pub fn u(&self) -> &[f64] {
        &self.u
    }
    pub fn lam(&self) -> &[Vector4<f64>] {
        &self.lam
    }

    /// Set the initial guess (nodes `N + 1`, inputs `N`; multipliers reset to zero unless
    /// given). The guess is projected into the bounds and `x_0` set to `x0`.
    pub fn set_guess(&mut self, x: &[State], u: &[f64], lam: Option<&[Vector4<f64>]>) -> Result<(), SqpError> {
        let n = self.ocp.n;
        if x.len() != n + 1 {
            return Err(SqpError::GuessSize { got: x.len(), expected: n + 1 });
        }
        if u.len() != n {
            return Err(SqpError::GuessSize { got: u.len(), expected: n });
        }
        self.x.copy_from_slice(x);
        self.u.copy_from_slice(u);
        match lam {
            Some(l) if l.len() == n + 1 => self.lam.copy_from_slice(l),
            Some(l) => return Err(SqpError::GuessSize { got: l.len(), expected: n + 1 }),
            None => self.lam.iter_mut().for_each(|l| *l = Vector4::zeros()),
        }
        self.ocp.project_guess(&mut self.x, &mut self.u);
        Ok(())
    }

    /// Evaluate every interval at the current iterate; returns (cost, ||c||_1, ||c||_inf).
    fn evaluate(&mut self) -> (f64, f64, f64) {
        let exact = self.settings.hessian == HessianKind::Exact;
        let ocp = &self.ocp;
        let (mut f, mut c1, mut cinf) = (0.0, 0.0, 0.0f64);
        for k in 0..ocp.n {
            let lam = if exact { Some(&self.lam[k + 1]) } else { None };
            let e = eval_interval(&ocp.model, &ocp.spec, &ocp.stage_cost, &self.x[k], self.u[k], lam, &mut self.ws);
            f += e.cost;
            let d = e.x_end - self.x[k + 1];
            c1 += d.abs().sum();
            cinf = cinf.max(d.amax());
            self.evals[k] = e;
        }
        f += ocp.terminal_cost.value(&self.x[ocp.n], 0.0);
        (f, c1, cinf)
    }

    /// KKT residuals at the current iterate (after [`Self::evaluate`]).
    fn kkt(&self, cinf: f64) -> KktResiduals {
        let ocp = &self.ocp;
        let n = ocp.n;
        let (tl, th) = ocp.terminal_bounds();
        let mut stat = 0.0f64;
        let mut comp = 0.0f64;
        let mut feas = cinf;
        let check = |g: f64, v: f64, lo: f64, hi: f64, stat: &mut f64, comp: &mut f64, feas: &mut f64| {
            *feas = feas.max(v - hi).max(lo - v);
            if g < 0.0 && hi.is_finite() {
                *comp = comp.max(-g * (hi - v).max(0.0));
            } else if g > 0.0 && lo.is_finite() {
                *comp = comp.max(g * (v - lo).max(0.0));
            } else {
                *stat = stat.max(g.abs());
            }
        };
        let lam_mean = self.lam.iter().map(|l| l.abs().sum()).sum::<f64>() / (4 * (n + 1)) as f64;
        for k in 0..n {
            let e = &self.evals[k];
            let gu = e.grad[4] + e.b.dot(&self.lam[k + 1]);
            check(gu, self.u[k], ocp.u_lo, ocp.u_hi, &mut stat, &mut comp, &mut feas);
            if k > 0 {
                let gx = e.grad.fixed_rows::<4>(0) + e.a.tr_mul(&self.lam[k + 1]) - self.lam[k];
                for i in 0..4 {
                    check(gx[i], self.x[k][i], ocp.x_lo[i], ocp.x_hi[i], &mut stat, &mut comp, &mut feas);
                }
            }
        }
        let gn = ocp.terminal_cost.grad_x(&self.x[n]) - self.lam[n];
        for i in 0..4 {
            check(gn[i], self.x[n][i], tl[i], th[i], &mut stat, &mut comp, &mut feas);
        }
        let sd = (lam_mean / 100.0).max(1.0);
        KktResiduals {
            stationarity: stat / sd,
            feasibility: feas,
            complementarity: comp / sd,
        }
    }

    /// Fill the QP in deviation variables from the evaluations.
    fn build_qp(&mut self) {
        let ocp = &self.ocp;
        let n = ocp.n;
        let min_eig = self.settings.min_eig;
        self.qp.x0 = ocp.x0 - self.x[0];
        for k in 0..n {
            let e = &self.evals[k];
            let h = convexify(&e.hess, min_eig);
            let st = &mut self.qp.stages[k];
            st.a = e.a;
            st.b = e.b;
            st.c = e.x_end - self.x[k + 1];
            st.q = h.fixed_view::<4, 4>(0, 0).into_owned();
            st.s = h.fixed_view::<1, 4>(4, 0).into_owned();
            st.r = Vector1::new(h[(4, 4)]);
            st.qv = e.grad.fixed_rows::<4>(0).into_owned();
            st.rv = Vector1::new(e.grad[4]);
            st.u_lo = Vector1::new(ocp.u_lo - self.u[k]);
            st.u_hi = Vector1::new(ocp.u_hi - self.u[k]);
            st.x_lo = ocp.x_lo - self.x[k];
            st.x_hi = ocp.x_hi - self.x[k];
        }
        let (tl, th) = ocp.terminal_bounds();
        let t = &mut self.qp.terminal;
        t.q = Matrix4::from_diagonal(&(ocp.terminal_cost.wx * 2.0));
        t.qv = ocp.terminal_cost.grad_x(&self.x[n]);
        t.x_lo = tl - self.x[n];
        t.x_hi = th - self.x[n];
    }

    /// Run the SQP from the current iterate. `log` receives one line per iteration.
    pub fn solve(&mut self, mut log: impl FnMut(&IterLog)) -> SqpResult {
        let start = Instant::now();
        let n = self.ocp.n;
        let mut penalty: f64 = 0.0;
        let mut step = 1.0;
        let mut qp_its = 0usize;
        let (mut f, mut c1, mut cinf) = self.evaluate();
        let mut it = 0usize;
        let finish = |status, it, qp_its, f, kkt| SqpResult {
            status,
            iterations: it,
            qp_iterations: qp_its,
            solve_time: start.elapsed(),
            cost: f,
            kkt,
        };
        loop {
            let kkt = self.kkt(cinf);
            log(&IterLog {
                iter: it,
                cost: f,
                infeasibility: cinf,
                step,
                kkt,
                qp_iterations: qp_its,
                penalty,
            });
            if !f.is_finite() || !kkt.max().is_finite() {
                return finish(SqpStatus::NumericalError, it, qp_its, f, kkt);
            }
            if kkt.max() <= self.settings.kkt_tol {
                return finish(SqpStatus::Solved, it, qp_its, f, kkt);
            }
            if it >= self.settings.max_iter {
                return finish(SqpStatus::MaxIterations, it, qp_its, f, kkt);
            }
            if let Some(tl) = self.settings.time_limit {
                if start.elapsed() >= tl {
                    return finish(SqpStatus::TimeLimit, it, qp_its, f, kkt);
                }
            }
            self.build_qp();
            let info = self.qp_solver.solve(&self.qp, None, &mut self.qp_sol);
            qp_its += info.iterations;
            match info.status {
                QpStatus::Solved => {}
                QpStatus::Infeasible => return finish(SqpStatus::QpInfeasible, it, qp_its, f, kkt),
                _ => return finish(SqpStatus::QpFailed, it, qp_its, f, kkt),
            }
            let lam_max = self.qp_sol.lam.iter().map(|l| l.amax()).fold(0.0, f64::max);
            if penalty < 1.1 * lam_max {
                penalty = 1.5 * lam_max + 1e-3;
            }
            // Directional derivative of the merit along the step.
            let mut df = 0.0;
            for k in 0..n {
                let e = &self.evals[k];
                df += e.grad.fixed_rows::<4>(0).dot(&self.qp_sol.x[k]) + e.grad[4] * self.qp_sol.u[k][0];
            }
            df += self.ocp.terminal_cost.grad_x(&self.x[n]).dot(&self.qp_sol.x[n]);
            let dphi = df - penalty * c1;
            let phi0 = f + penalty * c1;
            let mut t = 1.0;
            let accepted = loop {
                for k in 0..=n {
                    self.xt[k] = self.x[k] + self.qp_sol.x[k] * t;
                }
                for k in 0..n {
                    self.ut[k] = self.u[k] + self.qp_sol.u[k][0] * t;
                }
                self.ocp.project_guess(&mut self.xt, &mut self.ut);
                let (ft, ct1, _) = self.ocp.cost_and_defects(&self.xt, &self.ut);
                let phit = ft + penalty * ct1;
                if phit.is_finite() && phit <= phi0 + self.settings.armijo * t * dphi.min(0.0) {
                    break true;
                }
                // Accept tiny steps near convergence where rounding dominates the merit.
                if (phit - phi0).abs() <= 1e-12 * phi0.abs().max(1.0) && dphi.abs() <= 1e-9 * phi0.abs().max(1.0) {
                    break true;
                }
                t *= self.settings.backtrack;
                if t < self.settings.min_step {
                    break false;
                }
            };
            if !accepted {
                return finish(SqpStatus::LineSearchFailed, it, qp_its, f, kkt);
            }
            std::mem::swap(&mut self.x, &mut self.xt);
            std::mem::swap(&mut self.u, &mut self.ut);
            for k in 0..=n {
                let l = self.lam[k];
                self.lam[k] = l + (self.qp_sol.lam[k] - l) * t;
            }
            step = t;
            it += 1;
            (f, c1, cinf) = self.evaluate();
        }
    }
}

/// Make a symmetric 5 x 5 block positive definite with smallest eigenvalue `min_eig`,
/// leaving it untouched when it already is.
pub fn convexify(h: &Matrix5, min_eig: f64) -> Matrix5 {
    let hs = (h + h.transpose()) * 0.5;
    let shifted = hs - Matrix5::identity() * min_eig;
    if shifted.cholesky().is_some() {
        return hs;
    }
    let eig = SymmetricEigen::new(hs);
    let d = eig.eigenvalues.map(|l| l.max(min_eig));
    eig.eigenvectors * Matrix5::from_diagonal(&d) * eig.eigenvectors.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convexify_clips_only_indefinite_blocks() {
        let mut h = Matrix5::identity();
        assert_eq!(convexify(&h, 1e-4), h);
        h[(0, 0)] = -3.0;
        h[(0, 1)] = 0.5;
        h[(1, 0)] = 0.5;
        let c = convexify(&h, 1e-4);
        let e = SymmetricEigen::new(c).eigenvalues;
        assert!(e.min() >= 1e-4 - 1e-12);
        // The positive eigenpairs are kept.
        let e0 = SymmetricEigen::new(h).eigenvalues;
        let mut kept: Vec<f64> = e0.iter().copied().filter(|&l| l > 0.0).collect();
        let mut got: Vec<f64> = e.iter().copied().filter(|&l| l > 1e-3).collect();
        kept.sort_by(f64::total_cmp);
        got.sort_by(f64::total_cmp);
        for (a, b) in kept.iter().zip(&got) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}
