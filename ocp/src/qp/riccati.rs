//! The native OCP-QP solver: a primal-dual interior-point method (Mehrotra predictor-corrector)
//! whose Newton step is one Riccati recursion over the stages.
//!
//! # Formulation
//! Every inequality is a box on one component (`u_k`, or `x_k` for k >= 1) or a soft bound with
//! its slack `sigma >= 0` (`x + sigma >= lo`, `hi - x + sigma >= 0`, `sigma >= 0`). Each
//! inequality `g_j(w) >= 0` gets a slack `t_j > 0` and a multiplier `z_j > 0`; infinite bounds
//! get neither (they are masked out, no barrier term). The Newton system of the perturbed KKT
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
//! right-hand side)`) and the average complementarity `mu = t'z / m` is below `tol` absolutely
//! (a relative gap would be loose on the pendulum QPs, whose multipliers reach 1e4 while their
//! inputs are sensitive to the gap).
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
//! # Warm start
//! A warm start supplies `x, u, lam`. The bound multipliers are reconstructed from the
//! stationarity conditions at that point (`z_lo - z_hi = grad_u f + B'lam_{k+1}` etc.),
//! clipped to at least `warm_floor`, and the slacks are `t = max(g, warm_floor)`.
//!
//! # Allocation
//! All workspace is sized in [`RiccatiIpm::new`] for a horizon; `solve` does not allocate
//! when the QP has that horizon (checked by a counting-allocator test). A QP of another
//! horizon resizes the workspace once.

use super::{OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, SoftBounds, Stage};
use nalgebra::{Cholesky, Const, SMatrix, SVector};
use std::time::{Duration, Instant};

/// Errors in [`RiccatiSettings`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RiccatiSettingsError {
    #[error("tolerance must be finite and in (0, 1), got {0}")]
    Tolerance(f64),
    #[error("max_iter must be at least 1")]
    MaxIter,
    #[error("regularisation must be finite and in [0, 1), got {0}")]
    Reg(f64),
    #[error("step fraction must be in (0, 1), got {0}")]
    StepFraction(f64),
    #[error("warm-start floor must be finite and positive, got {0}")]
    WarmFloor(f64),
    #[error("infeasibility threshold must be finite and > 1, got {0}")]
    InfeasZ(f64),
}

/// Settings of [`RiccatiIpm`]; build with [`RiccatiSettings::builder`] or use the default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiccatiSettings {
    /// Relative tolerance on stationarity, primal residual and complementarity.
    pub tol: f64,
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
            warm_floor: 1e-2,
            infeas_z: 1e6,
        }
    }
}

impl RiccatiSettings {
    pub fn builder() -> RiccatiSettingsBuilder {
        RiccatiSettingsBuilder(Self::default())
    }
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
    pub fn tol(mut self, v: f64) -> Self {
        self.0.tol = v;
        self
    }
    pub fn max_iter(mut self, v: usize) -> Self {
        self.0.max_iter = v;
        self
    }
    pub fn time_limit(mut self, v: Option<Duration>) -> Self {
        self.0.time_limit = v;
        self
    }
    pub fn reg(mut self, v: f64) -> Self {
        self.0.reg = v;
        self
    }
    pub fn step_fraction(mut self, v: f64) -> Self {
        self.0.step_fraction = v;
        self
    }
    pub fn warm_floor(mut self, v: f64) -> Self {
        self.0.warm_floor = v;
        self
    }
    pub fn infeas_z(mut self, v: f64) -> Self {
        self.0.infeas_z = v;
        self
    }
    pub fn build(self) -> Result<RiccatiSettings, RiccatiSettingsError> {
        self.0.validate()?;
        Ok(self.0)
    }
}

/// One family of inequalities on an `M`-vector, one-sided per component, each masked on or off.
/// The constraint is `g = sgn * v + off (+ sigma for soft rows) >= 0`.
#[derive(Debug, Clone, Copy)]
struct Side<const M: usize> {
    on: SVector<f64, M>,
    off: SVector<f64, M>,
    t: SVector<f64, M>,
    z: SVector<f64, M>,
    dt: SVector<f64, M>,
    dz: SVector<f64, M>,
    /// `dt_aff * dz_aff`, the Mehrotra second-order term.
    cc: SVector<f64, M>,
}

