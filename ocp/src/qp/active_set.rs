//! A structure-exploiting primal active-set solver for the OCP-QP, warm-started from a working
//! set: every iteration solves the equality-constrained LQ problem of the current working set
//! with one Riccati recursion, so a tick whose working set did not change costs one
//! factorisation and one forward/backward sweep (and, after [`QpSolver::prepare`], only the
//! forward sweep).
//!
//! # Why an active set
//! An interior-point method cannot use a warm start well: its iterates must stay central, so
//! each solve costs 10-15 Newton steps however close the previous solution is. In the LTV-MPC
//! the QP of one tick differs from the previous one by one tick of shift and a new `x0`, and
//! its optimal working set (inputs at `+-Vsat`, theta at its soft bound) is almost always the
//! previous one shifted, which the nominal trajectory already encodes (deviations 0, bounds
//! `-Vsat - ubar` exactly 0 where the nominal is saturated). Starting there, the first
//! equality-constrained solve is usually optimal.
//!
//! # Formulation
//! Each state component's soft bounds are *hinges*: `l1 s + l2/2 s^2` with `s = max(0,
//! sgn (x_i - b))`. The penalty is convex piecewise quadratic; each hinge is in one of three
//! pieces: `Inactive` (`s < 0`: no term), `Violated` (`s > 0`: `Q_ii += l2`, `q_i += sgn l1 -
//! l2 b`), or `Kink` (`x_i = b` as an equality with multiplier `nu`, optimal for `0 <= nu <=
//! l1`, the subgradient of the hinge). Hard state bounds are hinges with the exact-penalty
//! weight `hard_penalty` and `l2 = 0` (an elastic formulation, so every start point is
//! admissible); if the optimum of the penalised problem still violates a hard bound, the QP is
//! reported `Infeasible` (either it is, or its multipliers exceed `hard_penalty`). Hard input
//! bounds are the working set proper: an input component at its bound is fixed and eliminated
//! from that stage of the Riccati recursion (a masked `NU x NU` block, general `NU`).
//!
//! # One iteration
//! 1. Riccati factorisation for the fixed inputs and the Hessian of the violated pieces (only
//!    when they changed: kinks do not change it).
//! 2. Backward vector sweep and forward sweep give the solution without the kink equalities.
//! 3. Kinks: their multipliers solve `M nu = sgn (x_free - b)` with the Schur complement
//!    `M = E H^-1 E'` built column by column from one homogeneous sweep per kink (on the fixed
//!    factorisation, cached until it changes); a second sweep with the `nu` terms gives the
//!    target point, its costates `lam_k = P_k x_k + p_k` and input gradients.
//! 4. Working-set update, in two phases:
//!    - *primal-dual* (the first `pdas_iter` iterations): every constraint the target violates
//!      joins the working set (an input beyond its bound is fixed there; a hinge that crossed
//!      its kink goes to the kink, or to its far piece when `nu + s` leaves `[0, l1]`), every
//!      constraint with a wrong multiplier sign leaves (inputs: the sign of `dL/du`; kinks:
//!      `0 <= nu <= l1`), all at once. No consistent point is needed, and from the nominal's
//!      working set this usually ends after one or two targets. If nothing changes, the target
//!      is optimal.
//!    - *primal* (if the primal-dual phase did not converge; it can cycle): a consistent start
//!      is built from the last target (inputs clipped onto their bounds, states simulated), then
//!      the classic primal method: the first inactive constraint the step towards the target
//!      would cross blocks and joins; with no blocking the target is accepted and the worst
//!      wrong-signed constraint leaves. Each step is in the null space of the dynamics and the
//!      working set, so a blocking constraint is independent of it, and the objective decreases
//!      (finite termination without degeneracy; `max_iter` caps it).
//!
//! A working-set change at stage `k` refactorises stages `k..0` only (the recursion runs
//! backward, the later `P_k` stay valid).
//!
//! # Start
//! The warm `x, u` (or zeros) with the inputs clipped to their bounds: inputs at a bound and
//! hinges at their kink (within `tol`) form the start working set, the other hinges start in
//! the piece of their side. In the LTV-MPC the zero start is the nominal, whose saturated
//! inputs sit exactly on their bounds: the previous working set, shifted.
//!
//! # Cost
//! A solve costs O(changes of the working set) factorisations. That is what makes it the
//! real-time solver (the nominal predicts the working set, so most MPC ticks need one target:
//! about 6 us at N = 50 after `prepare`) and what limits it as a cold solver (hundreds of
//! changes on the FHOCP's 20 ms QPs from a zero start: there the IPM is faster).
//!
//! # Verification
//! `Solved` only after an independent check of the KKT conditions on the QP data: dynamics
//! and `x_0`, input bounds, stationarity in `x` and in the free inputs, signs of the bound
//! multipliers, hinge pieces consistent with the point, kink multipliers in `[0, l1]`.
//! Anything else is a typed non-`Solved` status for the caller's fall-back (the LTV-MPC tries
//! the IPM, then Clarabel): `MaxIterations`, `TimeLimit`, `NumericalError` (a singular block,
//! more simultaneous kinks than `max_kinks`, or a failed verification). A kink that is
//! dependent on the others and the fixed inputs (a state no free input reaches) leaves the
//! Schur complement for the piece of its side instead.
//!
//! # Allocation
//! All workspace (stages, hinges, kink Schur matrix) is sized in [`RiccatiActiveSet::new`];
//! `solve` and `prepare` do not allocate for that horizon.

use super::kernel::{self, StageFactor, StageLq};
use super::{OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, SoftBounds};
use nalgebra::{SMatrix, SVector};
use std::time::{Duration, Instant};

/// Errors in [`ActiveSetSettings`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActiveSetSettingsError {
    /// The tolerance is not finite or not in (0, 1e-3].
    #[error("tolerance must be finite and in (0, 1e-3], got {0}")]
    Tolerance(f64),
    /// `max_iter` is 0.
    #[error("max_iter must be at least 1")]
    MaxIter,
    /// `max_kinks` is outside 1..=256.
    #[error("max_kinks must be in 1..=256, got {0}")]
    MaxKinks(usize),
    /// The hard-bound penalty is not finite or below 1.
    #[error("hard-bound penalty must be finite and >= 1, got {0}")]
    HardPenalty(f64),
    /// The start snap is not finite or not in [0, 1e-2].
    #[error("start snap must be finite and in [0, 1e-2], got {0}")]
    StartSnap(f64),
}

