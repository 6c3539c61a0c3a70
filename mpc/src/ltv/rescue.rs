//! A solver pair for robustness: the native Riccati IPM first, Clarabel when it does not
//! converge.
//!
//! Why: the native IPM is the fast one but, on some of the MPC's soft-bounded QPs, it stops at
//! its iteration limit away from the optimum (captured examples:
//! `mpc/tests/ltv_data/riccati_*.json`), while Clarabel solves the same QPs in about 10
//! iterations. In simulation (no real-time budget) the rescue turns those ticks into solved
//! ones; in real time Clarabel is usually too slow for the rest of the budget and the tick
//! stays a `Timeout` (the rescue is attempted only while time is left).

use super::controller::BudgetedSolver;
use qube_ocp::qp::{
    ClarabelSettings, ClarabelSolver, OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, RiccatiIpm,
};
use std::time::{Duration, Instant};

/// Native Riccati IPM with a Clarabel rescue.
pub struct NativeWithRescue {
    pub native: RiccatiIpm<4, 1>,
    pub backup: ClarabelSolver,
    limit: Option<Duration>,
    /// How many solves the backup rescued.
    pub rescues: usize,
}

impl NativeWithRescue {
    /// Workspace for horizon `n`, default settings of both solvers.
    pub fn new(n: usize) -> Self {
        Self {
            native: RiccatiIpm::new(n),
            backup: ClarabelSolver::new(ClarabelSettings::default())
                .expect("default settings are valid"),
            limit: None,
            rescues: 0,
        }
    }
}

impl QpSolver<4, 1> for NativeWithRescue {
    fn solve(
        &mut self,
        qp: &OcpQp<4, 1>,
        warm: Option<&OcpSolution<4, 1>>,
        sol: &mut OcpSolution<4, 1>,
    ) -> QpInfo {
        let t0 = Instant::now();
        let info = self.native.solve(qp, warm, sol);
        if matches!(
            info.status,
            QpStatus::Solved | QpStatus::Infeasible | QpStatus::TimeLimit
        ) {
            return info;
        }
        let left = match self.limit {
            Some(l) => match l.checked_sub(t0.elapsed()) {
                Some(d) if !d.is_zero() => Some(d),
                _ => return info,
            },
            None => None,
        };
        self.backup.set_time_limit(left);
        let mut b = self.backup.solve(qp, warm, sol);
        if b.status == QpStatus::Solved {
            self.rescues += 1;
        }
        b.iterations += info.iterations;
        b.solve_time = t0.elapsed();
        b
    }
    fn name(&self) -> &'static str {
        "riccati+clarabel"
    }
}

impl BudgetedSolver for NativeWithRescue {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        self.limit = limit;
        self.native.set_time_limit(limit);
    }
}
