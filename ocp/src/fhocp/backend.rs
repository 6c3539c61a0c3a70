//! The FHOCP's default QP backend: the native Riccati interior-point solver, with Clarabel
//! as a fallback for any subproblem the native solver does not report `Solved`.
//!
//! Why: the native solver (`crate::qp::RiccatiIpm`) is several times faster per subproblem
//! than Clarabel, and in one measured state of it (working tree of 2026-12-13 19:41 UTC) it
//! solved every SQP subproblem of the report's problem from the alpha ramp (363 SQP
//! iterations, all `Solved`, 4.5 s against 7.4 s with Clarabel); in a later state it
//! stopped with a non-`Solved` status on the first subproblem. It is under active
//! development, so a non-`Solved` status costs one Clarabel solve of the same QP instead of
//! a failed SQP. An `Infeasible` report is also re-checked by Clarabel (the conic solver's
//! certificate is the trusted one).

use crate::qp::{ClarabelSolver, OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, RiccatiIpm};

/// Native first, Clarabel when the native status is not `Solved`.
pub struct NativeWithFallback {
    native: RiccatiIpm<4, 1>,
    fallback: ClarabelSolver,
    /// Subproblems the native solver did not solve (diagnostics).
    pub fallbacks: usize,
}

impl NativeWithFallback {
    /// Workspace sized for `n` intervals.
    pub fn new(n: usize) -> Self {
        Self {
            native: RiccatiIpm::new(n),
            fallback: ClarabelSolver::default(),
            fallbacks: 0,
        }
    }
}

impl QpSolver<4, 1> for NativeWithFallback {
    fn solve(
        &mut self,
        qp: &OcpQp<4, 1>,
        warm: Option<&OcpSolution<4, 1>>,
        sol: &mut OcpSolution<4, 1>,
    ) -> QpInfo {
        let info = self.native.solve(qp, warm, sol);
        if info.status == QpStatus::Solved {
            return info;
        }
        self.fallbacks += 1;
        let mut fb = self.fallback.solve(qp, warm, sol);
        fb.iterations += info.iterations;
        fb.solve_time += info.solve_time;
        fb
    }

    fn name(&self) -> &'static str {
        "riccati+clarabel"
    }
}
