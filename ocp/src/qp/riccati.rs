//! The native OCP-QP solver: a primal-dual interior-point method (Mehrotra predictor-corrector)
//! whose Newton step is one Riccati recursion over the stages.
//!
//! # Formulation
//! Every inequality is a box on one component (`u_k`, or `x_k` for k >= 1) or a soft bound with
//! its slack `sigma >= 0` (`x + sigma >= lo`, `hi - x + sigma >= 0`, `sigma >= 0`). Each
//! inequality `g_j(w) >= 0` gets a slack `t_j > 0` and a multiplier `z_j > 0`; infinite bounds
//! get no row at all (no barrier term); the solver loops over the active rows only. The Newton system of the perturbed KKT
//! conditions
//! ```text
//! grad f + E'lam - G'z = 0,   g(w) - t = 0,   t z = sigma mu,   dynamics
//! ```
//! eliminates `dt, dz` (diagonal `D = z / t` added to the Hessian) and the soft-bound slacks
//! (a 2x2 elimination per soft component), which leaves an equality-constrained LQ problem in
//! `(dx, du)` with the same stage structure: one backward Riccati recursion (a Cholesky of the
//! `NU x NU` block per stage) and one forward pass give the step and the new costates, O(N)
//! per iteration. The factorisation is shared by Mehrotra's predictor and corrector, which
//! differ only in the right-hand side (a second, cheap vector recursion).
//!
//! The Newton matrix (only the matrix, not the residuals) is regularised by `reg` on the
//! diagonal, so positive *semidefinite* `Q_k`, `R_k` are fine: the iterates still converge to
//! the exact solution, the regularisation only damps the step. If a Cholesky of `R + B'PB`
//! still fails, the regularisation is raised and the factorisation repeated.
//!
//! # Termination
//! `Solved` when the stationarity residual and the primal residual (dynamics and `g - t`) are
//! below `tol` relative to the data's scale (`max(1, largest gradient / multiplier /
//! right-hand side)`) and the total complementarity gap `t'z` is below `tol` absolutely
//! (a relative gap would be loose on the pendulum QPs, whose multipliers reach 1e4 while their
//! inputs are sensitive to the gap; the average `t'z / m` let m ~ 250 rows end 1e-6 above the
//! optimum).
//!
//! # Corrector safeguard
//! Once the iterate is primal feasible (to `sqrt(tol)`), a Mehrotra corrected step that would
//! not reduce `mu` is replaced by a centring-only step (same sigma, no second-order term):
//! along a nearly flat input direction the second-order term overshoots from bound to bound
//! and the iterates cycle (see `solve`).
//!
//! # Infeasibility detection
//! On a primal infeasible QP the multipliers diverge while the point stays bounded. Whenever
//! the largest multiplier exceeds `infeas_z` the solver tests the normalised multipliers
//! `(lam, z) / ||(lam, z)||` as a Farkas certificate: with the equality constraints written
//! `M w + m = 0` and the inequalities `G w + g0 >= 0`, a pair with `z >= 0`,
//! `M'lam - G'z ~ 0` and `lam'm - z'g0 > 0` proves that no `w` is feasible
//! (for a feasible `w`, `lam'm = -lam'M w = -z'G w <= z'g0`). Only a verified certificate
//! yields `Infeasible`; divergence without one ends as `MaxIterations` / `NumericalError`.
//! Dual infeasibility (an unbounded QP, possible only with singular costs) is not detected.
//!
//! # Cold and warm start
//! Cold: `x_0 = x0`, everything else zero, slacks `t = max(g, 1)`, multipliers
//! `z = sqrt(max |grad f|)` clamped to [1, 1e3] (scaled to the problem: unit multipliers cost
//! twice the iterations on the pendulum QPs).
//! Warm: a warm start supplies `x, u, lam`. The bound multipliers are reconstructed from the
//! stationarity conditions at that point (`z_lo - z_hi = grad_u f + B'lam_{k+1}` etc.),
//! clipped to at least `warm_floor`, and the slacks are `t = max(g, warm_floor)`.
//!
//! # Cost per iteration
//! One factorisation (O(N) small fixed-size products) and two vector recursions. For `NU = 1`
//! the `R + B'PB` block is inverted by one division (a compile-time branch on `NU`) instead of
//! nalgebra's generic Cholesky; `1 / t` per row is computed once with the Newton matrix and
//! reused by predictor and corrector. The fixed workload in `tests/qp/profile.rs` (N = 50, the
//! benchmark QP) counts instructions with callgrind.
//!
//! # Allocation
//! All workspace is sized in [`RiccatiIpm::new`] for a horizon; `solve` does not allocate
//! when the QP has that horizon (checked by a counting-allocator test). A QP of another
//! horizon resizes the workspace once.

use super::kernel::{self, StageFactor, StageLq};
use super::{OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, SoftBounds, Stage};
use nalgebra::{SMatrix, SVector};
use std::time::{Duration, Instant};