impl<const M: usize> Side<M> {
    fn new() -> Self {
        Self {
            on: SVector::zeros(),
            off: SVector::zeros(),
            t: SVector::repeat(1.0),
            z: SVector::zeros(),
            dt: SVector::zeros(),
            dz: SVector::zeros(),
            cc: SVector::zeros(),
        }
    }
    /// Mask and offset from a bound vector (`lower`: `g = v - b`, else `g = b - v`).
    fn set_bound(&mut self, b: &SVector<f64, M>, enabled: bool) {
        for i in 0..M {
            let on = enabled && b[i].is_finite();
            self.on[i] = if on { 1.0 } else { 0.0 };
            self.off[i] = if on { b[i] } else { 0.0 };
        }
    }
    fn count(&self) -> usize {
        self.on.iter().filter(|&&v| v != 0.0).count()
    }
    /// `sum t z` over active rows.
    fn tz(&self) -> f64 {
        self.on.component_mul(&self.t).dot(&self.z)
    }
    fn zmax(&self) -> f64 {
        self.on.component_mul(&self.z).amax()
    }
    /// The complementarity right-hand side `r_c` for the predictor or the corrector.
    fn rc(&self, corr: bool, sigmu: f64) -> SVector<f64, M> {
        let mut r = self.t.component_mul(&self.z);
        if corr {
            r += self.cc - SVector::repeat(sigmu);
        }
        r.component_mul(&self.on)
    }
    /// `D = z / t` on active rows.
    fn d(&self) -> SVector<f64, M> {
        self.on.component_mul(&self.z.component_div(&self.t))
    }
    /// Gradient coefficient `c = -z + (r_c + z r_p) / t` of each row (times its `a`), given `g`.
    fn c(&self, g: &SVector<f64, M>, corr: bool, sigmu: f64) -> SVector<f64, M> {
        let rp = g - self.t;
        let rc = self.rc(corr, sigmu);
        let mut c = SVector::zeros();
        for i in 0..M {
            if self.on[i] != 0.0 {
                c[i] = -self.z[i] + (rc[i] + self.z[i] * rp[i]) / self.t[i];
            }
        }
        c
    }
    /// Slack and multiplier steps given `g` and `a . dw` per row.
    fn step(&mut self, g: &SVector<f64, M>, adw: &SVector<f64, M>, corr: bool, sigmu: f64) {
        let rc = self.rc(corr, sigmu);
        for i in 0..M {
            if self.on[i] != 0.0 {
                let dt = adw[i] + g[i] - self.t[i];
                self.dt[i] = dt;
                self.dz[i] = -(rc[i] + self.z[i] * dt) / self.t[i];
            } else {
                self.dt[i] = 0.0;
                self.dz[i] = 0.0;
            }
        }
    }
    /// Largest `alpha <= amax` keeping `t + alpha dt >= 0` and `z + alpha dz >= 0`.
    fn max_step(&self, mut amax: f64) -> f64 {
        for i in 0..M {
            if self.on[i] != 0.0 {
                if self.dt[i] < 0.0 {
                    amax = amax.min(-self.t[i] / self.dt[i]);
                }
                if self.dz[i] < 0.0 {
                    amax = amax.min(-self.z[i] / self.dz[i]);
                }
            }
        }
        amax
    }
    /// `sum (t + a dt)(z + a dz)` over active rows.
    fn tz_at(&self, a: f64) -> f64 {
        let mut s = 0.0;
        for i in 0..M {
            s += self.on[i] * (self.t[i] + a * self.dt[i]) * (self.z[i] + a * self.dz[i]);
        }
        s
    }
    fn save_cc(&mut self) {
        self.cc = self.dt.component_mul(&self.dz);
    }
    fn advance(&mut self, a: f64) {
        self.t += self.dt * a;
        self.z += self.dz * a;
    }
    /// Largest violation `max(0, t - g)` magnitude: the primal residual `|g - t|` on active rows.
    fn rp_max(&self, g: &SVector<f64, M>) -> f64 {
        (g - self.t).component_mul(&self.on).amax()
    }
    /// Start: `t = max(g, floor)`, `z = max(zest, floor)` on active rows, neutral elsewhere.
    fn init(&mut self, g: &SVector<f64, M>, zest: &SVector<f64, M>, floor: f64) {
        for i in 0..M {
            if self.on[i] != 0.0 {
                self.t[i] = g[i].max(floor);
                self.z[i] = zest[i].max(floor);
            } else {
                self.t[i] = 1.0;
                self.z[i] = 0.0;
            }
        }
        self.cc = SVector::zeros();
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
    ul: Side<NU>,
    uh: Side<NU>,
    xl: Side<NX>,
    xh: Side<NX>,
    // Soft bounds: `x + sig - lo >= 0`, `hi - x + sig >= 0`, `sig >= 0`.
    sl: Side<NX>,
    sh: Side<NX>,
    ss: Side<NX>,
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
    /// Riccati: cost-to-go `P`, `p`, gain `K`, feedforward `kff`, `Ke = S + B'PA`, Cholesky of `Re`.
    p_mat: SMatrix<f64, NX, NX>,
    p_vec: SVector<f64, NX>,
    k_mat: SMatrix<f64, NU, NX>,
    kff: SVector<f64, NU>,
    ke: SMatrix<f64, NU, NX>,
    chol: Option<Cholesky<f64, Const<NU>>>,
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
            ul: Side::new(),
            uh: Side::new(),
            xl: Side::new(),
            xh: Side::new(),
            sl: Side::new(),
            sh: Side::new(),
            ss: Side::new(),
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
            p_mat: SMatrix::zeros(),
            p_vec: SVector::zeros(),
            k_mat: SMatrix::zeros(),
            kff: SVector::zeros(),
            ke: SMatrix::zeros(),
            chol: None,
        }
    }

    /// Load the masks and offsets of stage `k`'s inequalities.
    #[allow(clippy::too_many_arguments)]
    fn load_bounds(
        &mut self,
        u_lo: &SVector<f64, NU>,
        u_hi: &SVector<f64, NU>,
        has_u: bool,
        x_lo: &SVector<f64, NX>,
        x_hi: &SVector<f64, NX>,
        soft: &SoftBounds<NX>,
        has_x: bool,
    ) {
        self.ul.set_bound(u_lo, has_u);
        self.uh.set_bound(u_hi, has_u);
        self.xl.set_bound(x_lo, has_x);
        self.xh.set_bound(x_hi, has_x);
        let mut so = SVector::<f64, NX>::zeros();
        for i in 0..NX {
            if has_x && soft.active(i) {
                so[i] = 1.0;
            }
        }
        self.sl.set_bound(&soft.lo, true);
        self.sh.set_bound(&soft.hi, true);
        self.sl.on.component_mul_assign(&so);
        self.sh.on.component_mul_assign(&so);
        self.ss.on = so;
        self.ss.off = SVector::zeros();
        self.soft_on = so;
        self.l1 = soft.l1.component_mul(&so);
        self.l2 = soft.l2.component_mul(&so);
    }

    // Constraint values g for the current point.
    fn g_ul(&self) -> SVector<f64, NU> {
        (self.u - self.ul.off).component_mul(&self.ul.on)
    }
    fn g_uh(&self) -> SVector<f64, NU> {
        (self.uh.off - self.u).component_mul(&self.uh.on)
    }
    fn g_xl(&self) -> SVector<f64, NX> {
        (self.x - self.xl.off).component_mul(&self.xl.on)
    }
    fn g_xh(&self) -> SVector<f64, NX> {
        (self.xh.off - self.x).component_mul(&self.xh.on)
    }
    fn g_sl(&self) -> SVector<f64, NX> {
        (self.x - self.sl.off + self.sig).component_mul(&self.sl.on)
    }
    fn g_sh(&self) -> SVector<f64, NX> {
        (self.sh.off - self.x + self.sig).component_mul(&self.sh.on)
    }
    fn g_ss(&self) -> SVector<f64, NX> {
        self.sig.component_mul(&self.ss.on)
    }

    fn count(&self) -> usize {
        self.ul.count()
            + self.uh.count()
            + self.xl.count()
            + self.xh.count()
            + self.sl.count()
            + self.sh.count()
            + self.ss.count()
    }
    fn tz(&self) -> f64 {
        self.ul.tz()
            + self.uh.tz()
            + self.xl.tz()
            + self.xh.tz()
            + self.sl.tz()
            + self.sh.tz()
            + self.ss.tz()
    }
    fn zmax(&self) -> f64 {
        self.ul
            .zmax()
            .max(self.uh.zmax())
            .max(self.xl.zmax())
            .max(self.xh.zmax())
            .max(self.sl.zmax())
            .max(self.sh.zmax())
            .max(self.ss.zmax())
    }
    /// `G'z` restricted to x, u and sigma of this stage (`sum_j a_j z_j`).
    fn gtz(&self) -> (SVector<f64, NX>, SVector<f64, NU>, SVector<f64, NX>) {
        let on = |s: &Side<NX>| s.z.component_mul(&s.on);
        let onu = |s: &Side<NU>| s.z.component_mul(&s.on);
        let gx = on(&self.xl) - on(&self.xh) + on(&self.sl) - on(&self.sh);
        let gu = onu(&self.ul) - onu(&self.uh);
        let gsig = on(&self.sl) + on(&self.sh) + on(&self.ss);
        (gx, gu, gsig)
    }
    /// `z'g0`: the inequalities' constant parts `g0 = g(0)` weighted by the multipliers.
    fn zg0(&self) -> f64 {
        let m = |s: &Side<NX>| s.z.component_mul(&s.on);
        let mu = |s: &Side<NU>| s.z.component_mul(&s.on);
        -mu(&self.ul).dot(&self.ul.off) + mu(&self.uh).dot(&self.uh.off)
            - m(&self.xl).dot(&self.xl.off)
            + m(&self.xh).dot(&self.xh.off)
            - m(&self.sl).dot(&self.sl.off)
            + m(&self.sh).dot(&self.sh.off)
    }
    fn rp_max(&self) -> f64 {
        self.ul
            .rp_max(&self.g_ul())
            .max(self.uh.rp_max(&self.g_uh()))
            .max(self.xl.rp_max(&self.g_xl()))
            .max(self.xh.rp_max(&self.g_xh()))
            .max(self.sl.rp_max(&self.g_sl()))
            .max(self.sh.rp_max(&self.g_sh()))
            .max(self.ss.rp_max(&self.g_ss()))
    }

    /// Barrier diagonals and the soft-slack condensation of the Newton matrix.
    fn hessian_terms(&mut self, reg: f64) {
        let dl = self.sl.d();
        let dh = self.sh.d();
        let ds = self.ss.d();
        let mut dxd = self.xl.d() + self.xh.d();
        for i in 0..NX {
            if self.soft_on[i] != 0.0 {
                let hxs = dl[i] - dh[i];
                let hss = self.l2[i] + dl[i] + dh[i] + ds[i] + reg;
                self.hxs[i] = hxs;
                self.hss[i] = hss;
                dxd[i] += dl[i] + dh[i] - hxs * hxs / hss;
            } else {
                self.hxs[i] = 0.0;
                self.hss[i] = 1.0;
            }
        }
        self.dx_diag = dxd;
        self.du_diag = self.ul.d() + self.uh.d();
    }

    /// The barrier/corrector parts of the Newton gradient for x and u (after condensing sigma).
    fn grad_terms(&mut self, corr: bool, sigmu: f64) -> (SVector<f64, NX>, SVector<f64, NU>) {
        let cxl = self.xl.c(&self.g_xl(), corr, sigmu);
        let cxh = self.xh.c(&self.g_xh(), corr, sigmu);
        let csl = self.sl.c(&self.g_sl(), corr, sigmu);
        let csh = self.sh.c(&self.g_sh(), corr, sigmu);
        let css = self.ss.c(&self.g_ss(), corr, sigmu);
        let cul = self.ul.c(&self.g_ul(), corr, sigmu);
        let cuh = self.uh.c(&self.g_uh(), corr, sigmu);
        let mut gx = cxl - cxh + csl - csh;
        for i in 0..NX {
            if self.soft_on[i] != 0.0 {
                let gs = self.l1[i] + self.l2[i] * self.sig[i] + csl[i] + csh[i] + css[i];
                self.gs[i] = gs;
                gx[i] -= self.hxs[i] * gs / self.hss[i];
            } else {
                self.gs[i] = 0.0;
            }
        }
        (gx, cul - cuh)
    }

    /// Recover the slack step and the inequality steps once `dx`, `du` are known.
    fn ineq_steps(&mut self, corr: bool, sigmu: f64) {
        for i in 0..NX {
            self.dsig[i] = if self.soft_on[i] != 0.0 {
                -(self.gs[i] + self.hxs[i] * self.dx[i]) / self.hss[i]
            } else {
                0.0
            };
        }
        let (dx, du, ds) = (self.dx, self.du, self.dsig);
        let g = self.g_ul();
        self.ul.step(&g, &du, corr, sigmu);
        let g = self.g_uh();
        self.uh.step(&g, &(-du), corr, sigmu);
        let g = self.g_xl();
        self.xl.step(&g, &dx, corr, sigmu);
        let g = self.g_xh();
        self.xh.step(&g, &(-dx), corr, sigmu);
        let g = self.g_sl();
        self.sl.step(&g, &(dx + ds), corr, sigmu);
        let g = self.g_sh();
        self.sh.step(&g, &(ds - dx), corr, sigmu);
        let g = self.g_ss();
        self.ss.step(&g, &ds, corr, sigmu);
    }

    fn max_step(&self, a: f64) -> f64 {
        let a = self.ul.max_step(a);
        let a = self.uh.max_step(a);
        let a = self.xl.max_step(a);
        let a = self.xh.max_step(a);
        let a = self.sl.max_step(a);
        let a = self.sh.max_step(a);
        self.ss.max_step(a)
    }
    fn tz_at(&self, a: f64) -> f64 {
        self.ul.tz_at(a)
            + self.uh.tz_at(a)
            + self.xl.tz_at(a)
            + self.xh.tz_at(a)
            + self.sl.tz_at(a)
            + self.sh.tz_at(a)
            + self.ss.tz_at(a)
    }
    fn save_cc(&mut self) {
        self.ul.save_cc();
        self.uh.save_cc();
        self.xl.save_cc();
        self.xh.save_cc();
        self.sl.save_cc();
        self.sh.save_cc();
        self.ss.save_cc();
    }
    fn advance(&mut self, a: f64) {
        self.x += self.dx * a;
        self.u += self.du * a;
        self.sig += self.dsig * a;
        self.lam += (self.lam_n - self.lam) * a;
        self.ul.advance(a);
        self.uh.advance(a);
        self.xl.advance(a);
        self.xh.advance(a);
        self.sl.advance(a);
        self.sh.advance(a);
        self.ss.advance(a);
    }
}

