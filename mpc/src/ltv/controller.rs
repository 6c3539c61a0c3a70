//! The real-time-iteration LTV-MPC.
//!
//! The decision variables of the QP are deviations `dx_k = x_k - xbar_k`, `du_k = u_k - ubar_k`
//! from a nominal trajectory `(xbar, ubar)` on the stage grid `t_k = t + k T`, `T =
//! stage_ticks * ts`. Multiple shooting: each stage is linearised separately,
//! `Phi(xbar_k + dx, ubar_k + du) ~ Phi(xbar_k, ubar_k) + A_k dx + B_k du`, with `A_k`, `B_k` the
//! exact RK4 sensitivities over the stage, and the defect `c_k = Phi(xbar_k, ubar_k) - xbar_{k+1}`
//! carries the nonlinearity that the nominal does not satisfy. The defects are computed at every
//! tick; the sensitivities either too (`jacobian_refresh = "every_tick"`) or, by default, only
//! where a stage's Jacobians moved since they were last computed (a multi-level real-time
//! iteration: [`JacobianRefresh::Shifted`]).
//!
//! One tick:
//! 1. [`LtvMpc::feedback`] (after the sample): `x0 = x_hat - xbar_0`, one QP solve, `u = ubar_0 +
//!    du_0`; the nominal takes the QP's step (one Gauss-Newton step per tick: the RTI scheme).
//! 2. [`LtvMpc::prepare`] (before the next sample): shift the nominal by one tick, relinearise
//!    along it, rebuild every QP stage in place, and let the solver prepare
//!    ([`qube_ocp::qp::QpSolver::prepare`]: the active set factorises for the working set the nominal
//!    predicts). Nothing of this depends on the next estimate, which only enters `x0`.
//!
//! Angles: alpha is unwrapped and the model is 2 pi periodic in it. The reference is moved as a
//! whole (every stage by the same `2 pi n`) to the branch of the nominal, with hysteresis, and
//! the estimate is moved by `2 pi m` to the branch of the nominal before it enters `x0`. The
//! QP therefore only ever sees alpha errors of at most `pi + hysteresis`, never a 2 pi jump, and
//! a wrapping estimator (alpha jumping between +pi and -pi) gives the same input as an
//! unwrapped one.

use super::artefact::QpArtefact;
use super::dare::{dare, dare_fixed, DareError};
use super::outcome::{FallbackReason, TickOutcome};
use super::reference::Reference;
use super::settings::{JacobianRefresh, LtvSettings, LtvSettingsError};
use nalgebra::{Matrix1, Matrix4, RowVector4, Vector1, Vector4};
use qube_ocp::qp::{BudgetedSolver, OcpQp, OcpSolution, QpInfo, QpStatus, SoftBounds};
use qube_plant::integrate::{steps, steps_from, steps_sens, steps_sens_from, StartEval};
use qube_plant::{Model, State};
use std::f64::consts::{PI, TAU};
use std::time::Instant;

/// Errors in building the controller (never returned per tick: ticks return a [`TickOutcome`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LtvError {
    /// A setting is out of range.
    #[error("LTV-MPC settings: {0}")]
    Settings(#[from] LtvSettingsError),
    /// The DARE of the terminal cost failed at the reference's end point.
    #[error("terminal cost: DARE at the reference end point: {0}")]
    Dare(#[from] DareError),
    /// The initial state has a NaN or infinite entry.
    #[error("initial state is not finite")]
    NotFinite,
}

/// One stage's sensitivities with the point they belong to, for [`JacobianRefresh::Shifted`].
#[derive(Debug, Clone, Copy)]
struct StageLin {
    /// `A_k`, `B_k` (exact RK4 sensitivities at the linearisation point).
    a: Matrix4<f64>,
    b: Vector4<f64>,
    /// The continuous Jacobians `df/dx`, `df/du` at the linearisation point: what a stage's
    /// new point is compared with.
    jx: Matrix4<f64>,
    ju: Vector4<f64>,
    /// The stage's length in ticks they were computed for (the first stage shortens between
    /// grid points).
    ticks: usize,
    /// False when the stage has no sensitivities yet (start, reset, the stage new at the end).
    valid: bool,
}

impl StageLin {
    fn none() -> Self {
        Self {
            a: Matrix4::zeros(),
            b: Vector4::zeros(),
            jx: Matrix4::zeros(),
            ju: Vector4::zeros(),
            ticks: 0,
            valid: false,
        }
    }
}

/// How many stage linearisations the controller made, and how many of them computed the
/// exact sensitivities ([`JacobianRefresh`]); counted since construction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct JacobianCounts {
    /// Stages built (horizon times the preparations).
    pub stages: u64,
    /// Stages whose sensitivities were computed (all of them with `every_tick`).
    pub refreshed: u64,
}