/// Errors in [`RiccatiSettings`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RiccatiSettingsError {
    /// The tolerance is not finite or not in (0, 1).
    #[error("tolerance must be finite and in (0, 1), got {0}")]
    Tolerance(f64),
    /// `max_iter` is 0.
    #[error("max_iter must be at least 1")]
    MaxIter,
    /// The regularisation is not finite or not in [0, 1).
    #[error("regularisation must be finite and in [0, 1), got {0}")]
    Reg(f64),
    /// The step fraction is not in (0, 1).
    #[error("step fraction must be in (0, 1), got {0}")]
    StepFraction(f64),
    /// The warm-start floor is not finite and positive.
    #[error("warm-start floor must be finite and positive, got {0}")]
    WarmFloor(f64),
    /// The infeasibility threshold is not finite or not above 1.
    #[error("infeasibility threshold must be finite and > 1, got {0}")]
    InfeasZ(f64),
}

/// Settings of [`RiccatiIpm`]; build with [`RiccatiSettings::builder`] or use the default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiccatiSettings {
    /// Relative tolerance on stationarity, primal residual and complementarity.
    pub tol: f64,
    /// Interior-point iteration cap (default 100).
    pub max_iter: usize,
    /// Stop with `TimeLimit` when a solve exceeds this (checked once per iteration).
    pub time_limit: Option<Duration>,
    /// Diagonal regularisation of the Newton matrix.
    pub reg: f64,
    /// Fraction of the step to the boundary (keeps `t, z` strictly positive).
    pub step_fraction: f64,
    /// Smallest slack and multiplier of a warm start.
    pub warm_floor: f64,
    /// Multiplier size above which the Farkas test for infeasibility runs.
    pub infeas_z: f64,
}

impl Default for RiccatiSettings {
    fn default() -> Self {
        Self {
            tol: 1e-8,
            max_iter: 100,
            time_limit: None,
            reg: 1e-10,
            step_fraction: 0.995,
            warm_floor: 1e-1,
            infeas_z: 1e6,
        }
    }
}

impl RiccatiSettings {
    /// A builder starting from the defaults.
    pub fn builder() -> RiccatiSettingsBuilder {
        RiccatiSettingsBuilder(Self::default())
    }
    /// Check every setting's range.
    pub fn validate(&self) -> Result<(), RiccatiSettingsError> {
        if !(self.tol.is_finite() && self.tol > 0.0 && self.tol < 1.0) {
            return Err(RiccatiSettingsError::Tolerance(self.tol));
        }
        if self.max_iter == 0 {
            return Err(RiccatiSettingsError::MaxIter);
        }
        if !(self.reg.is_finite() && (0.0..1.0).contains(&self.reg)) {
            return Err(RiccatiSettingsError::Reg(self.reg));
        }
        if !(self.step_fraction > 0.0 && self.step_fraction < 1.0) {
            return Err(RiccatiSettingsError::StepFraction(self.step_fraction));
        }
        if !(self.warm_floor.is_finite() && self.warm_floor > 0.0) {
            return Err(RiccatiSettingsError::WarmFloor(self.warm_floor));
        }
        if !(self.infeas_z.is_finite() && self.infeas_z > 1.0) {
            return Err(RiccatiSettingsError::InfeasZ(self.infeas_z));
        }
        Ok(())
    }
}

/// Builder of [`RiccatiSettings`], validated by [`RiccatiSettingsBuilder::build`].
#[derive(Debug, Clone, Copy)]
pub struct RiccatiSettingsBuilder(RiccatiSettings);

impl RiccatiSettingsBuilder {
    /// Set [`RiccatiSettings::tol`].
    pub fn tol(mut self, v: f64) -> Self {
        self.0.tol = v;
        self
    }
    /// Set [`RiccatiSettings::max_iter`].
    pub fn max_iter(mut self, v: usize) -> Self {
        self.0.max_iter = v;
        self
    }
    /// Set [`RiccatiSettings::time_limit`].
    pub fn time_limit(mut self, v: Option<Duration>) -> Self {
        self.0.time_limit = v;
        self
    }
    /// Set [`RiccatiSettings::reg`].
    pub fn reg(mut self, v: f64) -> Self {
        self.0.reg = v;
        self
    }
    /// Set [`RiccatiSettings::step_fraction`].
    pub fn step_fraction(mut self, v: f64) -> Self {
        self.0.step_fraction = v;
        self
    }
    /// Set [`RiccatiSettings::warm_floor`].
    pub fn warm_floor(mut self, v: f64) -> Self {
        self.0.warm_floor = v;
        self
    }
    /// Set [`RiccatiSettings::infeas_z`].
    pub fn infeas_z(mut self, v: f64) -> Self {
        self.0.infeas_z = v;
        self
    }
    /// The settings, validated.
    pub fn build(self) -> Result<RiccatiSettings, RiccatiSettingsError> {
        self.0.validate()?;
        Ok(self.0)
    }
}

/// What an inequality row constrains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// Hard bound on `u[i]`: `g = sgn u_i + off`.
    U,
    /// Hard bound on `x[i]`: `g = sgn x_i + off`.
    X,
    /// Soft bound on `x[i]`: `g = sgn x_i + off + sigma_i`.
    Soft,
    /// Slack sign `g = sigma_i`.
    Sig,
}

/// One inequality row `g >= 0` with its slack `t` and multiplier `z`. Only finite bounds get a
/// row, so the loops below touch active constraints only.
#[derive(Debug, Clone, Copy)]
struct Row {
    kind: Kind,
    i: usize,
    sgn: f64,
    off: f64,
    t: f64,
    z: f64,
    dt: f64,
    dz: f64,
    /// `dt_aff * dz_aff`, the Mehrotra second-order term.
    cc: f64,
    /// Primal residual `g - t` at the current point (refreshed by the residual pass).
    rp: f64,
    /// `1 / t`, set with the Newton matrix: the predictor and the corrector then need no
    /// division per row (four divisions per row and iteration saved).
    tinv: f64,
}

