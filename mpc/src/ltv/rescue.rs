//! The MPC's solver chain: the warm-started Riccati active set first, then the native Riccati
//! IPM, then Clarabel, each tried only while the tick's budget lasts.
//!
//! Why this order: the active set uses the working set the nominal trajectory predicts (the
//! previous solution shifted), so most ticks cost one factorisation (done in
//! [`QpSolver::prepare`], before the sample) and one forward sweep. When it cannot finish (its
//! iteration cap or time limit, a dependent kink set, a failed KKT verification: every such
//! end is a typed status, never a wrong `Solved`), the IPM solves the same QP from scratch, and
//! Clarabel is the last resort (about 10 iterations on the QPs where the IPM was seen to stall:
//! `mpc/tests/ltv_data/riccati_*.json`). In simulation (no budget) every stage may run; in
//! real time a later stage gets only what is left of the budget (and none when nothing is
//! left: the tick is then a `Timeout`). The active set gets only a share of the budget
//! ([`NativeWithRescue::active_share`]) and an iteration cap: it is a warm-start method whose
//! cost grows with the number of working-set changes (one factorisation each), so on a QP far
//! from its start working set (a reset, a large disturbance) the IPM, whose cost does not
//! depend on the start, must still find time.

use super::controller::BudgetedSolver;
use qube_ocp::qp::{
    ActiveSetSettings, ClarabelSettings, ClarabelSolver, OcpQp, OcpSolution, QpInfo, QpSolver,
    QpStatus, RiccatiActiveSet, RiccatiIpm,
};

/// Iteration cap of the chain's active set. Along the bench's swing-up every tick needs one
/// target; in the |V| <= 5 V stress of `benches/ltv_mpc.rs` (long saturated arcs, theta at its
/// bound, the working set changing by tens of constraints per tick) many need 10-100, at
/// 5-10 us each, while the IPM takes 200-500 us whatever the change. Measured there (N = 50):
/// cap 100 gave p90 374 us / p99 1012 us per tick, cap 20 gave p90 424 us / p99 636 us (IPM
/// alone: p90 324 us / p99 819 us); the swing-up's own ticks are unaffected.
const ACTIVE_MAX_ITER: usize = 20;
use std::time::{Duration, Instant};

/// Active set (optional), native Riccati IPM, Clarabel: the default MPC solver.
pub struct NativeWithRescue {
    /// The first stage; `None` = start with the IPM (the chain before the active set).
    pub active: Option<RiccatiActiveSet<4, 1>>,
    /// The native Riccati interior point (the second stage).
    pub native: RiccatiIpm<4, 1>,
    /// Clarabel (the last stage, when both native solvers fail).
    pub backup: ClarabelSolver,
    limit: Option<Duration>,
    /// Share of the budget the active set may use, in (0, 1].
    active_share: f64,
    /// How many solves the IPM took over from the active set (and solved).
    pub ipm_rescues: usize,
    /// How many solves Clarabel rescued.
    pub rescues: usize,
}

impl NativeWithRescue {
    /// Workspace for horizon `n`: active set, IPM, Clarabel at their default settings.
    pub fn new(n: usize) -> Self {
        let s = ActiveSetSettings {
            max_iter: ACTIVE_MAX_ITER,
            ..Default::default()
        };
        Self {
            active: Some(RiccatiActiveSet::with_settings(n, s).expect("valid settings")),
            ..Self::ipm_first(n)
        }
    }

    /// Share of the budget the active set may use (default 0.3: the IPM takes 0.2-0.4 ms on
    /// the N = 50 QPs, so it still fits in the rest of a 1 ms budget). Values outside (0, 1]
    /// are clamped into it.
    pub fn set_active_share(&mut self, share: f64) {
        self.active_share = if share.is_nan() {
            0.3
        } else {
            share.clamp(1e-3, 1.0)
        };
        self.apply_limits();
    }

    /// Share of the tick's time budget the active set may use (in `[1e-3, 1]`).
    pub fn active_share(&self) -> f64 {
        self.active_share
    }

    fn apply_limits(&mut self) {
        let share = self.active_share;
        let limit = self.limit;
        if let Some(a) = self.active.as_mut() {
            a.set_time_limit(limit.map(|l| l.mul_f64(share)));
        }
        self.native.set_time_limit(limit);
    }

    /// The IPM-first chain (IPM, then Clarabel), without the active set.
    pub fn ipm_first(n: usize) -> Self {
        Self {
            active: None,
            native: RiccatiIpm::new(n),
            backup: ClarabelSolver::new(ClarabelSettings::default())
                .expect("default settings are valid"),
            limit: None,
            active_share: 0.3,
            ipm_rescues: 0,
            rescues: 0,
        }
    }

    /// What is left of the budget after `t0`: `Ok(None)` without a budget, `Err(())` when
    /// nothing is left.
    fn left(&self, t0: Instant) -> Result<Option<Duration>, ()> {
        match self.limit {
            Some(l) => match l.checked_sub(t0.elapsed()) {
                Some(d) if !d.is_zero() => Ok(Some(d)),
                _ => Err(()),
            },
            None => Ok(None),
        }
    }
}

/// An end from which a later stage cannot do better within the tick (`Infeasible` is a
/// property of the QP: an IPM certificate is as good as Clarabel's).
fn conclusive(s: QpStatus) -> bool {
    matches!(s, QpStatus::Solved | QpStatus::Infeasible)
}

impl QpSolver<4, 1> for NativeWithRescue {
    fn prepare(&mut self, qp: &OcpQp<4, 1>, warm: Option<&OcpSolution<4, 1>>) {
        if let Some(a) = self.active.as_mut() {
            a.prepare(qp, warm);
        }
    }

    fn solve(
        &mut self,
        qp: &OcpQp<4, 1>,
        warm: Option<&OcpSolution<4, 1>>,
        sol: &mut OcpSolution<4, 1>,
    ) -> QpInfo {
        let t0 = Instant::now();
        let mut iterations = 0;
        let mut info = None;
        if let Some(a) = self.active.as_mut() {
            let i = a.solve(qp, warm, sol);
            // The active set's `Infeasible` is an exact-penalty verdict, not a certificate:
            // only a `Solved` ends the chain here.
            if i.status == QpStatus::Solved {
                return i;
            }
            iterations += i.iterations;
            info = Some(i);
        }
        let Ok(left) = self.left(t0) else {
            let mut i = info.expect("the active set ran");
            i.solve_time = t0.elapsed();
            if i.status != QpStatus::TimeLimit {
                i.status = QpStatus::TimeLimit;
            }
            return i;
        };
        self.native.set_time_limit(left);
        let mut i = self.native.solve(qp, warm, sol);
        i.iterations += iterations;
        iterations = i.iterations;
        if conclusive(i.status) {
            if i.status == QpStatus::Solved && info.is_some() {
                self.ipm_rescues += 1;
            }
            i.solve_time = t0.elapsed();
            return i;
        }
        let Ok(left) = self.left(t0) else {
            i.solve_time = t0.elapsed();
            return i;
        };
        self.backup.set_time_limit(left);
        let mut b = self.backup.solve(qp, warm, sol);
        if b.status == QpStatus::Solved {
            self.rescues += 1;
        }
        b.iterations += iterations;
        b.solve_time = t0.elapsed();
        b
    }
    fn name(&self) -> &'static str {
        if self.active.is_some() {
            "active-set+riccati+clarabel"
        } else {
            "riccati+clarabel"
        }
    }
}

impl BudgetedSolver for NativeWithRescue {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        self.limit = limit;
        self.apply_limits();
    }
}