/// The LTV-MPC with its preallocated QP, nominal trajectory and solver.
///
/// Balancing at a set point from an offset, 2 s on the nonlinear model: every tick solves and
/// the pendulum settles upright with the arm at the set point.
///
/// ```
/// use nalgebra::Vector4;
/// use qube_mpc::ltv::{LtvMpc, LtvSettings, NativeWithRescue, Reference, TickOutcome};
/// use qube_plant::integrate::{step, Method};
/// use qube_plant::{Model, Params};
/// use std::f64::consts::PI;
/// let m = Model::new(&Params::default());
/// let s = LtvSettings { realtime: false, ..LtvSettings::default() };
/// let reference = Reference::set_point(&m, 0.0).unwrap();
/// let mut mpc = LtvMpc::new(m, s, reference, NativeWithRescue::new(s.horizon)).unwrap();
/// let mut x = Vector4::new(0.1, PI - 0.05, 0.0, 0.0);
/// mpc.reset(0.0, &x).unwrap();
/// for _ in 0..(2.0 / s.ts) as usize {
///     let TickOutcome::Solved { u, .. } = mpc.feedback(&x) else {
///         panic!("fallback at {x}");
///     };
///     assert!(u.abs() <= s.vsat);
///     x = step(&m, Method::Rk4, &x, u, s.ts);
///     mpc.prepare();
/// }
/// assert!((x[1] - PI).abs() < 0.01 && x[0].abs() < 0.05, "x(2 s) = {x}");
/// ```
pub struct LtvMpc<S: BudgetedSolver> {
    model: Model,
    settings: LtvSettings,
    reference: Reference,
    solver: S,
    /// Stage weights, already multiplied by the stage length.
    qd: Matrix4<f64>,
    rd: f64,
    /// Terminal weight (scaled DARE solution) and the LQR gain at the end point.
    p_term: Matrix4<f64>,
    k_term: RowVector4<f64>,
    /// The stage-grid linearisation `(A, B)` at the end point that `p_term`/`k_term` were
    /// designed for. The DARE depends on the end point only through it (Q, R and the terminal
    /// scale are fixed at construction), so a new reference whose end point linearises to the
    /// same pair keeps the terminal cost; see [`Self::set_reference`].
    term_lin: (Matrix4<f64>, Vector4<f64>),
    /// Nominal states `xbar_0..xbar_N` and inputs `ubar_0..ubar_{N-1}`.
    xbar: Vec<State>,
    ubar: Vec<f64>,
    /// Scratch for the shift: one stage beyond the horizon.
    xext: Vec<State>,
    uext: Vec<f64>,
    /// Per stage: the sensitivities in use and their point ([`JacobianRefresh::Shifted`]), a
    /// ring: stage `k` is at `(lin_head + k) % horizon`, so the shift moves no data.
    lin: Vec<StageLin>,
    lin_head: usize,
    counts: JacobianCounts,
    qp: OcpQp<4, 1>,
    sol: OcpSolution<4, 1>,
    warm: OcpSolution<4, 1>,
    /// Time of stage 0 (the sample the next feedback belongs to).
    t: f64,
    /// Ticks since the stage grid's last point, `< stage_ticks`: stage 0 lasts `stage_ticks -
    /// phase` ticks, every other stage `stage_ticks` (always 0 with one tick a stage).
    phase: usize,
    /// The `2 pi n` added to the reference's alpha.
    alpha_offset: f64,
    initialised: bool,
    prepared: bool,
    /// The nominal belongs to the previous sample (a feedback happened since the last shift).
    needs_shift: bool,
    last_estimate: State,
    last_info: Option<QpInfo>,
    last_outcome: Option<TickOutcome>,
}