impl Row {
    fn new(kind: Kind, i: usize, sgn: f64, off: f64) -> Self {
        Self {
            kind,
            i,
            sgn,
            off,
            t: 1.0,
            z: 1.0,
            dt: 0.0,
            dz: 0.0,
            cc: 0.0,
            rp: 0.0,
            tinv: 1.0,
        }
    }
    /// The complementarity right-hand side `r_c` of the predictor or the corrector.
    #[inline(always)]
    fn rc(&self, corr: bool, sigmu: f64) -> f64 {
        if corr {
            self.t * self.z + self.cc - sigmu
        } else {
            self.t * self.z
        }
    }
}

/// Per-stage workspace.
#[derive(Debug, Clone)]
struct Work<const NX: usize, const NU: usize> {
    x: SVector<f64, NX>,
    u: SVector<f64, NU>,
    lam: SVector<f64, NX>,
    dx: SVector<f64, NX>,
    du: SVector<f64, NU>,
    /// Costate of the Newton LQ problem (the new multiplier estimate).
    lam_n: SVector<f64, NX>,
    /// Dynamics defect `A x + B u + c - x_next` (stage k < N).
    defect: SVector<f64, NX>,
    /// Cost gradient at the current point (refreshed by the residual pass).
    gx: SVector<f64, NX>,
    gu: SVector<f64, NU>,
    /// Symmetric parts of this stage's `Q`, `R` (copied once per solve).
    qs: SMatrix<f64, NX, NX>,
    rs: SMatrix<f64, NU, NU>,
    /// This stage's rows in the shared row list.
    r0: usize,
    r1: usize,
    /// 1 where `x[i]` has a hard bound (warm start bookkeeping).
    hard_x: SVector<f64, NX>,
    soft_on: SVector<f64, NX>,
    l1: SVector<f64, NX>,
    l2: SVector<f64, NX>,
    sig: SVector<f64, NX>,
    dsig: SVector<f64, NX>,
    /// Condensation of the soft slacks: `H_{x sig}`, `H_{sig sig}`, and the slack gradient.
    hxs: SVector<f64, NX>,
    hss: SVector<f64, NX>,
    gs: SVector<f64, NX>,
    /// Barrier diagonal added to the x and u Hessians (after soft condensation).
    dx_diag: SVector<f64, NX>,
    du_diag: SVector<f64, NU>,
    /// Riccati: the stage's factor (`P`, gain `K`, `Ke = S + B'PA`, factor of
    /// `Re = R + B'PB + D_u`), the vector `p` and the feedforward `kff`.
    f: StageFactor<NX, NU>,
    p_vec: SVector<f64, NX>,
    kff: SVector<f64, NU>,
}

impl<const NX: usize, const NU: usize> Work<NX, NU> {
    fn new() -> Self {
        Self {
            x: SVector::zeros(),
            u: SVector::zeros(),
            lam: SVector::zeros(),
            dx: SVector::zeros(),
            du: SVector::zeros(),
            lam_n: SVector::zeros(),
            defect: SVector::zeros(),
            gx: SVector::zeros(),
            gu: SVector::zeros(),
            qs: SMatrix::zeros(),
            rs: SMatrix::zeros(),
            r0: 0,
            r1: 0,
            hard_x: SVector::zeros(),
            soft_on: SVector::zeros(),
            l1: SVector::zeros(),
            l2: SVector::zeros(),
            sig: SVector::zeros(),
            dsig: SVector::zeros(),
            hxs: SVector::zeros(),
            hss: SVector::repeat(1.0),
            gs: SVector::zeros(),
            dx_diag: SVector::zeros(),
            du_diag: SVector::zeros(),
            f: StageFactor::new(),
            p_vec: SVector::zeros(),
            kff: SVector::zeros(),
        }
    }

    /// Constraint value of `row` at the current point.
    #[inline(always)]
    fn g(&self, r: &Row) -> f64 {
        match r.kind {
            Kind::U => r.sgn * self.u[r.i] + r.off,
            Kind::X => r.sgn * self.x[r.i] + r.off,
            Kind::Soft => r.sgn * self.x[r.i] + r.off + self.sig[r.i],
            Kind::Sig => self.sig[r.i],
        }
    }

    /// `a . dw` of `row` for the current step.
    #[inline(always)]
    fn adw(&self, r: &Row) -> f64 {
        match r.kind {
            Kind::U => r.sgn * self.du[r.i],
            Kind::X => r.sgn * self.dx[r.i],
            Kind::Soft => r.sgn * self.dx[r.i] + self.dsig[r.i],
            Kind::Sig => self.dsig[r.i],
        }
    }

    /// Add `v * a_row` to the (x, u, sigma) vectors (called per row in every pass: inlined, the
    /// out-of-line call cost about 4% of a solve).
    #[inline(always)]
    fn scatter(
        r: &Row,
        v: f64,
        gx: &mut SVector<f64, NX>,
        gu: &mut SVector<f64, NU>,
        gsig: &mut SVector<f64, NX>,
    ) {
        match r.kind {
            Kind::U => gu[r.i] += r.sgn * v,
            Kind::X => gx[r.i] += r.sgn * v,
            Kind::Soft => {
                gx[r.i] += r.sgn * v;
                gsig[r.i] += v;
            }
            Kind::Sig => gsig[r.i] += v,
        }
    }

