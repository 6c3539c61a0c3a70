//! The Clarabel backend: the OCP-QP in Clarabel's sparse conic form.
//!
//! `min 1/2 z'Pz + p'z  s.t.  A z + s = b,  s in K` with `K = ZeroCone(dynamics and x_0) x
//! NonnegativeCone(box rows, soft-bound rows, slack signs)`, built by the private `sparse` module.
//! Clarabel is a general interior-point solver: robust, a reference for the native solver,
//! not fast on this structure. It builds (allocates) its problem on every solve and ignores
//! the warm start (its homogeneous embedding does not use one).

use super::sparse::SparseQp;
use super::{BackendSettingsError, OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use std::time::{Duration, Instant};

/// Errors in Clarabel settings.
pub type ClarabelSettingsError = BackendSettingsError;

/// Settings of [`ClarabelSolver`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClarabelSettings {
    /// Feasibility and (absolute and relative) gap tolerance.
    pub tol: f64,
    /// Interior-point iteration cap (default 200).
    pub max_iter: u32,
    /// Stop with `TimeLimit` when a solve exceeds this (default none).
    pub time_limit: Option<Duration>,
    /// The sparse LDL factorisation of Clarabel's KKT systems (default QDLDL).
    pub ldl: ClarabelLdl,
}

/// Which sparse LDL Clarabel factorises with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClarabelLdl {
    /// QDLDL, Clarabel's built-in (the default).
    #[default]
    Qdldl,
    /// faer's sparse LDL (cargo feature `clarabel-faer`; it builds its own faer version).
    Faer,
}

impl Default for ClarabelSettings {
    fn default() -> Self {
        Self {
            tol: 1e-8,
            max_iter: 200,
            time_limit: None,
            ldl: ClarabelLdl::Qdldl,
        }
    }
}

impl ClarabelSettings {
    /// Check every setting's range.
    pub fn validate(&self) -> Result<(), ClarabelSettingsError> {
        BackendSettingsError::check("tolerance", self.tol, self.max_iter)?;
        if self.ldl == ClarabelLdl::Faer && !cfg!(feature = "clarabel-faer") {
            return Err(BackendSettingsError::Unavailable(
                "Clarabel's faer LDL needs the cargo feature `clarabel-faer`",
            ));
        }
        Ok(())
    }
}

/// Solves an OCP-QP with Clarabel.
#[derive(Debug, Clone, Default)]
pub struct ClarabelSolver {
    settings: ClarabelSettings,
}

impl ClarabelSolver {
    /// A solver with validated settings.
    pub fn new(settings: ClarabelSettings) -> Result<Self, ClarabelSettingsError> {
        settings.validate()?;
        Ok(Self { settings })
    }

    /// The settings in use.
    pub fn settings(&self) -> &ClarabelSettings {
        &self.settings
    }
}

/// Map Clarabel's status to ours. "Almost" statuses (reduced accuracy) are not claimed as
/// solved / infeasible: they become `NumericalError`.
fn map_status(s: SolverStatus) -> QpStatus {
    match s {
        SolverStatus::Solved => QpStatus::Solved,
        SolverStatus::PrimalInfeasible | SolverStatus::DualInfeasible => QpStatus::Infeasible,
        SolverStatus::MaxIterations => QpStatus::MaxIterations,
        SolverStatus::MaxTime => QpStatus::TimeLimit,
        _ => QpStatus::NumericalError,
    }
}