impl<S: BudgetedSolver> LtvMpc<S> {
    /// Build the controller: validate the settings, design the terminal cost (DARE at the
    /// reference end point), allocate everything, and give the solver its time budget.
    pub fn new(
        model: Model,
        settings: LtvSettings,
        reference: Reference,
        mut solver: S,
    ) -> Result<Self, LtvError> {
        settings.validate()?;
        let n = settings.horizon;
        let tl = settings.stage_len();
        let qd = Matrix4::from_diagonal(&Vector4::from(settings.q)) * tl;
        let rd = settings.r * tl;
        solver.set_time_limit(settings.realtime.then(|| settings.budget()));
        let mut qp = OcpQp::new(n);
        for st in qp.stages.iter_mut() {
            st.q = qd;
            st.r = Matrix1::new(rd);
        }
        let mut mpc = Self {
            model,
            settings,
            reference,
            solver,
            qd,
            rd,
            p_term: Matrix4::zeros(),
            k_term: RowVector4::zeros(),
            term_lin: (Matrix4::zeros(), Vector4::zeros()),
            xbar: vec![State::zeros(); n + 1],
            ubar: vec![0.0; n],
            xext: vec![State::zeros(); n + 2],
            uext: vec![0.0; n + 1],
            lin: vec![StageLin::none(); n],
            lin_head: 0,
            counts: JacobianCounts::default(),
            qp,
            sol: OcpSolution::new(n),
            warm: OcpSolution::new(n),
            t: 0.0,
            phase: 0,
            alpha_offset: 0.0,
            initialised: false,
            prepared: false,
            needs_shift: false,
            last_estimate: State::zeros(),
            last_info: None,
            last_outcome: None,
        };
        // At construction: the crate's DARE, whose PBH checks name a bad mode in the error.
        let (a, b) = mpc.end_point_linearisation();
        let d = dare(&a, &b, &mpc.qd, mpc.rd)?;
        mpc.set_terminal(a, b, d.p, d.k);
        Ok(mpc)
    }

    /// Stage-grid linearisation `(A, B)` at the reference end point (allocation-free).
    fn end_point_linearisation(&self) -> (Matrix4<f64>, Vector4<f64>) {
        let (xe, ue) = self.reference.end_point();
        let s = &self.settings;
        let (h, m) = s.stage_integration(s.stage_ticks);
        let lin = steps_sens(&self.model, s.integrator, &xe, ue, h, m);
        (lin.a, lin.b)
    }

    fn set_terminal(
        &mut self,
        a: Matrix4<f64>,
        b: Vector4<f64>,
        p: Matrix4<f64>,
        k: RowVector4<f64>,
    ) {
        self.p_term = p * self.settings.terminal_scale;
        self.k_term = k;
        self.term_lin = (a, b);
    }

    /// True when `(a, b)` is the pair the current terminal cost was designed for, up to
    /// rounding: every entry within `1e-12` of the pair's largest entry. The DARE solution is
    /// a smooth function of `(A, B)` at a stabilisable pair, so such a difference moves `P` by
    /// the same relative order times its condition (tested against a fresh DARE to `1e-9`).
    fn same_terminal_linearisation(&self, a: &Matrix4<f64>, b: &Vector4<f64>) -> bool {
        let (a0, b0) = &self.term_lin;
        let tol = 1e-12 * a0.amax().max(b0.amax()).max(1.0);
        (a - a0).amax() <= tol && (b - b0).amax() <= tol
    }

    /// The settings in use.
    pub fn settings(&self) -> &LtvSettings {
        &self.settings
    }
    /// The nonlinear model the QP is linearised from.
    pub fn model(&self) -> &Model {
        &self.model
    }
    /// The reference being tracked.
    pub fn reference(&self) -> &Reference {
        &self.reference
    }
    /// The QP solver.
    pub fn solver(&self) -> &S {
        &self.solver
    }
    /// The QP solver, mutable (to change its limits between ticks).
    pub fn solver_mut(&mut self) -> &mut S {
        &mut self.solver
    }
    /// Time of the sample the next feedback belongs to.
    pub fn time(&self) -> f64 {
        self.t
    }
    /// Start time of stage `k` (`k = horizon`: the horizon's end) of the nominal: the stage
    /// grid stays fixed between its points, so the first stage is the rest of the current
    /// one ([`LtvSettings::stage_ticks`]).
    pub fn stage_time(&self, k: usize) -> f64 {
        if k == 0 {
            return self.t;
        }
        let st = self.settings.stage_ticks;
        self.t + ((st - self.phase) + (k - 1) * st) as f64 * self.settings.ts
    }
    /// Length of stage `k` in ticks.
    fn ticks_of(&self, k: usize) -> usize {
        let st = self.settings.stage_ticks;
        if k == 0 {
            st - self.phase
        } else {
            st
        }
    }
    /// The terminal weight (DARE solution, scaled).
    pub fn terminal_weight(&self) -> &Matrix4<f64> {
        &self.p_term
    }
    /// The discrete LQR gain at the reference end point (`u = u_ref - K (x - x_ref)`).
    pub fn terminal_gain(&self) -> &RowVector4<f64> {
        &self.k_term
    }
    /// The QP as last built (after `feedback`, with its `x0`).
    pub fn qp(&self) -> &OcpQp<4, 1> {
        &self.qp
    }
    /// The nominal trajectory (states on the stage grid).
    pub fn nominal_states(&self) -> &[State] {
        &self.xbar
    }
    /// The nominal inputs (one per stage) \[V\].
    pub fn nominal_inputs(&self) -> &[f64] {
        &self.ubar
    }
    /// The QP solution (deviations from the nominal before its step) of the last feedback that
    /// reached the solver; pairs with [`Self::qp`].
    pub fn last_solution(&self) -> &OcpSolution<4, 1> {
        &self.sol
    }
    /// The solver report of the last feedback that reached the solver.
    pub fn last_info(&self) -> Option<&QpInfo> {
        self.last_info.as_ref()
    }
    /// The outcome of the last tick (`None` before the first).
    pub fn last_outcome(&self) -> Option<&TickOutcome> {
        self.last_outcome.as_ref()
    }
    /// The `2 pi n` currently added to the reference's alpha.
    pub fn alpha_offset(&self) -> f64 {
        self.alpha_offset
    }
    /// Stage linearisations made and how many computed the exact sensitivities.
    pub fn jacobian_counts(&self) -> JacobianCounts {
        self.counts
    }