/// The native Riccati interior-point solver for horizon-`N` OCP-QPs with `NX` states and `NU`
/// inputs. See the module documentation for the method.
#[derive(Debug, Clone)]
pub struct RiccatiIpm<const NX: usize, const NU: usize> {
    settings: RiccatiSettings,
    w: Vec<Work<NX, NU>>,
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

impl<const NX: usize, const NU: usize> RiccatiIpm<NX, NU> {
    /// A solver with default settings and workspace for horizon `n`.
    pub fn new(n: usize) -> Self {
        Self {
            settings: RiccatiSettings::default(),
            w: vec![Work::new(); n + 1],
        }
    }

    /// A solver with the given (validated) settings and workspace for horizon `n`.
    pub fn with_settings(
        n: usize,
        settings: RiccatiSettings,
    ) -> Result<Self, RiccatiSettingsError> {
        settings.validate()?;
        Ok(Self {
            settings,
            w: vec![Work::new(); n + 1],
        })
    }

    pub fn settings(&self) -> &RiccatiSettings {
        &self.settings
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
                sym_mul(&st.q, &w.x) + st.s.transpose() * w.u + st.qv,
                sym_mul(&st.r, &w.u) + st.s * w.x + st.rv,
            )
        } else {
            (
                sym_mul(&qp.terminal.q, &w.x) + qp.terminal.qv,
                SVector::zeros(),
            )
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
        let mut m = 0usize;
        let mut zmax: f64 = 0.0;
        for k in 0..=n {
            let (gx, gu) = if with_f {
                Self::cost_grad(qp, &self.w[k], k)
            } else {
                (SVector::zeros(), SVector::zeros())
            };
            let w = &self.w[k];
            let (zx, zu, zs) = w.gtz();
            let mut rx = gx - w.lam - zx;
            let mut ru = gu - zu;
            if k < n {
                let st = &qp.stages[k];
                let lam1 = self.w[k + 1].lam;
                rx += st.a.transpose() * lam1;
                ru += st.b.transpose() * lam1;
                ds = ds
                    .max((st.a.transpose() * lam1).amax())
                    .max((st.b.transpose() * lam1).amax());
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
            primal = primal.max(w.rp_max());
            tz += w.tz();
            m += w.count();
            zmax = zmax.max(w.zmax());
            if k < n {
                let st = &qp.stages[k];
                let d = st.a * w.x + st.b * w.u + st.c - self.w[k + 1].x;
                ps = ps.max(st.c.amax());
                primal = primal.max(d.amax());
                self.w[k].defect = d;
            }
        }
        Resid {
            dual,
            primal,
            mu: if m > 0 { tz / m as f64 } else { 0.0 },
            dual_scale: ds,
            primal_scale: ps,
            zmax: zmax.max(self.w.iter().map(|w| w.lam.amax()).fold(0.0, f64::max)),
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
        let zg0: f64 = self.w.iter().map(|w| w.zg0()).sum();
        r.dual <= 1e-7 * norm && (lam_m - zg0) > 1e-7 * norm
    }

    /// Load bounds and the starting point.
    fn initialise(&mut self, qp: &OcpQp<NX, NU>, warm: Option<&OcpSolution<NX, NU>>) {
        let n = qp.horizon();
        let floor = self.settings.warm_floor;
        for k in 0..=n {
            let w = &mut self.w[k];
            if k < n {
                let st = &qp.stages[k];
                w.load_bounds(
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
                w.load_bounds(&(-inf), &inf, false, &t.x_lo, &t.x_hi, &t.soft, n > 0);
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
            let mut sig = SVector::<f64, NX>::zeros();
            for i in 0..NX {
                if w.soft_on[i] != 0.0 {
                    let v = (w.x[i] - w.sh.off[i]) * w.sh.on[i];
                    let v = v.max((w.sl.off[i] - w.x[i]) * w.sl.on[i]);
                    sig[i] = v.max(0.0);
                }
            }
            w.sig = sig;
        }
        if warm.is_none() {
            // Cold: slacks at least 1 and unit multipliers: a well-centred start.
            for w in self.w.iter_mut() {
                let (g1, g2, g3, g4) = (w.g_ul(), w.g_uh(), w.g_xl(), w.g_xh());
                let (g5, g6, g7) = (w.g_sl(), w.g_sh(), w.g_ss());
                let (onu, onx) = (
                    SVector::<f64, NU>::repeat(1.0),
                    SVector::<f64, NX>::repeat(1.0),
                );
                w.ul.init(&g1, &onu, 1.0);
                w.uh.init(&g2, &onu, 1.0);
                w.xl.init(&g3, &onx, 1.0);
                w.xh.init(&g4, &onx, 1.0);
                w.sl.init(&g5, &onx, 1.0);
                w.sh.init(&g6, &onx, 1.0);
                w.ss.init(&g7, &onx, 1.0);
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
            let w = &mut self.w[k];
            // ru = z_lo - z_hi on u; rx = z_xl - z_xh + z_sl - z_sh on x.
            let pos_u = ru.map(|v| v.max(0.0));
            let neg_u = ru.map(|v| (-v).max(0.0));
            let mut pos_x = rx.map(|v| v.max(0.0));
            let mut neg_x = rx.map(|v| (-v).max(0.0));
            let (mut zsl, mut zsh, mut zss) =
                (SVector::zeros(), SVector::zeros(), SVector::zeros());
            for i in 0..NX {
                if w.soft_on[i] != 0.0 && w.xl.on[i] == 0.0 && w.xh.on[i] == 0.0 {
                    let cap = w.l1[i] + w.l2[i] * w.sig[i];
                    zsl[i] = pos_x[i].min(cap);
                    zsh[i] = neg_x[i].min(cap);
                    zss[i] = cap - zsl[i] - zsh[i];
                    pos_x[i] = 0.0;
                    neg_x[i] = 0.0;
                }
            }
            let (g1, g2, g3, g4) = (w.g_ul(), w.g_uh(), w.g_xl(), w.g_xh());
            let (g5, g6, g7) = (w.g_sl(), w.g_sh(), w.g_ss());
            w.ul.init(&g1, &pos_u, floor);
            w.uh.init(&g2, &neg_u, floor);
            w.xl.init(&g3, &pos_x, floor);
            w.xh.init(&g4, &neg_x, floor);
            w.sl.init(&g5, &zsl, floor);
            w.sh.init(&g6, &zsh, floor);
            w.ss.init(&g7, &zss, floor);
        }
    }

    /// Backward matrix recursion. Returns false if a Cholesky fails even after raising `reg`.
    fn factorise(&mut self, qp: &OcpQp<NX, NU>) -> bool {
        let n = qp.horizon();
        let base = self.settings.reg;
        for w in self.w.iter_mut() {
            w.hessian_terms(base);
        }
        let wn = &mut self.w[n];
        wn.p_mat = sym(&qp.terminal.q) + SMatrix::from_diagonal(&(wn.dx_diag.add_scalar(base)));
        for k in (0..n).rev() {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let pn = &tail[0].p_mat;
            let st = &qp.stages[k];
            let pa = pn * st.a;
            let pb = pn * st.b;
            let re0 = sym(&st.r) + st.b.transpose() * pb + SMatrix::from_diagonal(&w.du_diag);
            let ke = st.s + st.b.transpose() * pa;
            let mut reg = base;
            let chol = loop {
                let re = re0 + SMatrix::<f64, NU, NU>::identity() * reg;
                if let Some(c) = Cholesky::new(re) {
                    break Some(c);
                }
                reg = if reg == 0.0 { 1e-12 } else { reg * 100.0 };
                if reg > 1e-2 {
                    break None;
                }
            };
            let Some(chol) = chol else { return false };
            let k_mat = -chol.solve(&ke);
            let mut p = sym(&st.q)
                + SMatrix::from_diagonal(&(w.dx_diag.add_scalar(base)))
                + st.a.transpose() * pa
                + ke.transpose() * k_mat;
            p = (p + p.transpose()) * 0.5;
            w.p_mat = p;
            w.k_mat = k_mat;
            w.ke = ke;
            w.chol = Some(chol);
        }
        true
    }

    /// Backward vector recursion and forward pass for the predictor (`corr = false`) or
    /// corrector right-hand side; fills `dx, du, dsig, lam_n` and the inequality steps.
    fn solve_step(&mut self, qp: &OcpQp<NX, NU>, corr: bool, sigmu: f64) {
        let n = qp.horizon();
        {
            let (gxb, _) = self.w[n].grad_terms(corr, sigmu);
            let (gx, _) = Self::cost_grad(qp, &self.w[n], n);
            self.w[n].p_vec = gx + gxb;
        }
        for k in (0..n).rev() {
            let (gx, gu) = Self::cost_grad(qp, &self.w[k], k);
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let nx = &tail[0];
            let st = &qp.stages[k];
            let (gxb, gub) = w.grad_terms(corr, sigmu);
            let h = nx.p_mat * w.defect + nx.p_vec;
            let chol = w.chol.as_ref().expect("factorised");
            let kff = -chol.solve(&(gu + gub + st.b.transpose() * h));
            w.p_vec = gx + gxb + st.a.transpose() * h + w.ke.transpose() * kff;
            w.kff = kff;
        }
        self.w[0].dx = qp.x0 - self.w[0].x;
        for k in 0..n {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let st = &qp.stages[k];
            w.du = w.k_mat * w.dx + w.kff;
            w.lam_n = w.p_mat * w.dx + w.p_vec;
            tail[0].dx = st.a * w.dx + st.b * w.du + w.defect;
        }
        let wn = &mut self.w[n];
        wn.du = SVector::zeros();
        wn.lam_n = wn.p_mat * wn.dx + wn.p_vec;
        for w in self.w.iter_mut() {
            w.ineq_steps(corr, sigmu);
        }
    }

    fn write_solution(&self, qp: &OcpQp<NX, NU>, sol: &mut OcpSolution<NX, NU>) {
        let n = qp.horizon();
        if sol.x.len() != n + 1 || sol.u.len() != n || sol.lam.len() != n + 1 {
            *sol = OcpSolution::new(n);
        }
        for k in 0..=n {
            sol.x[k] = self.w[k].x;
            sol.lam[k] = self.w[k].lam;
            if k < n {
                sol.u[k] = self.w[k].u;
            }
        }
    }
}

/// `M v` with the symmetric part of `M`.
#[inline]
fn sym_mul<const M: usize>(a: &SMatrix<f64, M, M>, v: &SVector<f64, M>) -> SVector<f64, M> {
    (a * v + a.transpose() * v) * 0.5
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
            self.w = vec![Work::new(); n + 1];
        }
        let warm =
            warm.filter(|ws| ws.x.len() == n + 1 && ws.u.len() == n && ws.lam.len() == n + 1);
        self.initialise(qp, warm);
        let s = self.settings;
        let mut status = QpStatus::MaxIterations;
        let mut iterations = 0;
        let mut last = self.residuals(qp, true);
        loop {
            let r = last;
            if !(r.dual.is_finite() && r.primal.is_finite() && r.mu.is_finite()) {
                status = QpStatus::NumericalError;
                break;
            }
            if r.dual <= s.tol * r.dual_scale && r.primal <= s.tol * r.primal_scale && r.mu <= s.tol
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
            let m: usize = self.w.iter().map(|w| w.count()).sum();
            let alpha = if m == 0 {
                // Pure equality-constrained LQ: one full Newton step is exact.
                self.solve_step(qp, false, 0.0);
                1.0
            } else {
                // Predictor.
                self.solve_step(qp, false, 0.0);
                let a_aff = self.w.iter().fold(1.0, |a, w| w.max_step(a));
                let mu_aff = self.w.iter().map(|w| w.tz_at(a_aff)).sum::<f64>() / m as f64;
                let sigma = (mu_aff / r.mu).clamp(0.0, 1.0).powi(3);
                for w in self.w.iter_mut() {
                    w.save_cc();
                }
                // Corrector (same factorisation).
                self.solve_step(qp, true, sigma * r.mu);
                let a_max = self
                    .w
                    .iter()
                    .fold(1.0 / s.step_fraction, |a, w| w.max_step(a));
                (s.step_fraction * a_max).min(1.0)
            };
            for w in self.w.iter_mut() {
                w.advance(alpha);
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