impl<const NX: usize, const NU: usize> QpSolver<NX, NU> for ClarabelSolver {
    fn solve(
        &mut self,
        qp: &OcpQp<NX, NU>,
        _warm: Option<&OcpSolution<NX, NU>>,
        sol: &mut OcpSolution<NX, NU>,
    ) -> QpInfo {
        let t0 = Instant::now();
        let sp = SparseQp::build(qp);
        let p = CscMatrix::new(
            sp.n,
            sp.n,
            sp.p.colptr.clone(),
            sp.p.rowval.clone(),
            sp.p.nzval.clone(),
        );
        let a = CscMatrix::new(
            sp.a.m,
            sp.n,
            sp.a.colptr.clone(),
            sp.a.rowval.clone(),
            sp.a.nzval.clone(),
        );
        let cones = [
            SupportedConeT::ZeroConeT(sp.m_eq),
            SupportedConeT::NonnegativeConeT(sp.m_in()),
        ];
        let st = &self.settings;
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(st.max_iter)
            .time_limit(st.time_limit.map_or(f64::INFINITY, |d| d.as_secs_f64()))
            .tol_feas(st.tol)
            .tol_gap_abs(st.tol)
            .tol_gap_rel(st.tol)
            .presolve_enable(false)
            .direct_solve_method(
                match st.ldl {
                    ClarabelLdl::Qdldl => "qdldl",
                    ClarabelLdl::Faer => "faer",
                }
                .to_string(),
            )
            .build()
            .expect("settings validated at construction");
        let cones_ref: &[SupportedConeT<f64>] = if sp.m_in() == 0 { &cones[..1] } else { &cones };
        let mut solver = match DefaultSolver::new(&p, &sp.pv, &a, &sp.b, cones_ref, settings) {
            Ok(s) => s,
            Err(_) => return QpInfo::numerical_error(t0.elapsed()),
        };
        solver.solve();
        let s = &solver.solution;
        let status = map_status(s.status);
        if s.x.iter().chain(s.z.iter()).any(|v| !v.is_finite()) {
            return QpInfo::numerical_error(t0.elapsed());
        }
        sp.extract(&s.x, &s.z, sol);
        let (primal_residual, dual_residual, objective) = if status == QpStatus::Infeasible {
            // The returned point is a certificate, not a solution.
            (f64::INFINITY, f64::INFINITY, f64::NAN)
        } else {
            (
                qp.primal_residual(sol),
                sp.dual_residual(&s.x, &s.z),
                qp.objective(sol),
            )
        };
        QpInfo {
            status,
            iterations: s.iterations as usize,
            solve_time: t0.elapsed(),
            primal_residual,
            dual_residual,
            objective,
        }
    }

    fn name(&self) -> &'static str {
        "clarabel"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_errors_name_the_setting() {
        let bad = |s| ClarabelSolver::new(s).unwrap_err().to_string();
        let tol = ClarabelSettings {
            tol: 2.0,
            ..Default::default()
        };
        assert_eq!(bad(tol), "tolerance must be finite and in (0, 1), got 2");
        let it = ClarabelSettings {
            max_iter: 0,
            ..Default::default()
        };
        assert_eq!(bad(it), "max_iter must be at least 1");
        let faer = ClarabelSettings {
            ldl: ClarabelLdl::Faer,
            ..Default::default()
        };
        assert_eq!(
            ClarabelSolver::new(faer).is_ok(),
            cfg!(feature = "clarabel-faer")
        );
    }

    /// faer's LDL and QDLDL factorise the same KKT systems: the same iterates up to rounding.
    #[cfg(feature = "clarabel-faer")]
    #[test]
    fn faer_and_qdldl_give_the_same_solution() {
        let qp = super::super::examples::pendulum_qp(250, 100);
        let solve = |ldl| {
            let mut sol = OcpSolution::new(250);
            let s = ClarabelSettings {
                ldl,
                ..Default::default()
            };
            let i = ClarabelSolver::new(s).unwrap().solve(&qp, None, &mut sol);
            (i, sol)
        };
        let (iq, sq) = solve(ClarabelLdl::Qdldl);
        let (if_, sf) = solve(ClarabelLdl::Faer);
        assert_eq!(
            (iq.status, if_.status),
            (QpStatus::Solved, QpStatus::Solved)
        );
        assert_eq!(iq.iterations, if_.iterations);
        assert!(
            sf.primal_rel_diff(&sq) < 1e-6,
            "{}",
            sf.primal_rel_diff(&sq)
        );
        assert!((iq.objective - if_.objective).abs() <= 1e-8 * iq.objective.abs().max(1.0));
    }
}