    /// Replace the reference (e.g. a new set-point) and, when needed, redesign the terminal
    /// cost. The nominal trajectory is kept (the next ticks converge to the new reference);
    /// call [`Self::reset`] to restart it from the reference.
    ///
    /// Allocation-free, so the runtime may call it between the sample and the write (the
    /// old reference is dropped here: freeing a trajectory's buffers is not an allocation,
    /// and a set-point owns none):
    /// - The end point is linearised on the stage grid and compared with the pair the terminal
    ///   cost was designed for; if it is the same, the terminal cost is kept. This is the
    ///   set-point step: the model depends on theta only through the cable-spring torque
    ///   `kv u - ks theta`, which is affine, and the upright set-point holds `u = ks theta /
    ///   kv`, so the end point `(theta, pi, 0, 0)` with its hold input linearises to the same
    ///   `(A, B)` for every theta (up to rounding) and the DARE at the new end point is the
    ///   old one. Comparing the linearisation rather than assuming the invariance keeps this
    ///   correct for any model and any reference.
    /// - Otherwise (a different end point, e.g. a trajectory ending elsewhere) the DARE is
    ///   solved by [`dare_fixed`] (fixed-size structured doubling, no heap), in place, so the
    ///   new terminal cost applies from this tick on.
    ///
    /// On an error the previous reference and terminal cost are kept.
    pub fn set_reference(&mut self, reference: Reference) -> Result<(), LtvError> {
        let old = std::mem::replace(&mut self.reference, reference);
        let (a, b) = self.end_point_linearisation();
        if !self.same_terminal_linearisation(&a, &b) {
            match dare_fixed(&a, &b, &self.qd, self.rd) {
                Ok(d) => self.set_terminal(a, b, d.p, d.k),
                Err(e) => {
                    self.reference = old;
                    return Err(e.into());
                }
            }
        }
        self.prepared = false;
        Ok(())
    }

    /// Change the stage weights `q` and `r` while running (a live retune): validated like the
    /// settings, the terminal cost redesigned at the current reference end point with the
    /// fixed-size DARE ([`dare_fixed`], no heap), applied from the next preparation on. The
    /// nominal trajectory is kept. Allocation-free, so the runtime may call it between ticks.
    ///
    /// On an error (invalid weights, DARE failure) nothing changes.
    pub fn set_weights(&mut self, q: [f64; 4], r: f64) -> Result<(), LtvError> {
        let mut s = self.settings;
        s.q = q;
        s.r = r;
        s.validate()?;
        let tl = s.stage_len();
        let qd = Matrix4::from_diagonal(&Vector4::from(q)) * tl;
        let rd = r * tl;
        let (a, b) = self.end_point_linearisation();
        let d = dare_fixed(&a, &b, &qd, rd)?;
        self.settings = s;
        self.qd = qd;
        self.rd = rd;
        self.set_terminal(a, b, d.p, d.k);
        self.prepared = false;
        Ok(())
    }

