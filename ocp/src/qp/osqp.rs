//! The OSQP backend (cargo feature `osqp`): the OCP-QP as `l <= A z <= u`.
//!
//! The flattened QP of the private `sparse` module is passed as is: equality rows with `l = u`, the
//! one-sided bound rows with `l = -inf`. OSQP (ADMM) is accurate only to its `eps` unless
//! solution polishing succeeds, so it runs with polishing on. It sets up (allocates) its
//! problem on every solve; a warm start is passed to OSQP's `warm_start` (primal from `x, u`
//! and the optimal slacks, equality duals from `lam`).
//!
//! Building: `osqp` 0.6 (OSQP C 0.6.x) is used because `osqp-sys` 0.6 ships the complete OSQP C
//! sources, QDLDL and AMD included, inside the crate; the build needs only a C compiler and
//! `cmake`, no network access (`osqp-sys` 1.0 fetches QDLDL from GitHub at CMake configure time).

use super::sparse::SparseQp;
use super::{BackendSettingsError, OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus};
use osqp::{CscMatrix, Problem, Settings, Status};
use std::borrow::Cow;
use std::time::{Duration, Instant};

/// OSQP treats bounds beyond this as infinite.
const OSQP_INF: f64 = 1e30;

/// Errors in [`OsqpSettings`].
pub type OsqpSettingsError = BackendSettingsError;

/// Settings of [`OsqpSolver`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OsqpSettings {
    /// Absolute and relative tolerance (`eps_abs = eps_rel`).
    pub eps: f64,
    /// ADMM iteration cap (default 20 000).
    pub max_iter: u32,
    /// Polish the ADMM solution by solving the equality-constrained QP on its active set
    /// (default true: more accurate multipliers).
    pub polish: bool,
    /// Stop with `TimeLimit` when a solve exceeds this (default none).
    pub time_limit: Option<Duration>,
}

impl Default for OsqpSettings {
    fn default() -> Self {
        Self {
            eps: 1e-6,
            max_iter: 20_000,
            polish: true,
            time_limit: None,
        }
    }
}

impl OsqpSettings {
    /// Check every setting's range.
    pub fn validate(&self) -> Result<(), OsqpSettingsError> {
        BackendSettingsError::check("eps", self.eps, self.max_iter)
    }
}

/// Solves an OCP-QP with OSQP.
#[derive(Debug, Clone, Default)]
pub struct OsqpSolver {
    settings: OsqpSettings,
}

impl OsqpSolver {
    /// A solver with validated settings.
    pub fn new(settings: OsqpSettings) -> Result<Self, OsqpSettingsError> {
        settings.validate()?;
        Ok(Self { settings })
    }
    /// The settings in use.
    pub fn settings(&self) -> &OsqpSettings {
        &self.settings
    }
}

impl<const NX: usize, const NU: usize> QpSolver<NX, NU> for OsqpSolver {
    fn solve(
        &mut self,
        qp: &OcpQp<NX, NU>,
        warm: Option<&OcpSolution<NX, NU>>,
        sol: &mut OcpSolution<NX, NU>,
    ) -> QpInfo {
        let t0 = Instant::now();
        let sp = SparseQp::build(qp);
        let p = CscMatrix {
            nrows: sp.n,
            ncols: sp.n,
            indptr: Cow::Borrowed(&sp.p.colptr),
            indices: Cow::Borrowed(&sp.p.rowval),
            data: Cow::Borrowed(&sp.p.nzval),
        };
        let a = CscMatrix {
            nrows: sp.a.m,
            ncols: sp.n,
            indptr: Cow::Borrowed(&sp.a.colptr),
            indices: Cow::Borrowed(&sp.a.rowval),
            data: Cow::Borrowed(&sp.a.nzval),
        };
        let l: Vec<f64> = (0..sp.a.m)
            .map(|i| if i < sp.m_eq { sp.b[i] } else { -OSQP_INF })
            .collect();
        let u: Vec<f64> = sp.b.iter().map(|v| v.min(OSQP_INF)).collect();
        let st = &self.settings;
        let mut settings = Settings::default()
            .verbose(false)
            .eps_abs(st.eps)
            .eps_rel(st.eps)
            .eps_prim_inf(1e-6)
            .eps_dual_inf(1e-6)
            .max_iter(st.max_iter)
            .polish(st.polish)
            .polish_refine_iter(10)
            .warm_start(true);
        if let Some(tl) = st.time_limit {
            settings = settings.time_limit(Some(tl));
        }
        let Ok(mut prob) = Problem::new(p, &sp.pv, a, &l, &u, &settings) else {
            return QpInfo::numerical_error(t0.elapsed());
        };
        if let Some(ws) =
            warm.filter(|ws| ws.x.len() == qp.horizon() + 1 && ws.u.len() == qp.horizon())
        {
            let (z, y) = sp.warm_vectors(qp, ws);
            prob.warm_start(&z, &y);
        }
        let res = prob.solve();
        let iterations = res.iter() as usize;
        let (status, s) = match res {
            Status::Solved(s) => (QpStatus::Solved, Some(s)),
            Status::MaxIterationsReached(s) => (QpStatus::MaxIterations, Some(s)),
            Status::TimeLimitReached(s) => (QpStatus::TimeLimit, Some(s)),
            Status::SolvedInaccurate(s) => (QpStatus::NumericalError, Some(s)),
            Status::PrimalInfeasible(_)
            | Status::PrimalInfeasibleInaccurate(_)
            | Status::DualInfeasible(_)
            | Status::DualInfeasibleInaccurate(_) => (QpStatus::Infeasible, None),
            _ => (QpStatus::NumericalError, None),
        };
        let Some(s) = s else {
            return QpInfo {
                status,
                iterations,
                ..QpInfo::numerical_error(t0.elapsed())
            };
        };
        let (z, y) = (s.x(), s.y());
        if z.iter().chain(y.iter()).any(|v| !v.is_finite()) {
            return QpInfo::numerical_error(t0.elapsed());
        }
        sp.extract(z, y, sol);
        QpInfo {
            status,
            iterations,
            solve_time: t0.elapsed(),
            primal_residual: qp.primal_residual(sol),
            dual_residual: sp.dual_residual(z, y),
            objective: qp.objective(sol),
        }
    }

    fn name(&self) -> &'static str {
        "osqp"
    }
}