    /// Barrier diagonals and the soft-slack condensation of the Newton matrix.
    ///
    /// Eliminating `dsig` from a soft component with the barrier weights `d_lo`, `d_hi` of
    /// its two soft rows and `d_s` of `sig >= 0` adds to the x Hessian
    /// `d_lo + d_hi - (d_lo - d_hi)^2 / h` with `h = d_lo + d_hi + d_s + l2 + reg`.
    /// Written that way it is a difference of two numbers of size `d_lo` when a bound is
    /// violated (its soft row active, `d_lo -> inf`, while `d_s -> 0`): the exact value
    /// `~ d_s` drowns in rounding (`1e-16 d_lo`) and the Newton step goes wrong in the
    /// violated components, which stalled the IPM at mu ~ 1e-4 on MPC QPs with an L1-soft
    /// theta bound. The same quantity as a sum of positive terms,
    /// `(4 d_lo d_hi + (d_lo + d_hi)(d_s + l2 + reg)) / h`, has no cancellation.
    fn hessian_terms(&mut self, rows: &mut [Row], reg: f64) {
        let mut dxd = SVector::<f64, NX>::zeros();
        let mut dud = SVector::<f64, NU>::zeros();
        let mut hxs = SVector::<f64, NX>::zeros();
        let mut hss = SVector::<f64, NX>::zeros();
        let mut dlo = SVector::<f64, NX>::zeros();
        let mut dhi = SVector::<f64, NX>::zeros();
        let mut dsg = SVector::<f64, NX>::zeros();
        for r in rows[self.r0..self.r1].iter_mut() {
            r.tinv = 1.0 / r.t;
            let d = r.z * r.tinv;
            match r.kind {
                Kind::U => dud[r.i] += d,
                Kind::X => dxd[r.i] += d,
                Kind::Soft => {
                    if r.sgn > 0.0 {
                        dlo[r.i] += d;
                    } else {
                        dhi[r.i] += d;
                    }
                }
                Kind::Sig => dsg[r.i] += d,
            }
        }
        for i in 0..NX {
            if self.soft_on[i] != 0.0 {
                let rest = dsg[i] + self.l2[i] + reg;
                let h = dlo[i] + dhi[i] + rest;
                hss[i] = h;
                hxs[i] = dlo[i] - dhi[i];
                dxd[i] += (4.0 * dlo[i] * dhi[i] + (dlo[i] + dhi[i]) * rest) / h;
            } else {
                hss[i] = 1.0;
            }
        }
        self.hxs = hxs;
        self.hss = hss;
        self.dx_diag = dxd;
        self.du_diag = dud;
    }

    /// The barrier/corrector parts of the Newton gradient for x and u (after condensing sigma):
    /// each row contributes `c = -z + (r_c + z (g - t)) / t` times its `a`.
    fn grad_terms(
        &mut self,
        rows: &[Row],
        corr: bool,
        sigmu: f64,
    ) -> (SVector<f64, NX>, SVector<f64, NU>) {
        let (mut gx, mut gu, mut gsig) = (
            SVector::zeros(),
            SVector::zeros(),
            SVector::<f64, NX>::zeros(),
        );
        for r in &rows[self.r0..self.r1] {
            let c = -r.z + (r.rc(corr, sigmu) + r.z * r.rp) * r.tinv;
            Self::scatter(r, c, &mut gx, &mut gu, &mut gsig);
        }
        for i in 0..NX {
            if self.soft_on[i] != 0.0 {
                let gs = self.l1[i] + self.l2[i] * self.sig[i] + gsig[i];
                self.gs[i] = gs;
                gx[i] -= self.hxs[i] * gs / self.hss[i];
            } else {
                self.gs[i] = 0.0;
            }
        }
        (gx, gu)
    }

    /// Recover the slack step and the inequality steps once `dx`, `du` are known.
    fn ineq_steps(&mut self, rows: &mut [Row], corr: bool, sigmu: f64) {
        for i in 0..NX {
            self.dsig[i] = if self.soft_on[i] != 0.0 {
                -(self.gs[i] + self.hxs[i] * self.dx[i]) / self.hss[i]
            } else {
                0.0
            };
        }
        for r in rows[self.r0..self.r1].iter_mut() {
            let dt = self.adw(r) + r.rp;
            r.dt = dt;
            r.dz = -(r.rc(corr, sigmu) + r.z * dt) * r.tinv;
        }
    }

    fn advance(&mut self, a: f64) {
        self.x += self.dx * a;
        self.u += self.du * a;
        self.sig += self.dsig * a;
        self.lam += (self.lam_n - self.lam) * a;
    }
}

/// The native Riccati interior-point solver for horizon-`N` OCP-QPs with `NX` states and `NU`
/// inputs. See the module documentation for the method.
#[derive(Debug, Clone)]
pub struct RiccatiIpm<const NX: usize, const NU: usize> {
    settings: RiccatiSettings,
    w: Vec<Work<NX, NU>>,
    /// All inequality rows, stage after stage (capacity fixed for the horizon).
    rows: Vec<Row>,
}

/// What the residual pass measured.
#[derive(Debug, Clone, Copy)]
struct Resid {
    dual: f64,
    primal: f64,
    mu: f64,
    dual_scale: f64,
    primal_scale: f64,
    zmax: f64,
}