    /// Restart at time `t` from the estimate `x`: the nominal becomes the reference from `t`
    /// on (on the branch of `x`) with `xbar_0 = x`. Call it when the MPC takes over (from the
    /// supervisor) and after a long fallback. Allocation-free.
    pub fn reset(&mut self, t: f64, x: &State) -> Result<(), LtvError> {
        if !x.iter().all(|v| v.is_finite()) || !t.is_finite() {
            return Err(LtvError::NotFinite);
        }
        self.t = t;
        self.phase = 0;
        let (xr0, _) = self.reference.sample(t);
        self.alpha_offset = TAU * ((x[1] - xr0[1]) / TAU).round();
        for k in 0..=self.settings.horizon {
            let (mut xr, ur) = self.reference.sample(self.stage_time(k));
            xr[1] += self.alpha_offset;
            self.xbar[k] = xr;
            if k < self.settings.horizon {
                self.ubar[k] = ur.clamp(-self.settings.vsat, self.settings.vsat);
            }
        }
        self.xbar[0] = *x;
        for l in self.lin.iter_mut() {
            l.valid = false;
        }
        for v in self.sol.lam.iter_mut().chain(self.warm.lam.iter_mut()) {
            *v = Vector4::zeros();
        }
        self.initialised = true;
        self.prepared = false;
        self.needs_shift = false;
        self.last_estimate = *x;
        Ok(())
    }

    /// The reference at time `tau` on the current branch.
    #[inline]
    fn ref_at(&self, tau: f64) -> (State, f64) {
        let (mut xr, ur) = self.reference.sample(tau);
        xr[1] += self.alpha_offset;
        (xr, ur)
    }

    /// The input beyond the horizon used by the shift: the LQR of the end point once the
    /// reference is there, the reference input before.
    fn tail_input(&self, tau: f64, x: &State) -> f64 {
        let (xr, ur) = self.ref_at(tau);
        let u = if self.reference.at_end(tau) {
            ur - (self.k_term * (x - xr))[0]
        } else {
            ur
        };
        u.clamp(-self.settings.vsat, self.settings.vsat)
    }

    /// Move the nominal forward by one tick. Between two points of the stage grid the first
    /// stage loses a tick (its start moves one tick along it on the model, its input held)
    /// and every other stage stays. At a grid point the nominal moves by one stage: extended
    /// by one stage (tail input, integrated), every state, input, kept sensitivity and
    /// multiplier moves one stage on.
    fn shift(&mut self) {
        let n = self.settings.horizon;
        let s = self.settings;
        if self.phase + 1 < s.stage_ticks {
            let (h, m) = s.stage_integration(1);
            self.xbar[0] = steps(&self.model, s.integrator, &self.xbar[0], self.ubar[0], h, m);
            self.phase += 1;
            self.t += s.ts;
            return;
        }
        self.xext[..=n].copy_from_slice(&self.xbar);
        self.uext[..n].copy_from_slice(&self.ubar);
        let t_tail = self.stage_time(n);
        let u_tail = self.tail_input(t_tail, &self.xbar[n]);
        self.uext[n] = u_tail;
        let (h, m) = s.stage_integration(s.stage_ticks);
        self.xext[n + 1] = steps(&self.model, s.integrator, &self.xbar[n], u_tail, h, m);
        self.xbar.copy_from_slice(&self.xext[1..]);
        self.ubar.copy_from_slice(&self.uext[1..]);
        // multipliers follow the stages
        self.warm.lam.rotate_left(1);
        self.warm.lam[n] = self.warm.lam[n - usize::from(n > 0)];
        // the kept sensitivities follow their stage; the stage new at the end has none
        self.lin[self.lin_head].valid = false;
        self.lin_head = (self.lin_head + 1) % n;
        self.phase = 0;
        self.t += s.ts;
    }

    /// Keep the reference on the nominal's 2 pi branch, with hysteresis.
    fn align_branch(&mut self) {
        let (xr, _) = self.ref_at(self.t);
        let e = self.xbar[0][1] - xr[1];
        if e.abs() > PI + self.settings.branch_hysteresis {
            self.alpha_offset += TAU * (e / TAU).round();
        }
    }

    /// Preparation phase: shift, relinearise, rebuild every stage of the QP. Everything but
    /// `x0`. Call it after applying the input of a tick, before the next sample. Calling it
    /// twice without a feedback in between is harmless (the second call does nothing).
    pub fn prepare(&mut self) {
        if self.prepared {
            return;
        }
        if !self.initialised {
            // start from the reference at the current time
            let (x0, _) = self.reference.sample(self.t);
            self.reset(self.t, &x0)
                .expect("reference samples are finite");
        } else if self.needs_shift {
            self.shift();
            self.needs_shift = false;
        }
        self.align_branch();
        self.build();
        for (x, u) in self.warm.x.iter_mut().zip(self.warm.u.iter_mut()) {
            *x = Vector4::zeros();
            *u = Vector1::zeros();
        }
        self.warm.x[self.settings.horizon] = Vector4::zeros();
        // The solver's share of the preparation: everything that does not depend on x0 (for
        // the active set, the factorisation of the predicted working set and the backward
        // sweep), so the feedback is mostly a forward sweep and the checks.
        let warm = self.settings.warm_start.then_some(&self.warm);
        self.solver.prepare(&self.qp, warm);
        self.prepared = true;
    }