/// Settings of [`RiccatiActiveSet`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveSetSettings {
    /// Relative tolerance of the KKT verification (and the kink / bound snapping of the start).
    pub tol: f64,
    /// Equality-constrained solves at most.
    pub max_iter: usize,
    /// Stop with `TimeLimit` when a solve exceeds this (checked once per iteration).
    pub time_limit: Option<Duration>,
    /// Most state equalities (hinges at their kink) handled at once by the Schur complement.
    pub max_kinks: usize,
    /// Exact-penalty weight of the elastic hard state bounds.
    pub hard_penalty: f64,
    /// Primal-dual (several changes per iteration) steps before the primal method takes
    /// over; 0 = primal from the start.
    pub pdas_iter: usize,
    /// Relative distance within which a start input counts as at its bound (and is moved onto
    /// it) and a start state as at a kink. Looser than `tol` on purpose: a start that came
    /// from another solver (the IPM stops ~1e-8 inside its bounds) keeps its working set;
    /// the start is only a guess, the verification judges the end.
    pub start_snap: f64,
}

impl Default for ActiveSetSettings {
    fn default() -> Self {
        Self {
            tol: 1e-9,
            max_iter: 2000,
            time_limit: None,
            max_kinks: 32,
            hard_penalty: 1e8,
            pdas_iter: 4,
            start_snap: 1e-6,
        }
    }
}

impl ActiveSetSettings {
    /// Check every setting's range.
    pub fn validate(&self) -> Result<(), ActiveSetSettingsError> {
        if !(self.tol.is_finite() && self.tol > 0.0 && self.tol <= 1e-3) {
            return Err(ActiveSetSettingsError::Tolerance(self.tol));
        }
        if self.max_iter == 0 {
            return Err(ActiveSetSettingsError::MaxIter);
        }
        if self.max_kinks == 0 || self.max_kinks > 256 {
            return Err(ActiveSetSettingsError::MaxKinks(self.max_kinks));
        }
        if !(self.hard_penalty.is_finite() && self.hard_penalty >= 1.0) {
            return Err(ActiveSetSettingsError::HardPenalty(self.hard_penalty));
        }
        if !(self.start_snap.is_finite() && (0.0..=1e-2).contains(&self.start_snap)) {
            return Err(ActiveSetSettingsError::StartSnap(self.start_snap));
        }
        Ok(())
    }
}

/// Working-set state of one input component.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum UState {
    Free,
    Lo,
    Hi,
}

/// Piece of one hinge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum HState {
    Inactive,
    Violated,
    Kink,
}

/// One hinge `l1 s + l2/2 s^2`, `s = max(0, sgn (x_{k,i} - b))`.
#[derive(Debug, Clone, Copy)]
struct Hinge {
    k: usize,
    i: usize,
    sgn: f64,
    b: f64,
    l1: f64,
    l2: f64,
    hard: bool,
    state: HState,
    /// Kink multiplier (valid while `state == Kink`).
    nu: f64,
}

impl Hinge {
    #[inline(always)]
    fn s(&self, x: f64) -> f64 {
        self.sgn * (x - self.b)
    }
}

/// Per-stage workspace.
#[derive(Debug, Clone)]
struct Work<const NX: usize, const NU: usize> {
    /// Current point.
    x: SVector<f64, NX>,
    u: SVector<f64, NU>,
    /// Target (solution of the equality-constrained problem of the working set).
    xt: SVector<f64, NX>,
    ut: SVector<f64, NU>,
    lamt: SVector<f64, NX>,
    /// Input working set and the bounds.
    us: [UState; NU],
    u_lo: SVector<f64, NU>,
    u_hi: SVector<f64, NU>,
    /// Fixed-input values (0 on free components).
    ubar: SVector<f64, NU>,
    /// Effective data of the reduced problem.
    qh: SMatrix<f64, NX, NX>,
    qv: SVector<f64, NX>,
    rv: SVector<f64, NU>,
    c: SVector<f64, NX>,
    /// Kink terms `sum sgn nu e_i` of this stage.
    gnu: SVector<f64, NX>,
    /// Hinge range.
    h0: usize,
    h1: usize,
    /// Riccati: `P`, `p`, gain, feedforward, `Ke`, factor of the (masked) `Re`.
    f: StageFactor<NX, NU>,
    p_vec: SVector<f64, NX>,
    kff: SVector<f64, NU>,
    /// Homogeneous response (one kink): costate-to-go and state.
    pr: SVector<f64, NX>,
    kr: SVector<f64, NU>,
    xr: SVector<f64, NX>,
}

impl<const NX: usize, const NU: usize> Work<NX, NU> {
    fn new() -> Self {
        Self {
            x: SVector::zeros(),
            u: SVector::zeros(),
            xt: SVector::zeros(),
            ut: SVector::zeros(),
            lamt: SVector::zeros(),
            us: [UState::Free; NU],
            u_lo: SVector::zeros(),
            u_hi: SVector::zeros(),
            ubar: SVector::zeros(),
            qh: SMatrix::zeros(),
            qv: SVector::zeros(),
            rv: SVector::zeros(),
            c: SVector::zeros(),
            gnu: SVector::zeros(),
            h0: 0,
            h1: 0,
            f: StageFactor::new(),
            p_vec: SVector::zeros(),
            kff: SVector::zeros(),
            pr: SVector::zeros(),
            kr: SVector::zeros(),
            xr: SVector::zeros(),
        }
    }

    /// `Re^{-1} rhs` on the free components (zero on the fixed ones).
    #[inline(always)]
    fn re_solve(&self, rhs: &SVector<f64, NU>) -> SVector<f64, NU> {
        let mut v = *rhs;
        for j in 0..NU {
            if self.us[j] != UState::Free {
                v[j] = 0.0;
            }
        }
        self.f.re.solve(&v)
    }

    fn any_free(&self) -> bool {
        self.us.contains(&UState::Free)
    }
}

/// The primal active-set OCP-QP solver (see the module documentation).
#[derive(Debug, Clone)]
pub struct RiccatiActiveSet<const NX: usize, const NU: usize> {
    settings: ActiveSetSettings,
    w: Vec<Work<NX, NU>>,
    hinges: Vec<Hinge>,
    /// Hinges at their kink, in Schur-matrix order.
    kinks: Vec<usize>,
    /// Schur complement `M` (row-major, `max_kinks^2`), its Cholesky factor, scratch vectors.
    m: Vec<f64>,
    lfac: Vec<f64>,
    rhs: Vec<f64>,
    /// Stages whose factorisation is stale: `P_k, K_k` for `k < dirty` must be recomputed
    /// (0 = valid; a change at stage `k` invalidates `k` and every earlier stage, the later
    /// ones stay: the recursion runs backward).
    dirty: usize,
    /// `prepare` ran and its state (start point, factorisation, Schur matrix) awaits `solve`.
    prepared: bool,
    /// Relative stationarity residual of the last verification (reported in `QpInfo`).
    verified_dual: Option<f64>,
    /// Size of `M` currently valid (kinks whose columns are built on the current factorisation).
    m_built: usize,
}