/// Most rows a stage can have: two per input, two hard and three soft rows per state.
const fn rows_per_stage(nx: usize, nu: usize) -> usize {
    2 * nu + 5 * nx
}

impl<const NX: usize, const NU: usize> RiccatiIpm<NX, NU> {
    /// A solver with default settings and workspace for horizon `n`.
    pub fn new(n: usize) -> Self {
        Self::alloc(n, RiccatiSettings::default())
    }

    /// A solver with the given (validated) settings and workspace for horizon `n`.
    pub fn with_settings(
        n: usize,
        settings: RiccatiSettings,
    ) -> Result<Self, RiccatiSettingsError> {
        settings.validate()?;
        Ok(Self::alloc(n, settings))
    }

    fn alloc(n: usize, settings: RiccatiSettings) -> Self {
        Self {
            settings,
            w: vec![Work::new(); n + 1],
            rows: Vec::with_capacity((n + 1) * rows_per_stage(NX, NU)),
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &RiccatiSettings {
        &self.settings
    }

    /// Change only the time limit, keeping the workspace (allocation-free, so a caller can
    /// hand the solver the rest of a tick's budget every tick).
    pub fn set_time_limit(&mut self, limit: Option<Duration>) {
        self.settings.time_limit = limit;
    }

    /// Horizon the workspace is sized for.
    pub fn horizon(&self) -> usize {
        self.w.len() - 1
    }

    /// Gradients of the cost at stage `k` (x part, u part).
    fn cost_grad(
        qp: &OcpQp<NX, NU>,
        w: &Work<NX, NU>,
        k: usize,
    ) -> (SVector<f64, NX>, SVector<f64, NU>) {
        if k < qp.horizon() {
            let st: &Stage<NX, NU> = &qp.stages[k];
            (
                w.qs * w.x + st.s.transpose() * w.u + st.qv,
                w.rs * w.u + st.s * w.x + st.rv,
            )
        } else {
            (w.qs * w.x + qp.terminal.qv, SVector::zeros())
        }
    }

    /// Stationarity, primal residuals, complementarity; defects are refreshed here.
    /// With `with_f = false` the cost gradient is left out (the Farkas test's `M'lam - G'z`).
    fn residuals(&mut self, qp: &OcpQp<NX, NU>, with_f: bool) -> Resid {
        let n = qp.horizon();
        let mut dual: f64 = 0.0;
        let mut primal: f64 = (self.w[0].x - qp.x0).amax();
        let mut ds: f64 = 1.0;
        let mut ps: f64 = qp.x0.amax().max(1.0);
        let mut tz = 0.0;
        let mut zmax: f64 = 0.0;
        for k in 0..=n {
            let (gx, gu) = if with_f {
                Self::cost_grad(qp, &self.w[k], k)
            } else {
                (SVector::zeros(), SVector::zeros())
            };
            if with_f {
                self.w[k].gx = gx;
                self.w[k].gu = gu;
            }
            let w = &self.w[k];
            // One pass over the stage's rows: primal residuals, complementarity and `G'z`.
            let (mut zx, mut zu, mut zs) = (
                SVector::<f64, NX>::zeros(),
                SVector::<f64, NU>::zeros(),
                SVector::<f64, NX>::zeros(),
            );
            for r in self.rows[w.r0..w.r1].iter_mut() {
                r.rp = w.g(r) - r.t;
                primal = primal.max(r.rp.abs());
                tz += r.t * r.z;
                zmax = zmax.max(r.z);
                Work::<NX, NU>::scatter(r, r.z, &mut zx, &mut zu, &mut zs);
            }
            let mut rx = gx - w.lam - zx;
            let mut ru = gu - zu;
            if k < n {
                let st = &qp.stages[k];
                let lam1 = self.w[k + 1].lam;
                let (al, bl) = (st.a.transpose() * lam1, st.b.transpose() * lam1);
                rx += al;
                ru += bl;
                ds = ds.max(al.amax()).max(bl.amax());
            }
            let f_sig = if with_f {
                w.l1 + w.l2.component_mul(&w.sig)
            } else {
                SVector::zeros()
            };
            let rs = (f_sig - zs).component_mul(&w.soft_on);
            dual = dual.max(rx.amax()).max(ru.amax()).max(rs.amax());
            ds = ds
                .max(gx.amax())
                .max(gu.amax())
                .max(w.lam.amax())
                .max(zx.amax())
                .max(zu.amax());
            zmax = zmax.max(w.lam.amax());
            if k < n {
                let st = &qp.stages[k];
                let d = st.a * w.x + st.b * w.u + st.c - self.w[k + 1].x;
                ps = ps.max(st.c.amax());
                primal = primal.max(d.amax());
                self.w[k].defect = d;
            }
        }
        let m = self.rows.len();
        Resid {
            dual,
            primal,
            mu: if m > 0 { tz / m as f64 } else { 0.0 },
            dual_scale: ds,
            primal_scale: ps,
            zmax,
        }
    }

    /// Farkas test on the current multipliers (see the module docs).
    fn certifies_infeasible(&mut self, qp: &OcpQp<NX, NU>) -> bool {
        let r = self.residuals(qp, false);
        let n = qp.horizon();
        let norm = r.zmax.max(f64::MIN_POSITIVE);
        // lam'm with M w + m = [x0 - x_0; A x + B u + c - x_next]: m = [x0; c_k].
        let mut lam_m = self.w[0].lam.dot(&qp.x0);
        for k in 0..n {
            lam_m += self.w[k + 1].lam.dot(&qp.stages[k].c);
        }
        // z'g0 with g0 = g(0): the rows' offsets.
        let zg0: f64 = self.rows.iter().map(|r| r.z * r.off).sum();
        r.dual <= 1e-7 * norm && (lam_m - zg0) > 1e-7 * norm
    }

    /// Build the row list of stage `k` (within the preallocated capacity).
    #[allow(clippy::too_many_arguments)]
    fn push_rows(
        rows: &mut Vec<Row>,
        w: &mut Work<NX, NU>,
        u_lo: &SVector<f64, NU>,
        u_hi: &SVector<f64, NU>,
        has_u: bool,
        x_lo: &SVector<f64, NX>,
        x_hi: &SVector<f64, NX>,
        soft: &SoftBounds<NX>,
        has_x: bool,
    ) {
        w.r0 = rows.len();
        if has_u {
            for i in 0..NU {
                if u_lo[i].is_finite() {
                    rows.push(Row::new(Kind::U, i, 1.0, -u_lo[i]));
                }
                if u_hi[i].is_finite() {
                    rows.push(Row::new(Kind::U, i, -1.0, u_hi[i]));
                }
            }
        }
        w.hard_x = SVector::zeros();
        w.soft_on = SVector::zeros();
        if has_x {
            for i in 0..NX {
                if x_lo[i].is_finite() {
                    rows.push(Row::new(Kind::X, i, 1.0, -x_lo[i]));
                    w.hard_x[i] = 1.0;
                }
                if x_hi[i].is_finite() {
                    rows.push(Row::new(Kind::X, i, -1.0, x_hi[i]));
                    w.hard_x[i] = 1.0;
                }
                if soft.active(i) {
                    w.soft_on[i] = 1.0;
                    if soft.lo[i].is_finite() {
                        rows.push(Row::new(Kind::Soft, i, 1.0, -soft.lo[i]));
                    }
                    if soft.hi[i].is_finite() {
                        rows.push(Row::new(Kind::Soft, i, -1.0, soft.hi[i]));
                    }
                    rows.push(Row::new(Kind::Sig, i, 1.0, 0.0));
                }
            }
        }
        w.l1 = soft.l1.component_mul(&w.soft_on);
        w.l2 = soft.l2.component_mul(&w.soft_on);
        w.r1 = rows.len();
    }

    /// Load bounds and the starting point.
    fn initialise(&mut self, qp: &OcpQp<NX, NU>, warm: Option<&OcpSolution<NX, NU>>) {
        let n = qp.horizon();
        let floor = self.settings.warm_floor;
        self.rows.clear();
        for k in 0..=n {
            let w = &mut self.w[k];
            if k < n {
                w.qs = sym(&qp.stages[k].q);
                w.rs = sym(&qp.stages[k].r);
            } else {
                w.qs = sym(&qp.terminal.q);
                w.rs = SMatrix::zeros();
            }
            if k < n {
                let st = &qp.stages[k];
                Self::push_rows(
                    &mut self.rows,
                    w,
                    &st.u_lo,
                    &st.u_hi,
                    true,
                    &st.x_lo,
                    &st.x_hi,
                    &st.soft,
                    k > 0,
                );
            } else {
                let t = &qp.terminal;
                let inf = SVector::<f64, NU>::repeat(f64::INFINITY);
                Self::push_rows(
                    &mut self.rows,
                    w,
                    &(-inf),
                    &inf,
                    false,
                    &t.x_lo,
                    &t.x_hi,
                    &t.soft,
                    n > 0,
                );
            }
            match warm {
                Some(ws) => {
                    w.x = ws.x[k];
                    w.u = if k < n { ws.u[k] } else { SVector::zeros() };
                    w.lam = ws.lam[k];
                }
                None => {
                    w.x = if k == 0 { qp.x0 } else { SVector::zeros() };
                    w.u = SVector::zeros();
                    w.lam = SVector::zeros();
                }
            }
            // Optimal slack for the point: sigma = max(0, violation).
            w.sig = SVector::zeros();
            for r in &self.rows[w.r0..w.r1] {
                if r.kind == Kind::Soft {
                    w.sig[r.i] = w.sig[r.i].max(-(r.sgn * w.x[r.i] + r.off));
                }
            }
        }
        if warm.is_none() {
            // Cold: slacks at least 1; multipliers scaled to the cost gradient at the start,
            // `z0 = sqrt(max |grad f|)` clamped to [1, 1e3]. Unit multipliers are far from the
            // optimum on the pendulum QPs (terminal weight 2e4, costates ~1e4) and cost about
            // twice the iterations at N = 250.
            let mut gmax: f64 = 0.0;
            for k in 0..=n {
                let (gx, gu) = Self::cost_grad(qp, &self.w[k], k);
                gmax = gmax.max(gx.amax()).max(gu.amax());
            }
            let z0 = gmax.sqrt().clamp(1.0, 1e3);
            for k in 0..=n {
                let w = &self.w[k];
                for r in self.rows[w.r0..w.r1].iter_mut() {
                    r.t = w.g(r).max(1.0);
                    r.z = z0;
                    r.cc = 0.0;
                }
            }
            return;
        }
        // Warm: bound multipliers from stationarity at the given primal-dual point.
        for k in 0..=n {
            let (gx, gu) = Self::cost_grad(qp, &self.w[k], k);
            let mut rx = gx - self.w[k].lam;
            let mut ru = gu;
            if k < n {
                let st = &qp.stages[k];
                let lam1 = self.w[k + 1].lam;
                rx += st.a.transpose() * lam1;
                ru += st.b.transpose() * lam1;
            }
            let w = &self.w[k];
            // ru = z_lo - z_hi on u; rx = z_xl - z_xh (+ z_sl - z_sh) on x.
            for r in self.rows[w.r0..w.r1].iter_mut() {
                let i = r.i;
                let zest = match r.kind {
                    Kind::U => (r.sgn * ru[i]).max(0.0),
                    Kind::X => (r.sgn * rx[i]).max(0.0),
                    Kind::Soft | Kind::Sig if w.hard_x[i] != 0.0 => 0.0,
                    Kind::Soft => (r.sgn * rx[i]).max(0.0).min(w.l1[i] + w.l2[i] * w.sig[i]),
                    Kind::Sig => (w.l1[i] + w.l2[i] * w.sig[i] - rx[i].abs()).max(0.0),
                };
                r.t = w.g(r).max(floor);
                r.z = zest.max(floor);
                r.cc = 0.0;
            }
        }
    }

    /// Backward matrix recursion. Returns false if a Cholesky fails even after raising `reg`.
    fn factorise(&mut self, qp: &OcpQp<NX, NU>) -> bool {
        let n = qp.horizon();
        let base = self.settings.reg;
        for w in self.w.iter_mut() {
            w.hessian_terms(&mut self.rows, base);
        }
        let wn = &mut self.w[n];
        wn.f.p = wn.qs;
        for i in 0..NX {
            wn.f.p[(i, i)] += wn.dx_diag[i] + base;
        }
        for k in (0..n).rev() {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let st = &qp.stages[k];
            let lq = StageLq {
                a: &st.a,
                b: &st.b,
                s: &st.s,
                q: &w.qs,
                r: &w.rs,
            };
            let du_diag = &w.du_diag;
            // `Re` with the barrier diagonal; if its factor fails, the regularisation is raised
            // (from `reg`, by 100) and the factorisation repeated, up to 1e-2.
            let eliminate =
                |re: &mut SMatrix<f64, NU, NU>, _: &mut _, f: &mut kernel::ReFactor<NU>| {
                    for i in 0..NU {
                        re[(i, i)] += du_diag[i];
                    }
                    let mut reg = base;
                    loop {
                        if f.factor(&(*re + SMatrix::<f64, NU, NU>::identity() * reg)) {
                            return true;
                        }
                        reg = if reg == 0.0 { 1e-12 } else { reg * 100.0 };
                        if reg > 1e-2 {
                            return false;
                        }
                    }
                };
            let p_diag = w.dx_diag.add_scalar(base);
            if !w
                .f
                .backward(&tail[0].f.p, lq, true, eliminate, Some(&p_diag))
            {
                return false;
            }
        }
        true
    }

    /// Backward vector recursion and forward pass for the predictor (`corr = false`) or
    /// corrector right-hand side; fills `dx, du, dsig, lam_n` and the inequality steps.
    fn solve_step(&mut self, qp: &OcpQp<NX, NU>, corr: bool, sigmu: f64) {
        let n = qp.horizon();
        {
            let (gxb, _) = self.w[n].grad_terms(&self.rows, corr, sigmu);
            self.w[n].p_vec = self.w[n].gx + gxb;
        }
        for k in (0..n).rev() {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let nx = &tail[0];
            let st = &qp.stages[k];
            let (gxb, gub) = w.grad_terms(&self.rows, corr, sigmu);
            let (kff, p_vec) = w.f.backward_vec(
                &nx.f.p,
                &nx.p_vec,
                &st.a,
                &st.b,
                &w.defect,
                w.gx + gxb,
                w.gu + gub,
                |v| w.f.re.solve(v),
            );
            w.p_vec = p_vec;
            w.kff = kff;
        }
        self.w[0].dx = qp.x0 - self.w[0].x;
        for k in 0..n {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let st = &qp.stages[k];
            let (du, lam_n, dx_next) = kernel::forward(
                &w.f.k, &w.kff, &w.f.p, &w.p_vec, &st.a, &st.b, &w.defect, &w.dx,
            );
            w.du = du;
            w.lam_n = lam_n;
            tail[0].dx = dx_next;
        }
        let wn = &mut self.w[n];
        wn.du = SVector::zeros();
        wn.lam_n = wn.f.p * wn.dx + wn.p_vec;
        for w in self.w.iter_mut() {
            w.ineq_steps(&mut self.rows, corr, sigmu);
        }
    }

    /// Average complementarity `(t + a dt)'(z + a dz) / m` after a step of length `a`.
    fn mu_at(&self, a: f64) -> f64 {
        let tz: f64 = self
            .rows
            .iter()
            .map(|r| (r.t + a * r.dt) * (r.z + a * r.dz))
            .sum();
        tz / self.rows.len().max(1) as f64
    }

    /// Largest `alpha <= amax` keeping every `t + alpha dt >= 0` and `z + alpha dz >= 0`.
    fn max_step(&self, mut amax: f64) -> f64 {
        for r in &self.rows {
            if r.dt < 0.0 {
                amax = amax.min(-r.t / r.dt);
            }
            if r.dz < 0.0 {
                amax = amax.min(-r.z / r.dz);
            }
        }
        amax
    }

    fn write_solution(&self, qp: &OcpQp<NX, NU>, sol: &mut OcpSolution<NX, NU>) {
        kernel::write_solution(sol, qp.horizon(), |k| {
            let w = &self.w[k];
            (w.x, w.u, w.lam)
        });
    }
}

#[inline]
fn sym<const M: usize>(a: &SMatrix<f64, M, M>) -> SMatrix<f64, M, M> {
    (a + a.transpose()) * 0.5
}

impl<const NX: usize, const NU: usize> QpSolver<NX, NU> for RiccatiIpm<NX, NU> {
    fn solve(
        &mut self,
        qp: &OcpQp<NX, NU>,
        warm: Option<&OcpSolution<NX, NU>>,
        sol: &mut OcpSolution<NX, NU>,
    ) -> QpInfo {
        let t0 = Instant::now();
        let n = qp.horizon();
        if self.w.len() != n + 1 {
            *self = Self::alloc(n, self.settings);
        }
        let warm = kernel::warm_of_horizon(warm, n);
        self.initialise(qp, warm);
        let s = self.settings;
        let m = self.rows.len();
        let mut status = QpStatus::MaxIterations;
        let mut iterations = 0;
        let mut last = self.residuals(qp, true);
        loop {
            let r = last;
            if !(r.dual.is_finite() && r.primal.is_finite() && r.mu.is_finite()) {
                status = QpStatus::NumericalError;
                break;
            }
            // The gap test is on the total `t'z = m mu` (the objective's distance to the dual
            // bound), not the average: with m ~ 250 rows an average of 1e-8 left objectives
            // 1e-6 above the optimum and trajectories 4e-4 away from Clarabel's.
            if r.dual <= s.tol * r.dual_scale
                && r.primal <= s.tol * r.primal_scale
                && r.mu * m as f64 <= s.tol
            {
                status = QpStatus::Solved;
                break;
            }
            if r.zmax > s.infeas_z * r.dual_scale.clamp(1.0, 1e3) && self.certifies_infeasible(qp) {
                status = QpStatus::Infeasible;
                break;
            }
            if iterations >= s.max_iter {
                break;
            }
            if let Some(tl) = s.time_limit {
                if t0.elapsed() >= tl {
                    status = QpStatus::TimeLimit;
                    break;
                }
            }
            if !self.factorise(qp) {
                status = QpStatus::NumericalError;
                break;
            }
            let alpha = if m == 0 {
                // Pure equality-constrained LQ: one full Newton step is exact.
                self.solve_step(qp, false, 0.0);
                1.0
            } else {
                // Predictor.
                self.solve_step(qp, false, 0.0);
                let a_aff = self.max_step(1.0);
                let mut tz_aff = 0.0;
                for row in self.rows.iter_mut() {
                    tz_aff += (row.t + a_aff * row.dt) * (row.z + a_aff * row.dz);
                    row.cc = row.dt * row.dz;
                }
                let mu_aff = tz_aff / m as f64;
                let sigma = (mu_aff / r.mu).clamp(0.0, 1.0).powi(3);
                // Corrector (same factorisation).
                self.solve_step(qp, true, sigma * r.mu);
                let mut alpha = (s.step_fraction * self.max_step(1.0 / s.step_fraction)).min(1.0);
                // Safeguard: Mehrotra's second-order term `dt_aff dz_aff` assumes the affine
                // step is small next to `t, z`. Along a nearly flat direction of the reduced
                // Hessian (the MPC's first input, R = 2e-4, both bounds 10 away with small
                // multipliers) the affine step crosses the whole box, the term dwarfs `t z`,
                // and the corrected step overshoots to the opposite bound: the iterates
                // cycled between u = -9.9 and +9.9 with mu stuck at ~5e-4 until MaxIterations.
                // When the corrected step does not reduce the complementarity, redo it with
                // centring only (the same sigma, no second-order term), one extra vector pass.
                // Only once the iterate is primal feasible: before that mu may rightly grow
                // (infeasible starts, the Farkas divergence on infeasible QPs).
                if r.primal <= s.tol.sqrt() * r.primal_scale && self.mu_at(alpha) > r.mu {
                    for row in self.rows.iter_mut() {
                        row.cc = 0.0;
                    }
                    self.solve_step(qp, true, sigma * r.mu);
                    alpha = (s.step_fraction * self.max_step(1.0 / s.step_fraction)).min(1.0);
                }
                alpha
            };
            for w in self.w.iter_mut() {
                w.advance(alpha);
            }
            for row in self.rows.iter_mut() {
                row.t += alpha * row.dt;
                row.z += alpha * row.dz;
            }
            iterations += 1;
            last = self.residuals(qp, true);
        }
        self.write_solution(qp, sol);
        let (primal_residual, objective) = if status == QpStatus::Infeasible {
            (f64::INFINITY, f64::NAN)
        } else {
            (qp.primal_residual(sol), qp.objective(sol))
        };
        QpInfo {
            status,
            iterations,
            solve_time: t0.elapsed(),
            primal_residual,
            dual_residual: if status == QpStatus::Infeasible {
                f64::INFINITY
            } else {
                last.dual
            },
            objective,
        }
    }

    fn name(&self) -> &'static str {
        "riccati-ipm"
    }
}