    /// Linearise along the nominal and write every stage (allocation-free).
    fn build(&mut self) {
        let s = self.settings;
        let n = s.horizon;
        let soft = |theta_nom: f64| {
            let mut sb = SoftBounds::<4>::none();
            sb.lo[0] = -s.theta_max - theta_nom;
            sb.hi[0] = s.theta_max - theta_nom;
            sb.l1[0] = s.theta_l1;
            sb.l2[0] = s.theta_l2;
            sb
        };
        for k in 0..n {
            let ticks = self.ticks_of(k);
            let (xr, ur) = self.ref_at(self.stage_time(k));
            let xk = self.xbar[k];
            let uk = self.ubar[k];
            let (a, b, x_next) = self.linearise(k, &xk, uk, ticks);
            // a shorter first stage weighs its share of a stage
            let (qd, rd) = if ticks == s.stage_ticks {
                (self.qd, self.rd)
            } else {
                let len = ticks as f64 * s.ts;
                (Matrix4::from_diagonal(&Vector4::from(s.q)) * len, s.r * len)
            };
            let st = &mut self.qp.stages[k];
            st.a = a;
            st.b = b;
            st.c = x_next - self.xbar[k + 1];
            st.q = qd;
            st.r = Matrix1::new(rd);
            st.qv = qd * (xk - xr);
            st.rv = Vector1::new(rd * (uk - ur));
            st.u_lo = Vector1::new(-s.vsat - uk);
            st.u_hi = Vector1::new(s.vsat - uk);
            st.soft = soft(xk[0]);
        }
        let (xr, _) = self.ref_at(self.stage_time(n));
        let xn = self.xbar[n];
        self.qp.terminal.q = self.p_term;
        self.qp.terminal.qv = self.p_term * (xn - xr);
        self.qp.terminal.soft = soft(xn[0]);
    }

    /// Stage `k`'s `(A_k, B_k, Phi(x, u))` at the nominal point `(x, u)`, by the settings'
    /// [`JacobianRefresh`]: the state is always the exact RK4 forward step, the sensitivities
    /// are exact or the ones the stage kept, when its Jacobians moved by no more than `tol`.
    fn linearise(
        &mut self,
        k: usize,
        x: &State,
        u: f64,
        ticks: usize,
    ) -> (Matrix4<f64>, Vector4<f64>, State) {
        let s = &self.settings;
        let (h, steps) = s.stage_integration(ticks);
        self.counts.stages += 1;
        let (tol, fresh) = match s.jacobian_refresh {
            JacobianRefresh::EveryTick => {
                self.counts.refreshed += 1;
                let lin = steps_sens(&self.model, s.integrator, x, u, h, steps);
                return (lin.a, lin.b, lin.x);
            }
            JacobianRefresh::Shifted { tol, fresh_stages } => (tol, fresh_stages),
        };
        let m = &self.model;
        let e = StartEval::new(m, x, u);
        let l = &mut self.lin[(self.lin_head + k) % s.horizon];
        let keep = k >= fresh
            && l.valid
            && l.ticks == ticks
            && s.ts * (e.jx - l.jx).amax() <= tol
            && s.ts * (e.ju - l.ju).amax() <= tol;
        if keep {
            let xn = steps_from(m, s.integrator, x, u, h, steps, &e);
            return (l.a, l.b, xn);
        }
        self.counts.refreshed += 1;
        let lin = steps_sens_from(m, s.integrator, x, u, h, steps, &e);
        *l = StageLin {
            a: lin.a,
            b: lin.b,
            jx: e.jx,
            ju: e.ju,
            ticks,
            valid: true,
        };
        (lin.a, lin.b, lin.x)
    }