impl<const NX: usize, const NU: usize> RiccatiActiveSet<NX, NU> {
    /// Workspace for horizon `n`, default settings.
    pub fn new(n: usize) -> Self {
        Self::alloc(n, ActiveSetSettings::default())
    }

    /// Workspace for horizon `n` with the given settings (checked).
    pub fn with_settings(
        n: usize,
        settings: ActiveSetSettings,
    ) -> Result<Self, ActiveSetSettingsError> {
        settings.validate()?;
        Ok(Self::alloc(n, settings))
    }

    fn alloc(n: usize, settings: ActiveSetSettings) -> Self {
        let mk = settings.max_kinks;
        Self {
            settings,
            w: vec![Work::new(); n + 1],
            hinges: Vec::with_capacity((n + 1) * NX * 4),
            kinks: Vec::with_capacity(mk),
            m: vec![0.0; mk * mk],
            lfac: vec![0.0; mk * mk],
            rhs: vec![0.0; mk],
            dirty: usize::MAX,
            prepared: false,
            verified_dual: None,
            m_built: 0,
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &ActiveSetSettings {
        &self.settings
    }

    /// Change the time limit (allocation-free; the rest of the settings stay).
    pub fn set_time_limit(&mut self, limit: Option<Duration>) {
        self.settings.time_limit = limit;
    }

    /// The horizon the workspace is sized for.
    pub fn horizon(&self) -> usize {
        self.w.len() - 1
    }

    /// Load the QP's bounds and hinges, the start point and its working set. Returns false
    /// when a bound pair is empty (`lo > hi`), which no point satisfies.
    fn load(&mut self, qp: &OcpQp<NX, NU>, warm: Option<&OcpSolution<NX, NU>>) -> bool {
        let n = qp.horizon();
        let snap = self.settings.start_snap;
        let hp = self.settings.hard_penalty;
        self.hinges.clear();
        self.kinks.clear();
        self.m_built = 0;
        self.dirty = usize::MAX;
        let mut ok = true;
        for k in 0..=n {
            let w = &mut self.w[k];
            match warm {
                Some(ws) => {
                    w.x = ws.x[k];
                    w.u = if k < n { ws.u[k] } else { SVector::zeros() };
                }
                None => {
                    w.x = SVector::zeros();
                    w.u = SVector::zeros();
                }
            }
            if k == 0 {
                w.x = qp.x0;
            }
            w.gnu = SVector::zeros();
            w.h0 = self.hinges.len();
            if k < n {
                let st = &qp.stages[k];
                w.u_lo = st.u_lo;
                w.u_hi = st.u_hi;
                for j in 0..NU {
                    let (lo, hi) = (st.u_lo[j], st.u_hi[j]);
                    if lo.is_nan() || hi.is_nan() || lo > hi {
                        ok = false;
                        w.us[j] = UState::Free;
                        w.u[j] = 0.0;
                        continue;
                    }
                    let u0 = if w.u[j].is_finite() { w.u[j] } else { 0.0 };
                    let mut u = u0.clamp(lo, hi);
                    if !u.is_finite() {
                        // both bounds infinite on the same side cannot happen with lo <= hi
                        u = 0.0;
                    }
                    w.us[j] = if lo.is_finite() && (u - lo).abs() <= snap * (1.0 + lo.abs()) {
                        u = lo;
                        UState::Lo
                    } else if hi.is_finite() && (u - hi).abs() <= snap * (1.0 + hi.abs()) {
                        u = hi;
                        UState::Hi
                    } else {
                        UState::Free
                    };
                    w.u[j] = u;
                }
            } else {
                w.us = [UState::Free; NU];
                w.u = SVector::zeros();
            }
            if k == 0 || n == 0 {
                w.h1 = self.hinges.len();
                continue;
            }
            let (x_lo, x_hi, soft): (_, _, &SoftBounds<NX>) = if k < n {
                let st = &qp.stages[k];
                (st.x_lo, st.x_hi, &st.soft)
            } else {
                (qp.terminal.x_lo, qp.terminal.x_hi, &qp.terminal.soft)
            };
            for i in 0..NX {
                if x_lo[i] > x_hi[i] {
                    ok = false;
                }
                let mut push = |sgn: f64, b: f64, l1: f64, l2: f64, hard: bool| {
                    self.hinges.push(Hinge {
                        k,
                        i,
                        sgn,
                        b,
                        l1,
                        l2,
                        hard,
                        state: HState::Inactive,
                        nu: 0.0,
                    })
                };
                if x_lo[i].is_finite() {
                    push(-1.0, x_lo[i], hp, 0.0, true);
                }
                if x_hi[i].is_finite() {
                    push(1.0, x_hi[i], hp, 0.0, true);
                }
                if soft.active(i) {
                    if soft.lo[i].is_finite() {
                        push(-1.0, soft.lo[i], soft.l1[i], soft.l2[i], false);
                    }
                    if soft.hi[i].is_finite() {
                        push(1.0, soft.hi[i], soft.l1[i], soft.l2[i], false);
                    }
                }
            }
            w.h1 = self.hinges.len();
            for h in self.hinges[w.h0..w.h1].iter_mut() {
                let s = h.s(w.x[h.i]);
                h.state = if s.abs() <= snap * (1.0 + h.b.abs()) {
                    HState::Kink
                } else if s > 0.0 {
                    HState::Violated
                } else {
                    HState::Inactive
                };
            }
        }
        // Two hinges of one component at their kinks (equal bounds) would be a dependent pair:
        // keep only the first at the kink.
        for idx in 0..self.hinges.len() {
            if self.hinges[idx].state == HState::Kink {
                if self.kinks.len() == self.settings.max_kinks
                    || self.kinks.iter().any(|&j| {
                        self.hinges[j].k == self.hinges[idx].k
                            && self.hinges[j].i == self.hinges[idx].i
                    })
                {
                    let h = &mut self.hinges[idx];
                    h.state = HState::Inactive;
                    // a point on the boundary of its inactive piece is consistent
                } else {
                    self.kinks.push(idx);
                }
            }
        }
        ok
    }

    /// Effective stage data for the current working set (fixed inputs substituted, violated
    /// pieces added). Returns the Hessian part separately so the caller can tell whether the
    /// factorisation must be redone (it is redone for the stages marked `dirty`).
    fn effective(&mut self, qp: &OcpQp<NX, NU>) {
        let n = qp.horizon();
        for k in 0..=n {
            let w = &mut self.w[k];
            let mut ubar = SVector::<f64, NU>::zeros();
            for j in 0..NU {
                ubar[j] = match w.us[j] {
                    UState::Free => 0.0,
                    UState::Lo => w.u_lo[j],
                    UState::Hi => w.u_hi[j],
                };
            }
            w.ubar = ubar;
            let (mut qh, mut qv) = if k < n {
                let st = &qp.stages[k];
                let qh = (st.q + st.q.transpose()) * 0.5;
                let rs = (st.r + st.r.transpose()) * 0.5;
                w.rv = st.rv + rs * ubar;
                w.c = st.c + st.b * ubar;
                (qh, st.qv + st.s.transpose() * ubar)
            } else {
                w.rv = SVector::zeros();
                w.c = SVector::zeros();
                (
                    (qp.terminal.q + qp.terminal.q.transpose()) * 0.5,
                    qp.terminal.qv,
                )
            };
            for h in &self.hinges[w.h0..w.h1] {
                if h.state == HState::Violated {
                    qh[(h.i, h.i)] += h.l2;
                    qv[h.i] += h.sgn * h.l1 - h.l2 * h.b;
                }
            }
            w.qh = qh;
            w.qv = qv;
        }
    }

    /// Backward matrix recursion for the current working set, from stage `from` (clamped to
    /// N) down to 0; the later stages are kept. False when a pivot is not positive (the
    /// reduced problem is not strictly convex on the free inputs).
    fn factorise(&mut self, qp: &OcpQp<NX, NU>, from: usize) -> bool {
        let n = qp.horizon();
        if from >= n {
            self.w[n].f.p = self.w[n].qh;
        }
        for k in (0..from.saturating_add(1).min(n)).rev() {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let st = &qp.stages[k];
            let rs = (st.r + st.r.transpose()) * 0.5;
            let lq = StageLq {
                a: &st.a,
                b: &st.b,
                s: &st.s,
                q: &w.qh,
                r: &rs,
            };
            let free = w.any_free();
            let us = &w.us;
            // A fixed input leaves the elimination: its row and column of `Re` become the
            // identity's, its row of `Ke` zero (so its gain and feedforward are zero).
            let eliminate = |re: &mut SMatrix<f64, NU, NU>,
                             ke: &mut SMatrix<f64, NU, NX>,
                             f: &mut kernel::ReFactor<NU>| {
                for j in 0..NU {
                    if us[j] != UState::Free {
                        for c in 0..NU {
                            re[(j, c)] = 0.0;
                            re[(c, j)] = 0.0;
                        }
                        re[(j, j)] = 1.0;
                        for c in 0..NX {
                            ke[(j, c)] = 0.0;
                        }
                    }
                }
                f.factor(re)
            };
            if !w.f.backward(&tail[0].f.p, lq, free, eliminate, None) {
                return false;
            }
        }
        true
    }

    /// Backward vector sweep (with the kink terms `gnu`) and forward sweep from `x0`: writes
    /// the target `xt, ut, lamt`.
    fn sweep(&mut self, qp: &OcpQp<NX, NU>) {
        self.backward(qp);
        self.forward(qp);
    }

    /// Backward vector sweep (independent of `x0`).
    fn backward(&mut self, qp: &OcpQp<NX, NU>) {
        let n = qp.horizon();
        {
            let w = &mut self.w[n];
            w.p_vec = w.qv + w.gnu;
        }
        for k in (0..n).rev() {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let nx = &tail[0];
            let st = &qp.stages[k];
            let (kff, p_vec) = w.f.backward_vec(
                &nx.f.p,
                &nx.p_vec,
                &st.a,
                &st.b,
                &w.c,
                w.qv + w.gnu,
                w.rv,
                |v| w.re_solve(v),
            );
            w.p_vec = p_vec;
            w.kff = kff;
        }
    }

    /// Forward sweep of the current vector recursion from `x0`.
    fn forward(&mut self, qp: &OcpQp<NX, NU>) {
        let n = qp.horizon();
        self.w[0].xt = qp.x0;
        for k in 0..n {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let st = &qp.stages[k];
            let (v, lamt, xt_next) =
                kernel::forward(&w.f.k, &w.kff, &w.f.p, &w.p_vec, &st.a, &st.b, &w.c, &w.xt);
            w.ut = w.ubar + v;
            w.lamt = lamt;
            tail[0].xt = xt_next;
        }
        let w = &mut self.w[n];
        w.ut = SVector::zeros();
        w.lamt = w.f.p * w.xt + w.p_vec;
    }

    /// Column `j` of the Schur matrix: the homogeneous response to a unit kink force
    /// `sgn e_i` at stage `k` of kink `j`, read at every kink (`M_lj = -sgn_l x_{k_l, i_l}`).
    fn build_column(&mut self, qp: &OcpQp<NX, NU>, j: usize) {
        let hj = self.hinges[self.kinks[j]];
        let mk = self.settings.max_kinks;
        let kj = hj.k;
        for k in 0..=kj {
            self.w[k].pr = SVector::zeros();
            self.w[k].kr = SVector::zeros();
        }
        self.w[kj].pr[hj.i] = hj.sgn;
        for k in (0..kj).rev() {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let h = tail[0].pr;
            let st = &qp.stages[k];
            let kr = -w.re_solve(&(st.b.transpose() * h));
            w.pr = st.a.transpose() * h + w.f.ke.transpose() * kr;
            w.kr = kr;
        }
        let kmax = self
            .kinks
            .iter()
            .map(|&h| self.hinges[h].k)
            .max()
            .unwrap_or(0);
        self.w[0].xr = SVector::zeros();
        for k in 0..kmax {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            let st = &qp.stages[k];
            let v = w.f.k * w.xr + if k < kj { w.kr } else { SVector::zeros() };
            tail[0].xr = st.a * w.xr + st.b * v;
        }
        for (l, &hl) in self.kinks.iter().enumerate() {
            let h = &self.hinges[hl];
            let v = -h.sgn * self.w[h.k].xr[h.i];
            self.m[l * mk + j] = v;
            self.m[j * mk + l] = v;
        }
    }

    /// Cholesky of the leading `m x m` block of `M` into `lfac`. False if not positive
    /// definite (a dependent kink set, e.g. a kink that no free input reaches).
    fn factor_schur(&mut self) -> Result<(), usize> {
        let m = self.kinks.len();
        let mk = self.settings.max_kinks;
        let mut dmax: f64 = 0.0;
        for i in 0..m {
            dmax = dmax.max(self.m[i * mk + i].abs());
        }
        for i in 0..m {
            for j in 0..=i {
                let mut s = self.m[i * mk + j];
                for p in 0..j {
                    s -= self.lfac[i * mk + p] * self.lfac[j * mk + p];
                }
                if i == j {
                    if s.is_nan() || s <= 1e-11 * dmax {
                        return Err(i);
                    }
                    self.lfac[i * mk + i] = s.sqrt();
                } else {
                    self.lfac[i * mk + j] = s / self.lfac[j * mk + j];
                }
            }
        }
        Ok(())
    }

    /// Solve `M nu = rhs` in place in `rhs` with the factor.
    fn solve_schur(&mut self) {
        let m = self.kinks.len();
        let mk = self.settings.max_kinks;
        for i in 0..m {
            let mut s = self.rhs[i];
            for p in 0..i {
                s -= self.lfac[i * mk + p] * self.rhs[p];
            }
            self.rhs[i] = s / self.lfac[i * mk + i];
        }
        for i in (0..m).rev() {
            let mut s = self.rhs[i];
            for p in i + 1..m {
                s -= self.lfac[p * mk + i] * self.rhs[p];
            }
            self.rhs[i] = s / self.lfac[i * mk + i];
        }
    }

    /// The factorisation-dependent part of an iteration: effective data, factorisation (if
    /// stale), Schur columns of new kinks and the free backward sweep are all independent of
    /// `x0`. Returns a status on failure.
    fn setup(&mut self, qp: &OcpQp<NX, NU>) -> Result<(), QpStatus> {
        self.effective(qp);
        if self.dirty > 0 {
            if !self.factorise(qp, self.dirty - 1) {
                return Err(QpStatus::NumericalError);
            }
            self.dirty = 0;
            self.m_built = 0;
        }
        while self.m_built < self.kinks.len() {
            let j = self.m_built;
            self.build_column(qp, j);
            self.m_built += 1;
        }
        // A kink dependent on the others and the fixed inputs (e.g. a state that no free
        // input reaches) leaves the set, to the piece of its side at the last target: its
        // hinge is then priced by its penalty instead.
        while !self.kinks.is_empty() {
            match self.factor_schur() {
                Ok(()) => break,
                Err(l) => {
                    let idx = self.kinks[l];
                    let h = self.hinges[idx];
                    let s = h.s(self.w[h.k].xt[h.i]);
                    let new = if s > 0.0 {
                        HState::Violated
                    } else {
                        HState::Inactive
                    };
                    if new == HState::Violated && h.l2 != 0.0 {
                        // the Hessian changes: refactorise and rebuild every column
                        self.hinges[idx].state = new;
                        self.drop_kink(l);
                        self.effective(qp);
                        if !self.factorise(qp, usize::MAX) {
                            return Err(QpStatus::NumericalError);
                        }
                        self.m_built = 0;
                        while self.m_built < self.kinks.len() {
                            let j = self.m_built;
                            self.build_column(qp, j);
                            self.m_built += 1;
                        }
                    } else {
                        self.hinges[idx].state = new;
                        self.drop_kink(l);
                        self.effective(qp);
                    }
                }
            }
        }
        for w in self.w.iter_mut() {
            w.gnu = SVector::zeros();
        }
        Ok(())
    }

    /// The target of the current working set: free sweep, then kink multipliers and the
    /// second sweep with them. With `prepared`, the free backward sweep already ran.
    fn target(&mut self, qp: &OcpQp<NX, NU>, prepared: bool) {
        if !prepared {
            self.backward(qp);
        }
        self.forward(qp);
        if self.kinks.is_empty() {
            return;
        }
        for (l, &hl) in self.kinks.iter().enumerate() {
            let h = &self.hinges[hl];
            self.rhs[l] = h.sgn * (self.w[h.k].xt[h.i] - h.b);
        }
        self.solve_schur();
        for (l, &hl) in self.kinks.iter().enumerate() {
            let h = &mut self.hinges[hl];
            h.nu = self.rhs[l];
            self.w[h.k].gnu[h.i] += h.sgn * h.nu;
        }
        self.sweep(qp);
        for w in self.w.iter_mut() {
            w.gnu = SVector::zeros();
        }
    }

    /// Remove kink `l` from the Schur order (swap with the last; `M` rows/columns follow).
    /// Called only when every column is built on the current factorisation.
    fn drop_kink(&mut self, l: usize) {
        let mk = self.settings.max_kinks;
        let last = self.kinks.len() - 1;
        debug_assert_eq!(self.m_built, self.kinks.len());
        if l != last {
            for p in 0..=last {
                self.m.swap(l * mk + p, last * mk + p);
            }
            for p in 0..=last {
                self.m.swap(p * mk + l, p * mk + last);
            }
        }
        self.kinks.swap_remove(l);
        self.m_built = self.kinks.len();
    }

    /// Step from the current point towards the target: the largest `alpha <= 1` keeping every
    /// inactive constraint satisfied, and the constraint that blocks (input `(k, j, state)`
    /// or hinge index).
    fn ratio_test(&self, qp: &OcpQp<NX, NU>) -> (f64, Option<Block>) {
        let n = qp.horizon();
        let mut alpha = 1.0;
        let mut block = None;
        for k in 0..n {
            let w = &self.w[k];
            for j in 0..NU {
                if w.us[j] != UState::Free {
                    continue;
                }
                let (u, ut) = (w.u[j], w.ut[j]);
                let d = ut - u;
                if ut > w.u_hi[j] && d > 0.0 {
                    let a = ((w.u_hi[j] - u) / d).max(0.0);
                    if a < alpha {
                        alpha = a;
                        block = Some(Block::Input(k, j, UState::Hi));
                    }
                } else if ut < w.u_lo[j] && d < 0.0 {
                    let a = ((w.u_lo[j] - u) / d).max(0.0);
                    if a < alpha {
                        alpha = a;
                        block = Some(Block::Input(k, j, UState::Lo));
                    }
                }
            }
        }
        for (idx, h) in self.hinges.iter().enumerate() {
            let w = &self.w[h.k];
            let (s0, s1) = (h.s(w.x[h.i]), h.s(w.xt[h.i]));
            let a = match h.state {
                HState::Inactive if s1 > 0.0 => (-s0 / (s1 - s0)).clamp(0.0, 1.0),
                HState::Violated if s1 < 0.0 => (s0 / (s0 - s1)).clamp(0.0, 1.0),
                _ => continue,
            };
            if a < alpha {
                alpha = a;
                block = Some(Block::Hinge(idx));
            }
        }
        (alpha, block)
    }

    /// Independent KKT check of the accepted point (`x, u` with costates `lamt` and kink
    /// multipliers). Returns (stationarity, primal) residuals relative to their scales.
    fn verify(&self, qp: &OcpQp<NX, NU>) -> (bool, f64, f64) {
        let n = qp.horizon();
        let tol = (self.settings.tol * 1e3).min(1e-6);
        let mut dual: f64 = 0.0;
        let mut primal: f64 = (self.w[0].x - qp.x0).amax();
        let mut ds: f64 = 1.0;
        let mut ps: f64 = 1.0f64.max(qp.x0.amax());
        let mut signs_ok = true;
        for k in 0..=n {
            let w = &self.w[k];
            ps = ps.max(w.x.amax()).max(w.u.amax());
            ds = ds.max(w.lamt.amax());
            let mut gx = if k < n {
                let st = &qp.stages[k];
                let lam1 = self.w[k + 1].lamt;
                let gu = (st.r + st.r.transpose()) * 0.5 * w.u
                    + st.s * w.x
                    + st.rv
                    + st.b.transpose() * lam1;
                ds = ds.max(gu.amax()).max(st.rv.amax());
                for j in 0..NU {
                    match w.us[j] {
                        UState::Free => dual = dual.max(gu[j].abs()),
                        UState::Lo => signs_ok &= gu[j] >= -tol * ds,
                        UState::Hi => signs_ok &= gu[j] <= tol * ds,
                    }
                    primal = primal.max(w.u[j] - w.u_hi[j]).max(w.u_lo[j] - w.u[j]);
                }
                let d = st.a * w.x + st.b * w.u + st.c - self.w[k + 1].x;
                primal = primal.max(d.amax());
                ps = ps.max(st.c.amax());
                (st.q + st.q.transpose()) * 0.5 * w.x
                    + st.s.transpose() * w.u
                    + st.qv
                    + st.a.transpose() * lam1
                    - w.lamt
            } else {
                (qp.terminal.q + qp.terminal.q.transpose()) * 0.5 * w.x + qp.terminal.qv - w.lamt
            };
            for h in &self.hinges[w.h0..w.h1] {
                let s = h.s(w.x[h.i]);
                let stol = tol * (1.0 + h.b.abs());
                match h.state {
                    HState::Inactive => primal = primal.max(s),
                    HState::Violated => {
                        primal = primal.max(-s);
                        gx[h.i] += h.sgn * h.l1 + h.l2 * (w.x[h.i] - h.b);
                        if h.hard && s > stol {
                            // the elastic hard bound is violated at the optimum
                            primal = f64::INFINITY;
                        }
                    }
                    HState::Kink => {
                        primal = primal.max(s.abs());
                        gx[h.i] += h.sgn * h.nu;
                        signs_ok &= h.nu >= -tol * ds && h.nu <= h.l1 + tol * ds;
                    }
                }
            }
            dual = dual.max(gx.amax());
        }
        let (rd, rp) = (dual / ds, primal / ps);
        (signs_ok && rd <= tol && rp <= tol, rd, rp)
    }

    /// True when the optimum of the elastic problem violates a hard state bound.
    fn hard_violated(&self) -> bool {
        let tol = (self.settings.tol * 1e3).min(1e-6);
        self.hinges.iter().any(|h| {
            h.hard
                && h.state == HState::Violated
                && h.s(self.w[h.k].x[h.i]) > tol * (1.0 + h.b.abs())
        })
    }

    /// The iterations from the loaded start point.
    fn iterate(&mut self, qp: &OcpQp<NX, NU>, t0: Instant, iterations: &mut usize) -> QpStatus {
        let s = self.settings;
        let n = qp.horizon();
        // The primal phase releases one constraint per step (the classic rule, finite
        // termination); several at once are the primal-dual phase's business.
        let single = true;
        // Phase 0: primal-dual active-set steps (every violated constraint joins, every wrong
        // multiplier leaves, all at once) from the start working set; they need no
        // consistent point and usually end in one or two steps from a warm start. If they do
        // not converge, a consistent point is built from the last target and the primal
        // method (one change per step, finite termination) finishes.
        let mut pdas_left = s.pdas_iter;
        let mut phase0 = true;
        loop {
            if *iterations >= s.max_iter {
                return QpStatus::MaxIterations;
            }
            if let Some(tl) = s.time_limit {
                if *iterations > 0 && t0.elapsed() >= tl {
                    return QpStatus::TimeLimit;
                }
            }
            let prepared = std::mem::replace(&mut self.prepared, false);
            if !prepared {
                if let Err(st) = self.setup(qp) {
                    return st;
                }
            }
            self.target(qp, prepared);
            *iterations += 1;
            if !self.w.iter().all(|w| w.xt.iter().all(|v| v.is_finite())) {
                return QpStatus::NumericalError;
            }
            if pdas_left > 0 {
                pdas_left -= 1;
                match self.pdas_update(qp) {
                    Pdas::Converged => {
                        for w in self.w.iter_mut() {
                            w.x = w.xt;
                            w.u = w.ut;
                        }
                        return self.finish(qp);
                    }
                    Pdas::Changed if pdas_left > 0 => continue,
                    Pdas::Changed => {
                        pdas_left = 0;
                        phase0 = false;
                        self.consistent_start(qp);
                        continue;
                    }
                }
            }
            if std::mem::replace(&mut phase0, false) && !self.consistent_target(qp) {
                self.consistent_start(qp);
                continue;
            }
            let (alpha, block) = self.ratio_test(qp);
            if let Some(b) = block {
                for w in self.w.iter_mut() {
                    w.x += (w.xt - w.x) * alpha;
                    for j in 0..NU {
                        if w.us[j] == UState::Free {
                            w.u[j] += (w.ut[j] - w.u[j]) * alpha;
                        }
                    }
                }
                match b {
                    Block::Input(k, j, st) => {
                        let w = &mut self.w[k];
                        w.us[j] = st;
                        w.u[j] = if st == UState::Hi {
                            w.u_hi[j]
                        } else {
                            w.u_lo[j]
                        };
                        self.dirty = self.dirty.max(k + 1);
                    }
                    Block::Hinge(idx) => {
                        let h = self.hinges[idx];
                        if self.kinks.len() == s.max_kinks
                            || self
                                .kinks
                                .iter()
                                .any(|&j| self.hinges[j].k == h.k && self.hinges[j].i == h.i)
                        {
                            return QpStatus::NumericalError;
                        }
                        if h.state == HState::Violated && h.l2 != 0.0 {
                            self.dirty = self.dirty.max(h.k + 1);
                        }
                        self.hinges[idx].state = HState::Kink;
                        self.w[h.k].x[h.i] = h.b;
                        self.kinks.push(idx);
                    }
                }
                continue;
            }
            // Unblocked: accept the target.
            for w in self.w.iter_mut() {
                w.x = w.xt;
                w.u = w.ut;
            }
            // Multipliers: release every wrong sign (after a degenerate step only the worst).
            let mut dscale: f64 = 1.0;
            for w in &self.w {
                dscale = dscale.max(w.lamt.amax());
            }
            let thr = s.tol * dscale;
            let mut worst = 0.0;
            let mut worst_at: Option<Block> = None;
            for k in 0..n {
                if self.w[k].us.iter().all(|u| *u == UState::Free) {
                    continue;
                }
                let st = &qp.stages[k];
                let w = &self.w[k];
                let gu = (st.r + st.r.transpose()) * 0.5 * w.u
                    + st.s * w.x
                    + st.rv
                    + st.b.transpose() * self.w[k + 1].lamt;
                for j in 0..NU {
                    let v = match self.w[k].us[j] {
                        UState::Free => continue,
                        UState::Lo => -gu[j],
                        UState::Hi => gu[j],
                    };
                    if v > thr {
                        if v > worst {
                            worst = v;
                            worst_at = Some(Block::Input(k, j, UState::Free));
                        }
                        if !single {
                            self.w[k].us[j] = UState::Free;
                            self.dirty = self.dirty.max(k + 1);
                        }
                    }
                }
            }
            for &idx in &self.kinks {
                let h = &self.hinges[idx];
                let v = if h.nu < 0.0 { -h.nu } else { h.nu - h.l1 };
                if v > thr && v > worst {
                    worst = v;
                    worst_at = Some(Block::Hinge(idx));
                }
            }
            let Some(at) = worst_at else {
                return self.finish(qp);
            };
            if single {
                match at {
                    Block::Input(k, j, _) => {
                        self.w[k].us[j] = UState::Free;
                        self.dirty = self.dirty.max(k + 1);
                    }
                    Block::Hinge(idx) => self.release_kink(idx),
                }
            } else {
                self.release_wrong_kinks(thr);
            }
        }
    }

    /// The verdict on an accepted optimal point of the working set.
    fn finish(&mut self, qp: &OcpQp<NX, NU>) -> QpStatus {
        let (ok, rd, _) = self.verify(qp);
        self.verified_dual = Some(rd);
        if !ok {
            QpStatus::NumericalError
        } else if self.hard_violated() {
            QpStatus::Infeasible
        } else {
            QpStatus::Solved
        }
    }

    /// `dL/du` at the target (for the multipliers of fixed inputs).
    #[inline]
    fn input_grad(&self, qp: &OcpQp<NX, NU>, k: usize) -> SVector<f64, NU> {
        let st = &qp.stages[k];
        let w = &self.w[k];
        (st.r + st.r.transpose()) * 0.5 * w.ut
            + st.s * w.xt
            + st.rv
            + st.b.transpose() * self.w[k + 1].lamt
    }

    /// One primal-dual active-set update from the target: violated constraints join the
    /// working set, wrong-signed ones leave.
    fn pdas_update(&mut self, qp: &OcpQp<NX, NU>) -> Pdas {
        let n = qp.horizon();
        let tol = self.settings.tol;
        let mut dscale: f64 = 1.0;
        for w in &self.w {
            dscale = dscale.max(w.lamt.amax());
        }
        let thr = tol * dscale;
        let mut changed = false;
        for k in 0..n {
            let gu = if self.w[k].us.iter().any(|u| *u != UState::Free) {
                self.input_grad(qp, k)
            } else {
                SVector::zeros()
            };
            let w = &mut self.w[k];
            for j in 0..NU {
                let (lo, hi, ut) = (w.u_lo[j], w.u_hi[j], w.ut[j]);
                let new = match w.us[j] {
                    UState::Free if ut > hi + tol * (1.0 + hi.abs()) => UState::Hi,
                    UState::Free if ut < lo - tol * (1.0 + lo.abs()) => UState::Lo,
                    UState::Lo if gu[j] < -thr => UState::Free,
                    UState::Hi if gu[j] > thr => UState::Free,
                    s => s,
                };
                if new != w.us[j] {
                    w.us[j] = new;
                    changed = true;
                    self.dirty = self.dirty.max(k + 1);
                }
            }
        }
        // Hinges: leave kinks with wrong multipliers, enter kinks where the target crossed.
        changed |= self.release_wrong_kinks(thr);
        // A hinge whose target crossed its kink: the primal-dual rule with unit weight,
        // `nu~ = nu + s` (`nu = 0` inactive, `l1` violated), gives the kink for
        // `0 <= nu~ <= l1` and the far piece otherwise.
        for idx in 0..self.hinges.len() {
            let h = self.hinges[idx];
            let s = h.s(self.w[h.k].xt[h.i]);
            let stol = tol * (1.0 + h.b.abs());
            let nu_t = match h.state {
                HState::Inactive if s > stol => s,
                HState::Violated if s < -stol => h.l1 + s,
                _ => continue,
            };
            let busy = self
                .kinks
                .iter()
                .any(|&j| self.hinges[j].k == h.k && self.hinges[j].i == h.i);
            let new = if nu_t < 0.0 {
                HState::Inactive
            } else if nu_t > h.l1 || busy || self.kinks.len() == self.settings.max_kinks {
                // (a component takes one kink at a time: its other hinge goes to its side)
                if s > 0.0 {
                    HState::Violated
                } else {
                    HState::Inactive
                }
            } else {
                HState::Kink
            };
            if (new == HState::Violated) != (h.state == HState::Violated) && h.l2 != 0.0 {
                self.dirty = self.dirty.max(h.k + 1);
            }
            self.hinges[idx].state = new;
            if new == HState::Kink {
                self.kinks.push(idx);
            }
            changed = true;
        }
        if changed {
            // (columns of the kept kinks stay valid while the factorisation does)
            Pdas::Changed
        } else {
            Pdas::Converged
        }
    }

    /// The target satisfies the inactive constraints of the working set (free inputs within
    /// their bounds, every hinge on the side of its piece), so it can be the current point.
    fn consistent_target(&self, qp: &OcpQp<NX, NU>) -> bool {
        let n = qp.horizon();
        let tol = self.settings.tol;
        for w in &self.w[..n] {
            for j in 0..NU {
                if w.us[j] == UState::Free
                    && (w.ut[j] > w.u_hi[j] + tol * (1.0 + w.u_hi[j].abs())
                        || w.ut[j] < w.u_lo[j] - tol * (1.0 + w.u_lo[j].abs()))
                {
                    return false;
                }
            }
        }
        self.hinges.iter().all(|h| {
            let s = h.s(self.w[h.k].xt[h.i]);
            let stol = tol * (1.0 + h.b.abs());
            match h.state {
                HState::Inactive => s <= stol,
                HState::Violated => s >= -stol,
                HState::Kink => true,
            }
        })
    }

    /// A start point that satisfies the dynamics and the working set: the target's inputs
    /// clipped to their bounds (clipped ones join the working set), states simulated from
    /// `x0`, kinks kept only where the simulated state is still at the kink, every other
    /// hinge in the piece of its side. From such a point the primal steps stay in the null
    /// space of the dynamics and the working set, so a blocking constraint is never
    /// dependent on it.
    fn consistent_start(&mut self, qp: &OcpQp<NX, NU>) {
        let n = qp.horizon();
        let tol = self.settings.tol;
        self.w[0].x = qp.x0;
        for k in 0..n {
            let (head, tail) = self.w.split_at_mut(k + 1);
            let w = &mut head[k];
            for j in 0..NU {
                match w.us[j] {
                    UState::Free => {
                        let u = w.ut[j];
                        if u >= w.u_hi[j] {
                            w.us[j] = UState::Hi;
                            w.u[j] = w.u_hi[j];
                            self.dirty = self.dirty.max(k + 1);
                        } else if u <= w.u_lo[j] {
                            w.us[j] = UState::Lo;
                            w.u[j] = w.u_lo[j];
                            self.dirty = self.dirty.max(k + 1);
                        } else {
                            w.u[j] = u;
                        }
                    }
                    UState::Lo => w.u[j] = w.u_lo[j],
                    UState::Hi => w.u[j] = w.u_hi[j],
                }
            }
            let st = &qp.stages[k];
            tail[0].x = st.a * w.x + st.b * w.u + st.c;
        }
        // Kinks still at their bound stay (their Schur columns are rebuilt), the rest go.
        let mut kept = 0;
        for l in 0..self.kinks.len() {
            let idx = self.kinks[l];
            let h = self.hinges[idx];
            if h.s(self.w[h.k].x[h.i]).abs() <= tol * (1.0 + h.b.abs()) {
                self.kinks[kept] = idx;
                kept += 1;
            } else {
                self.hinges[idx].state = HState::Inactive;
            }
        }
        self.kinks.truncate(kept);
        self.m_built = 0;
        for h in self.hinges.iter_mut() {
            if h.state == HState::Kink {
                continue;
            }
            let new = if h.s(self.w[h.k].x[h.i]) > 0.0 {
                HState::Violated
            } else {
                HState::Inactive
            };
            if new != h.state && h.l2 != 0.0 {
                self.dirty = self.dirty.max(h.k + 1);
            }
            h.state = new;
        }
    }

    /// Release every kink whose multiplier is outside `[0, l1]` by more than `thr`; true if
    /// any was.
    fn release_wrong_kinks(&mut self, thr: f64) -> bool {
        let mut released = false;
        let mut l = 0;
        while l < self.kinks.len() {
            let idx = self.kinks[l];
            let h = &self.hinges[idx];
            if h.nu < -thr || h.nu > h.l1 + thr {
                self.release_kink(idx);
                released = true;
            } else {
                l += 1;
            }
        }
        released
    }

    /// Move a kink with a wrong multiplier to the piece its sign points to.
    fn release_kink(&mut self, idx: usize) {
        let Some(l) = self.kinks.iter().position(|&j| j == idx) else {
            return;
        };
        let h = &mut self.hinges[idx];
        h.state = if h.nu < 0.0 {
            HState::Inactive
        } else {
            if h.l2 != 0.0 {
                self.dirty = self.dirty.max(h.k + 1);
            }
            HState::Violated
        };
        self.drop_kink(l);
    }

    fn write_solution(&self, qp: &OcpQp<NX, NU>, sol: &mut OcpSolution<NX, NU>) {
        kernel::write_solution(sol, qp.horizon(), |k| {
            let w = &self.w[k];
            (w.x, w.u, w.lamt)
        });
    }
}

/// Result of a primal-dual update.
enum Pdas {
    Converged,
    Changed,
}

/// The constraint that blocks a step.
#[derive(Debug, Clone, Copy)]
enum Block {
    Input(usize, usize, UState),
    Hinge(usize),
}

impl<const NX: usize, const NU: usize> QpSolver<NX, NU> for RiccatiActiveSet<NX, NU> {
    fn prepare(&mut self, qp: &OcpQp<NX, NU>, warm: Option<&OcpSolution<NX, NU>>) {
        let n = qp.horizon();
        if self.w.len() != n + 1 {
            *self = Self::alloc(n, self.settings);
        }
        let warm = kernel::warm_of_horizon(warm, n);
        self.prepared = false;
        if !self.load(qp, warm) {
            return;
        }
        if self.setup(qp).is_ok() {
            self.backward(qp);
            self.prepared = true;
        }
    }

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
        self.verified_dual = None;
        let mut iterations = 0;
        let status = if self.prepared {
            // The start point of `prepare` differs from the loaded one only in x_0.
            self.w[0].x = qp.x0;
            let st = self.iterate(qp, t0, &mut iterations);
            if st == QpStatus::NumericalError {
                // A failed verification may mean that the QP changed beyond x0 since
                // `prepare` (a broken contract): start over from this QP's own data.
                let mut more = 0;
                let st = self.run_cold(qp, warm, t0, &mut more);
                iterations += more;
                st
            } else {
                st
            }
        } else {
            self.run_cold(qp, warm, t0, &mut iterations)
        };
        self.prepared = false;
        self.write_solution(qp, sol);
        let (primal_residual, objective, dual_residual) = match status {
            QpStatus::Infeasible => (f64::INFINITY, f64::NAN, f64::INFINITY),
            _ => {
                // the verification of the final point already measured stationarity
                let rd = match self.verified_dual.take() {
                    Some(rd) => rd,
                    None => self.verify(qp).1,
                };
                (qp.primal_residual(sol), qp.objective(sol), rd)
            }
        };
        QpInfo {
            status,
            iterations,
            solve_time: t0.elapsed(),
            primal_residual,
            dual_residual,
            objective,
        }
    }

    fn name(&self) -> &'static str {
        "riccati-active-set"
    }
}

impl<const NX: usize, const NU: usize> RiccatiActiveSet<NX, NU> {
    fn run_cold(
        &mut self,
        qp: &OcpQp<NX, NU>,
        warm: Option<&OcpSolution<NX, NU>>,
        t0: Instant,
        iterations: &mut usize,
    ) -> QpStatus {
        let n = qp.horizon();
        let warm = kernel::warm_of_horizon(warm, n);
        self.prepared = false;
        if !self.load(qp, warm) {
            return QpStatus::Infeasible;
        }
        self.iterate(qp, t0, iterations)
    }
}