    /// Feedback phase: insert the estimate and solve. Prepares first when the preparation was
    /// skipped (so a tick is always complete), but the real-time split is `prepare()` after the
    /// previous tick and only `feedback()` after the sample.
    pub fn feedback(&mut self, x_hat: &State) -> TickOutcome {
        if !x_hat.iter().all(|v| v.is_finite()) {
            self.last_estimate = *x_hat;
            // Keep the nominal and the clock running: the next prepare shifts as usual.
            if !self.initialised {
                self.t += self.settings.ts;
            } else {
                if self.needs_shift {
                    self.shift();
                }
                self.needs_shift = true;
            }
            self.prepared = false;
            return self.finish(TickOutcome::Fallback {
                reason: FallbackReason::NaN,
            });
        }
        if !self.initialised {
            let t = self.t;
            self.reset(t, x_hat).expect("finite estimate");
        }
        self.prepare();
        self.prepared = false;
        self.needs_shift = true;
        // the estimate onto the nominal's branch
        let mut x = *x_hat;
        x[1] -= TAU * ((x[1] - self.xbar[0][1]) / TAU).round();
        self.last_estimate = x;
        self.qp.x0 = x - self.xbar[0];

        let (xr, _) = self.ref_at(self.t);
        let outside = self
            .settings
            .max_alpha_error
            .is_some_and(|m| (x[1] - xr[1]).abs() > m)
            || self
                .settings
                .max_theta_error
                .is_some_and(|m| (x[0] - xr[0]).abs() > m);
        if outside {
            return self.finish(TickOutcome::Fallback {
                reason: FallbackReason::OutsideCatchSet,
            });
        }

        let start = Instant::now();
        let warm = self.settings.warm_start.then_some(&self.warm);
        let info = self.solver.solve(&self.qp, warm, &mut self.sol);
        let elapsed = start.elapsed();
        self.last_info = Some(info);
        let reason = match info.status {
            QpStatus::Solved if self.settings.realtime && elapsed > self.settings.budget() => {
                Some(FallbackReason::Timeout)
            }
            QpStatus::Solved => None,
            QpStatus::MaxIterations | QpStatus::TimeLimit => Some(FallbackReason::Timeout),
            QpStatus::Infeasible => Some(FallbackReason::Infeasible),
            QpStatus::NumericalError => Some(FallbackReason::NumericalError),
        };
        if let Some(reason) = reason {
            return self.finish(TickOutcome::Fallback { reason });
        }
        let finite = self.sol.u.iter().all(|u| u[0].is_finite())
            && self.sol.x.iter().all(|x| x.iter().all(|v| v.is_finite()));
        if !finite {
            return self.finish(TickOutcome::Fallback {
                reason: FallbackReason::NaN,
            });
        }
        // take the step
        let vs = self.settings.vsat;
        for (k, xb) in self.xbar.iter_mut().enumerate() {
            *xb += self.sol.x[k];
        }
        for (k, ub) in self.ubar.iter_mut().enumerate() {
            *ub = (*ub + self.sol.u[k][0]).clamp(-vs, vs);
        }
        self.warm.lam.copy_from_slice(&self.sol.lam);
        let u = self.ubar[0];
        self.finish(TickOutcome::Solved {
            u,
            iterations: info.iterations,
            time: elapsed,
        })
    }

    fn finish(&mut self, o: TickOutcome) -> TickOutcome {
        self.last_outcome = Some(o);
        o
    }

    /// A complete tick: feedback with `x_hat`, then the preparation of the next tick. (The
    /// runtime should rather call `feedback` at the sample and `prepare` after writing the
    /// input, so the preparation is not on the input's critical path.)
    pub fn tick(&mut self, x_hat: &State) -> TickOutcome {
        let o = self.feedback(x_hat);
        self.prepare();
        o
    }

    /// The exact QP of the last feedback (stage data, bounds, warm start), the estimate, the
    /// settings and the outcome, as a serialisable artefact. Allocates: call it only on a tick
    /// that failed, off the input's critical path (after the input is written).
    pub fn capture_artefact(&self) -> QpArtefact {
        QpArtefact::capture(
            &self.qp,
            self.settings.warm_start.then_some(&self.warm),
            &self.last_estimate,
            self.t,
            &self.settings,
            self.last_outcome,
            self.last_info.as_ref(),
            self.solver.name(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_ocp::qp::RiccatiIpm;
    use qube_plant::Params;

    /// When the stored end-point linearisation does not match (forced here: no reference of
    /// this model ends at a different linearisation), `set_reference` recomputes the terminal
    /// cost with the fixed-size DARE, and it equals the one built at construction.
    #[test]
    fn changed_linearisation_recomputes_the_terminal_cost() {
        let m = Model::new(&Params::default());
        let s = LtvSettings::default();
        let r = Reference::set_point(&m, 0.4).unwrap();
        let want = LtvMpc::new(m, s, r.clone(), RiccatiIpm::new(s.horizon)).unwrap();
        let r0 = Reference::set_point(&m, 0.0).unwrap();
        let mut mpc = LtvMpc::new(m, s, r0, RiccatiIpm::new(s.horizon)).unwrap();
        mpc.term_lin.0[(1, 0)] += 1e-6;
        mpc.p_term = Matrix4::zeros();
        mpc.set_reference(r).unwrap();
        let (pw, pg) = (want.terminal_weight(), mpc.terminal_weight());
        assert!((pg - pw).amax() <= 1e-9 * pw.amax(), "{pg} vs {pw}");
        assert!((mpc.terminal_gain() - want.terminal_gain()).amax() <= 1e-9);
        assert_eq!(mpc.term_lin, want.term_lin);
    }

    /// With a zero tolerance and no fresh stages, the shifted refresh recomputes every stage
    /// whose Jacobians moved at all, so it builds the QPs of the every-tick linearisation (to
    /// the few ulp of its one `sin_cos` a step) along a balance from an offset on a mismatched
    /// plant (both fed the same states).
    #[test]
    fn shifted_refresh_with_zero_tolerance_builds_the_exact_qps() {
        use qube_plant::integrate::{step, Method};
        let m = Model::new(&Params::default());
        let base = LtvSettings {
            realtime: false,
            ..LtvSettings::default()
        };
        let exact = LtvSettings {
            jacobian_refresh: JacobianRefresh::EveryTick,
            ..base
        };
        let zero = LtvSettings {
            jacobian_refresh: JacobianRefresh::Shifted {
                tol: 0.0,
                fresh_stages: 0,
            },
            ..base
        };
        let r = Reference::set_point(&m, 0.0).unwrap();
        let mut a = LtvMpc::new(m, exact, r.clone(), RiccatiIpm::new(base.horizon)).unwrap();
        let mut b = LtvMpc::new(m, zero, r, RiccatiIpm::new(base.horizon)).unwrap();
        let mut p = Params::default();
        p.mp *= 1.1;
        let plant = Model::new(&p);
        let mut x = State::new(0.2, std::f64::consts::PI - 0.1, 0.0, 0.0);
        a.reset(0.0, &x).unwrap();
        b.reset(0.0, &x).unwrap();
        for _ in 0..200 {
            let (ua, ub) = (
                a.feedback(&x).input().unwrap(),
                b.feedback(&x).input().unwrap(),
            );
            assert!((ua - ub).abs() <= 1e-9, "{ua} vs {ub}");
            x = step(&plant, Method::Rk4, &x, ua, base.ts);
            a.prepare();
            b.prepare();
            for (sa, sb) in a.qp().stages.iter().zip(&b.qp().stages) {
                let d = (sa.a - sb.a)
                    .amax()
                    .max((sa.b - sb.b).amax())
                    .max((sa.c - sb.c).amax());
                assert!(d <= 1e-10, "{d:e}");
            }
        }
        let (ca, cb) = (a.jacobian_counts(), b.jacobian_counts());
        assert_eq!(ca.stages, cb.stages);
        assert_eq!(ca.refreshed, ca.stages);
        assert!(cb.refreshed > cb.stages * 9 / 10, "{cb:?}");
    }

    /// A live retune gives the terminal cost and the stage weights of an MPC built with the
    /// new weights (the construction's DARE is the dynamic-size one, so this checks the
    /// fixed-size one too); invalid weights change nothing.
    #[test]
    fn set_weights_matches_a_controller_built_with_them() {
        let m = Model::new(&Params::default());
        let s = LtvSettings::default();
        let r = Reference::set_point(&m, 0.2).unwrap();
        let (q2, r2) = ([20.0, 60.0, 0.1, 1.0], 0.3);
        let s2 = LtvSettings { q: q2, r: r2, ..s };
        let want = LtvMpc::new(m, s2, r.clone(), RiccatiIpm::new(s.horizon)).unwrap();
        let mut mpc = LtvMpc::new(m, s, r, RiccatiIpm::new(s.horizon)).unwrap();
        let x = State::new(0.0, std::f64::consts::PI + 0.05, 0.0, 0.0);
        mpc.reset(0.0, &x).unwrap();
        mpc.prepare();
        let p_before = *mpc.terminal_weight();
        assert!(mpc.set_weights(q2, 0.0).is_err());
        assert_eq!(*mpc.terminal_weight(), p_before);
        assert_eq!(mpc.settings().r, s.r);
        mpc.set_weights(q2, r2).unwrap();
        let (pw, pg) = (want.terminal_weight(), mpc.terminal_weight());
        assert!((pg - pw).amax() <= 1e-9 * pw.amax(), "{pg} vs {pw}");
        assert!((mpc.terminal_gain() - want.terminal_gain()).amax() <= 1e-9);
        assert_eq!((mpc.settings().q, mpc.settings().r), (q2, r2));
        // the next feedback rebuilds the stages with the new weights
        assert!(mpc.feedback(&x).input().is_some());
        let tl = s.stage_len();
        assert!((mpc.qp().stages[0].q[(1, 1)] - q2[1] * tl).abs() < 1e-15);
        assert!((mpc.qp().stages[3].r[(0, 0)] - r2 * tl).abs() < 1e-15);
    }
}
