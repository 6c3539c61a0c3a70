//! The one solver chain: stages tried in order on the same QP, each while a budget lasts, and
//! the time-limited solver ([`BudgetedSolver`]) it is made of.
//!
//! Two configurations are used: the FHOCP's [`NativeWithFallback`] (the Riccati IPM, then
//! Clarabel) and the real-time MPC's [`NativeWithRescue`] (the warm-started active set, then
//! the IPM, then Clarabel). Both are a [`SolverChain`] over a tuple of [`ChainStage`]s: the
//! stages are stored by type (no boxing, typed access to each solver), and the chain's logic
//! is written once over `&mut dyn BudgetedSolver`.
//!
//! Why a chain: the native solvers are several times faster than Clarabel on this structure
//! but can stop short (an iteration cap, a time limit, a stalled IPM, a failed verification:
//! each a typed status, never a wrong `Solved`). A later stage then solves the same QP from
//! scratch, so a non-`Solved` end costs one more solve instead of a failed SQP or tick.
//!
//! Budget: without a limit every stage may run. With one, stage `k` gets `share_k` of what is
//! left of the budget when it starts ([`ChainStage::share`]; 1 for all but the MPC's active
//! set), and a stage that would start with nothing left does not run: the chain reports the
//! previous stage's end ([`Verdict`] says with which status).

use super::{
    ActiveSetSettings, ClarabelSettings, ClarabelSolver, OcpQp, OcpSolution, QpInfo, QpSolver,
    QpStatus, RiccatiActiveSet, RiccatiIpm,
};
use std::time::{Duration, Instant};

/// A QP solver with a time limit a caller can set before each solve (the MPC sets it to its
/// tick's budget, a chain to what is left of its own). Setting it must not allocate.
pub trait BudgetedSolver<const NX: usize = 4, const NU: usize = 1>: QpSolver<NX, NU> {
    /// Stop (with `QpStatus::TimeLimit`) after `limit`; `None` = no limit.
    fn set_time_limit(&mut self, limit: Option<Duration>);
}

/// A boxed backend chosen at run time (CLI `--backend`, scenario files).
pub type DynSolver<const NX: usize = 4, const NU: usize = 1> =
    Box<dyn BudgetedSolver<NX, NU> + Send>;

impl<const NX: usize, const NU: usize> BudgetedSolver<NX, NU> for ClarabelSolver {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        let s = ClarabelSettings {
            time_limit: limit,
            ..*self.settings()
        };
        // the settings were valid and only the time limit changed
        *self = ClarabelSolver::new(s).expect("valid Clarabel settings");
    }
}

impl<const NX: usize, const NU: usize> BudgetedSolver<NX, NU> for RiccatiIpm<NX, NU> {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        RiccatiIpm::set_time_limit(self, limit);
    }
}

impl<const NX: usize, const NU: usize> BudgetedSolver<NX, NU> for RiccatiActiveSet<NX, NU> {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        RiccatiActiveSet::set_time_limit(self, limit);
    }
}

#[cfg(feature = "osqp")]
impl<const NX: usize, const NU: usize> BudgetedSolver<NX, NU> for super::OsqpSolver {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        let s = super::OsqpSettings {
            time_limit: limit,
            ..*self.settings()
        };
        *self = super::OsqpSolver::new(s).expect("valid OSQP settings");
    }
}

impl<const NX: usize, const NU: usize, S: QpSolver<NX, NU> + ?Sized> QpSolver<NX, NU> for Box<S> {
    fn solve(
        &mut self,
        qp: &OcpQp<NX, NU>,
        warm: Option<&OcpSolution<NX, NU>>,
        sol: &mut OcpSolution<NX, NU>,
    ) -> QpInfo {
        (**self).solve(qp, warm, sol)
    }
    fn prepare(&mut self, qp: &OcpQp<NX, NU>, warm: Option<&OcpSolution<NX, NU>>) {
        (**self).prepare(qp, warm)
    }
    fn name(&self) -> &'static str {
        (**self).name()
    }
}

impl<const NX: usize, const NU: usize, S: BudgetedSolver<NX, NU> + ?Sized> BudgetedSolver<NX, NU>
    for Box<S>
{
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        (**self).set_time_limit(limit)
    }
}

/// What a stage's end says about the QP: whether it ends the chain, and what the chain
/// reports when the budget is gone before the next stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Only `Solved` ends the chain; any other end (an `Infeasible` too) hands the QP on. With
    /// no budget left for the next stage the chain reports `TimeLimit`: the stage's own
    /// failure says nothing about the QP (the active set's `Infeasible` is an exact-penalty
    /// verdict, not a certificate; the FHOCP re-checks the IPM's with Clarabel).
    SolvedOnly,
    /// `Solved` and `Infeasible` (a certificate: a property of the QP, which a later stage
    /// cannot change) end the chain; any other end hands the QP on, and is what the chain
    /// reports when no budget is left for the next stage.
    Certificate,
}

impl Verdict {
    fn ends_chain(self, s: QpStatus) -> bool {
        match self {
            Verdict::SolvedOnly => s == QpStatus::Solved,
            Verdict::Certificate => matches!(s, QpStatus::Solved | QpStatus::Infeasible),
        }
    }
}

/// One stage of a [`SolverChain`]: a solver, how its end is read, its share of the budget and
/// what it did (counted since construction).
#[derive(Debug, Clone)]
pub struct ChainStage<S: ?Sized> {
    verdict: Verdict,
    share: f64,
    enabled: bool,
    handed_over: usize,
    rescued: usize,
    /// The stage's solver (its time limit is the chain's to set).
    pub solver: S,
}

impl<S> ChainStage<S> {
    /// `solver` with the whole of what is left of the budget.
    pub fn new(solver: S, verdict: Verdict) -> Self {
        Self {
            verdict,
            share: 1.0,
            enabled: true,
            handed_over: 0,
            rescued: 0,
            solver,
        }
    }
}

impl<S: ?Sized> ChainStage<S> {
    /// Share of what is left of the budget this stage may use, in `[1e-3, 1]`.
    pub fn share(&self) -> f64 {
        self.share
    }
    /// Set the share; values outside `[1e-3, 1]` are clamped into it, NaN gives `default`.
    fn set_share(&mut self, share: f64, default: f64) {
        self.share = if share.is_nan() {
            default
        } else {
            share.clamp(1e-3, 1.0)
        };
    }
    /// Solves an earlier stage did not end and handed to this one.
    pub fn handed_over(&self) -> usize {
        self.handed_over
    }
    /// Of those, the ones this stage solved.
    pub fn rescued(&self) -> usize {
        self.rescued
    }
    /// False when the chain skips this stage.
    pub fn enabled(&self) -> bool {
        self.enabled
    }
}

/// The stages of a chain, in order: a tuple of [`ChainStage`]s.
pub trait Stages<const NX: usize, const NU: usize> {
    /// How many stages.
    fn count(&self) -> usize;
    /// Stage `k < count()`.
    fn stage(&mut self, k: usize) -> &mut ChainStage<dyn BudgetedSolver<NX, NU>>;
}

macro_rules! stages_tuple {
    ($n:expr; $($t:ident $i:tt),+) => {
        impl<const NX: usize, const NU: usize, $($t: BudgetedSolver<NX, NU> + 'static),+>
            Stages<NX, NU> for ($(ChainStage<$t>,)+)
        {
            fn count(&self) -> usize {
                $n
            }
            fn stage(&mut self, k: usize) -> &mut ChainStage<dyn BudgetedSolver<NX, NU>> {
                match k {
                    $($i => &mut self.$i,)+
                    _ => panic!("stage {k} of a {}-stage chain", $n),
                }
            }
        }
    };
}
stages_tuple!(2; A 0, B 1);
stages_tuple!(3; A 0, B 1, C 2);

/// Stages tried in order on the same QP (see the module documentation).
#[derive(Debug, Clone)]
pub struct SolverChain<L> {
    /// The stages (a tuple of [`ChainStage`]s).
    pub stages: L,
    limit: Option<Duration>,
    name: &'static str,
}

impl<L> SolverChain<L> {
    /// A chain of `stages`, called `name` in logs and results, without a time limit.
    pub fn from_stages(stages: L, name: &'static str) -> Self {
        Self {
            stages,
            limit: None,
            name,
        }
    }
    /// The chain's time limit (`None`: every stage may run to its own end).
    pub fn time_limit(&self) -> Option<Duration> {
        self.limit
    }
}

impl<L> SolverChain<L> {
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

impl<const NX: usize, const NU: usize, L: Stages<NX, NU>> QpSolver<NX, NU> for SolverChain<L> {
    /// Prepares the first enabled stage: the one that runs when the sample comes (a later
    /// stage solves from scratch).
    fn prepare(&mut self, qp: &OcpQp<NX, NU>, warm: Option<&OcpSolution<NX, NU>>) {
        for k in 0..self.stages.count() {
            let st = self.stages.stage(k);
            if st.enabled {
                st.solver.prepare(qp, warm);
                return;
            }
        }
    }

    fn solve(
        &mut self,
        qp: &OcpQp<NX, NU>,
        warm: Option<&OcpSolution<NX, NU>>,
        sol: &mut OcpSolution<NX, NU>,
    ) -> QpInfo {
        let t0 = Instant::now();
        let mut iterations = 0;
        // The last stage that ran, with how its end is read.
        let mut last: Option<(QpInfo, Verdict)> = None;
        let n = self.stages.count();
        for k in 0..n {
            if !self.stages.stage(k).enabled {
                continue;
            }
            let left = if last.is_some() {
                match self.left(t0) {
                    Ok(left) => left,
                    Err(()) => break,
                }
            } else {
                self.limit
            };
            let st = self.stages.stage(k);
            st.solver.set_time_limit(left.map(|l| portion(l, st.share)));
            if last.is_some() {
                st.handed_over += 1;
            }
            let mut i = st.solver.solve(qp, warm, sol);
            i.iterations += iterations;
            iterations = i.iterations;
            i.solve_time = t0.elapsed();
            let ends = st.verdict.ends_chain(i.status) || k + 1 == n;
            if last.is_some() && i.status == QpStatus::Solved {
                st.rescued += 1;
            }
            if ends {
                return i;
            }
            last = Some((i, st.verdict));
        }
        // The budget ran out before the next stage (or no stage is enabled).
        let Some((mut i, verdict)) = last else {
            return QpInfo::numerical_error(t0.elapsed());
        };
        i.solve_time = t0.elapsed();
        if verdict == Verdict::SolvedOnly {
            i.status = QpStatus::TimeLimit;
        }
        i
    }

    fn name(&self) -> &'static str {
        self.name
    }
}

impl<const NX: usize, const NU: usize, L: Stages<NX, NU>> BudgetedSolver<NX, NU>
    for SolverChain<L>
{
    /// The chain's budget; each stage gets its share of it now, and of what is left when it
    /// starts.
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        self.limit = limit;
        for k in 0..self.stages.count() {
            let st = self.stages.stage(k);
            st.solver
                .set_time_limit(limit.map(|l| portion(l, st.share)));
        }
    }
}

/// `share` of `l` (exactly `l` for the whole: `mul_f64` goes through f64 seconds).
fn portion(l: Duration, share: f64) -> Duration {
    if share == 1.0 {
        l
    } else {
        l.mul_f64(share)
    }
}

/// The FHOCP's default QP backend: the native Riccati IPM, then Clarabel for any subproblem
/// the IPM does not report `Solved`. An `Infeasible` from the IPM is re-checked by Clarabel
/// (the conic solver's certificate is the one the SQP trusts). No budget.
pub type NativeWithFallback =
    SolverChain<(ChainStage<RiccatiIpm<4, 1>>, ChainStage<ClarabelSolver>)>;

impl NativeWithFallback {
    /// Workspace sized for `n` intervals.
    pub fn new(n: usize) -> Self {
        SolverChain::from_stages(
            (
                ChainStage::new(RiccatiIpm::new(n), Verdict::SolvedOnly),
                ChainStage::new(ClarabelSolver::default(), Verdict::Certificate),
            ),
            "riccati+clarabel",
        )
    }
    /// Subproblems the native solver did not solve (handed to Clarabel).
    pub fn fallbacks(&self) -> usize {
        self.stages.1.handed_over
    }
}

/// Iteration cap of the real-time chain's active set. It is a warm-start method whose cost
/// grows with the working-set changes (one factorisation each, 5-10 us), while the IPM's cost
/// (hundreds of us) does not depend on the start: along a swing-up every tick needs about one
/// change, but long saturated arcs (the |V| <= 5 V stress of `mpc/benches/ltv_mpc.rs`) need
/// tens, and there a small cap that hands such ticks to the IPM early has the shorter tail
/// (the figures: `docs/benchmarks.md`, "The MPC chain's active-set cap").
pub const ACTIVE_MAX_ITER: usize = 20;

/// Default share of the budget the real-time chain's active set may use: the IPM takes
/// 0.2-0.4 ms on the N = 50 QPs, so it still fits in the rest of a 1 ms budget.
pub const ACTIVE_SHARE: f64 = 0.3;

/// The real-time MPC's chain: the warm-started Riccati active set (optional), the native
/// Riccati IPM, then Clarabel, each only while the tick's budget lasts.
///
/// Why this order: the active set starts from the working set the nominal trajectory
/// predicts (the previous solution shifted), so most ticks cost one factorisation (done in
/// [`QpSolver::prepare`], before the sample) and one forward sweep. When it cannot finish, the
/// IPM solves the same QP from scratch, and Clarabel is the last resort (about 10 iterations
/// on the QPs where the IPM was seen to stall: `mpc/tests/ltv_data/riccati_*.json`). The active
/// set gets only a share of the budget ([`ACTIVE_SHARE`]) and an iteration cap
/// ([`ACTIVE_MAX_ITER`]) so that on a QP far from its start working set (a reset, a large
/// disturbance) the IPM still finds time. The IPM's `Infeasible` is a certificate here (as
/// good as Clarabel's), so it ends the tick.
pub type NativeWithRescue = SolverChain<(
    ChainStage<RiccatiActiveSet<4, 1>>,
    ChainStage<RiccatiIpm<4, 1>>,
    ChainStage<ClarabelSolver>,
)>;

impl NativeWithRescue {
    /// Workspace for horizon `n`: active set (capped at [`ACTIVE_MAX_ITER`]), IPM, Clarabel.
    pub fn new(n: usize) -> Self {
        Self::with_active_set(
            n,
            ActiveSetSettings {
                max_iter: ACTIVE_MAX_ITER,
                ..Default::default()
            },
        )
        .expect("valid settings")
    }

    /// The chain with the active set at `settings` (the rest as in [`NativeWithRescue::new`]).
    pub fn with_active_set(
        n: usize,
        settings: ActiveSetSettings,
    ) -> Result<Self, super::ActiveSetSettingsError> {
        let mut active = ChainStage::new(
            RiccatiActiveSet::with_settings(n, settings)?,
            Verdict::SolvedOnly,
        );
        active.share = ACTIVE_SHARE;
        Ok(SolverChain::from_stages(
            (
                active,
                ChainStage::new(RiccatiIpm::new(n), Verdict::Certificate),
                ChainStage::new(
                    ClarabelSolver::new(ClarabelSettings::default())
                        .expect("default settings are valid"),
                    Verdict::Certificate,
                ),
            ),
            "active-set+riccati+clarabel",
        ))
    }

    /// The IPM-first chain (IPM, then Clarabel), without the active set.
    pub fn ipm_first(n: usize) -> Self {
        let mut c = Self::new(n);
        c.stages.0.enabled = false;
        c.name = "riccati+clarabel";
        c
    }

    /// Share of the budget the active set may use (default [`ACTIVE_SHARE`]). Values outside
    /// `[1e-3, 1]` are clamped into it; NaN gives the default.
    pub fn set_active_share(&mut self, share: f64) {
        self.stages.0.set_share(share, ACTIVE_SHARE);
        self.set_time_limit(self.limit);
    }

    /// Share of the tick's time budget the active set may use (in `[1e-3, 1]`).
    pub fn active_share(&self) -> f64 {
        self.stages.0.share
    }

    /// The active set (the first stage), `None` in the IPM-first chain.
    pub fn active_set(&self) -> Option<&RiccatiActiveSet<4, 1>> {
        self.stages.0.enabled.then_some(&self.stages.0.solver)
    }

    /// The native Riccati IPM (the second stage).
    pub fn ipm(&self) -> &RiccatiIpm<4, 1> {
        &self.stages.1.solver
    }

    /// How many solves the IPM took over from the active set and solved.
    pub fn ipm_rescues(&self) -> usize {
        self.stages.1.rescued
    }

    /// How many solves Clarabel rescued.
    pub fn rescues(&self) -> usize {
        self.stages.2.rescued
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Verdict::{Certificate, SolvedOnly};

    /// A stage that ends with a scripted status after `iters` iterations, optionally taking
    /// `busy` of wall time, and records the time limit it was given.
    struct Scripted {
        status: QpStatus,
        iters: usize,
        busy: Duration,
        limit: Option<Duration>,
        solves: usize,
        prepared: usize,
    }

    fn scripted(status: QpStatus, iters: usize) -> Scripted {
        Scripted {
            status,
            iters,
            busy: Duration::ZERO,
            limit: None,
            solves: 0,
            prepared: 0,
        }
    }

    impl QpSolver<4, 1> for Scripted {
        fn solve(
            &mut self,
            _qp: &OcpQp<4, 1>,
            _warm: Option<&OcpSolution<4, 1>>,
            _sol: &mut OcpSolution<4, 1>,
        ) -> QpInfo {
            let t0 = Instant::now();
            while t0.elapsed() < self.busy {}
            self.solves += 1;
            QpInfo {
                status: self.status,
                iterations: self.iters,
                solve_time: t0.elapsed(),
                primal_residual: 0.0,
                dual_residual: 0.0,
                objective: 0.0,
            }
        }
        fn prepare(&mut self, _qp: &OcpQp<4, 1>, _warm: Option<&OcpSolution<4, 1>>) {
            self.prepared += 1;
        }
        fn name(&self) -> &'static str {
            "scripted"
        }
    }

    impl BudgetedSolver for Scripted {
        fn set_time_limit(&mut self, limit: Option<Duration>) {
            self.limit = limit;
        }
    }

    type Three = SolverChain<(
        ChainStage<Scripted>,
        ChainStage<Scripted>,
        ChainStage<Scripted>,
    )>;

    fn three(s: [QpStatus; 3], first: Verdict, second: Verdict) -> Three {
        SolverChain::from_stages(
            (
                ChainStage::new(scripted(s[0], 1), first),
                ChainStage::new(scripted(s[1], 10), second),
                ChainStage::new(scripted(s[2], 100), SolvedOnly),
            ),
            "three",
        )
    }

    fn run(c: &mut Three) -> QpInfo {
        let qp = OcpQp::<4, 1>::new(3);
        let mut sol = OcpSolution::new(3);
        c.solve(&qp, None, &mut sol)
    }

    #[test]
    fn the_first_stage_that_ends_the_chain_answers_with_the_iterations_of_all() {
        use QpStatus::*;
        // Solved at once: later stages never run.
        let mut c = three([Solved, Solved, Solved], SolvedOnly, Certificate);
        let i = run(&mut c);
        assert_eq!((i.status, i.iterations), (Solved, 1));
        assert_eq!((c.stages.1.solver.solves, c.stages.2.solver.solves), (0, 0));
        // The first stage's Infeasible is no verdict; the second's certificate is.
        let mut c = three([Infeasible, Infeasible, Solved], SolvedOnly, Certificate);
        let i = run(&mut c);
        assert_eq!((i.status, i.iterations), (Infeasible, 11));
        assert_eq!(c.stages.2.solver.solves, 0);
        assert_eq!((c.stages.1.handed_over(), c.stages.1.rescued()), (1, 0));
        // The same second stage read as SolvedOnly hands on to the last, which rescues.
        let mut c = three([MaxIterations, Infeasible, Solved], SolvedOnly, SolvedOnly);
        let i = run(&mut c);
        assert_eq!((i.status, i.iterations), (Solved, 111));
        assert_eq!((c.stages.2.handed_over(), c.stages.2.rescued()), (1, 1));
        // The last stage answers whatever it ends with.
        let mut c = three(
            [TimeLimit, NumericalError, MaxIterations],
            SolvedOnly,
            Certificate,
        );
        assert_eq!(run(&mut c).status, MaxIterations);
        assert_eq!(c.stages.2.rescued(), 0);
    }

    #[test]
    fn a_disabled_stage_is_skipped_and_the_first_enabled_one_is_prepared() {
        use QpStatus::*;
        let mut c = three([Solved, NumericalError, Solved], SolvedOnly, SolvedOnly);
        c.stages.0.enabled = false;
        let qp = OcpQp::<4, 1>::new(3);
        c.prepare(&qp, None);
        assert_eq!(
            (c.stages.0.solver.prepared, c.stages.1.solver.prepared),
            (0, 1)
        );
        let i = run(&mut c);
        assert_eq!((i.status, i.iterations), (Solved, 110));
        assert_eq!(c.stages.0.solver.solves, 0);
        // the second stage ran first: Clarabel's rescue is one, the second's is none
        assert_eq!((c.stages.1.handed_over(), c.stages.2.rescued()), (0, 1));
    }

    #[test]
    fn each_stage_gets_its_share_of_what_is_left_and_none_starts_without_budget() {
        use QpStatus::*;
        let mut c = three(
            [MaxIterations, NumericalError, Solved],
            SolvedOnly,
            Certificate,
        );
        c.stages.0.set_share(0.25, 1.0);
        let budget = Duration::from_millis(40);
        c.set_time_limit(Some(budget));
        assert_eq!(c.stages.0.solver.limit, Some(Duration::from_millis(10)));
        assert_eq!(c.stages.1.solver.limit, Some(budget));
        c.stages.0.solver.busy = Duration::from_millis(5);
        let i = run(&mut c);
        assert_eq!(i.status, Solved);
        let l1 = c.stages.1.solver.limit.unwrap();
        let l2 = c.stages.2.solver.limit.unwrap();
        assert!(l1 <= budget - Duration::from_millis(5), "{l1:?}");
        assert!(l2 <= l1 && l2 > Duration::ZERO, "{l2:?} {l1:?}");
        // The budget spent by the first stage: a SolvedOnly stage's end becomes TimeLimit...
        c.stages.0.solver.busy = Duration::from_millis(45);
        let i = run(&mut c);
        assert_eq!((i.status, i.iterations), (TimeLimit, 1));
        assert!(i.solve_time >= Duration::from_millis(45));
        // ...and a Certificate stage's own end stands.
        c.stages.0.solver.busy = Duration::ZERO;
        c.stages.1.solver.busy = Duration::from_millis(45);
        let i = run(&mut c);
        assert_eq!((i.status, i.iterations), (NumericalError, 11));
        assert_eq!(c.stages.2.solver.solves, 1);
        // Without a budget every stage may run to its end.
        c.set_time_limit(None);
        assert_eq!(c.stages.1.solver.limit, None);
        assert_eq!(run(&mut c).status, Solved);
    }

    #[test]
    fn the_named_chains_keep_their_names_and_budget_shares() {
        let mut r = NativeWithRescue::new(10);
        assert_eq!(r.name(), "active-set+riccati+clarabel");
        assert_eq!(r.active_set().unwrap().settings().max_iter, ACTIVE_MAX_ITER);
        r.set_time_limit(Some(Duration::from_micros(1000)));
        assert_eq!(
            r.active_set().unwrap().settings().time_limit,
            Some(Duration::from_micros(300))
        );
        assert_eq!(
            r.ipm().settings().time_limit,
            Some(Duration::from_micros(1000))
        );
        r.set_active_share(f64::NAN);
        assert_eq!(r.active_share(), ACTIVE_SHARE);
        r.set_active_share(0.5);
        assert_eq!(
            r.active_set().unwrap().settings().time_limit,
            Some(Duration::from_micros(500))
        );
        r.set_active_share(7.0);
        assert_eq!(r.active_share(), 1.0);
        let r = NativeWithRescue::ipm_first(10);
        assert_eq!(r.name(), "riccati+clarabel");
        assert!(r.active_set().is_none());
        let f = NativeWithFallback::new(10);
        assert_eq!(
            (f.name(), f.fallbacks(), f.time_limit()),
            ("riccati+clarabel", 0, None)
        );
    }

    #[test]
    fn the_fhocp_chain_hands_a_stopped_ipm_solve_to_clarabel() {
        // An IPM capped at one iteration cannot finish; Clarabel solves the same QP.
        let qp = super::super::examples::pendulum_qp(30, 15);
        let mut f = NativeWithFallback::new(30);
        f.stages.0.solver = RiccatiIpm::with_settings(
            30,
            super::super::RiccatiSettings {
                max_iter: 1,
                ..Default::default()
            },
        )
        .unwrap();
        let mut sol = OcpSolution::new(30);
        let i = f.solve(&qp, None, &mut sol);
        assert_eq!(i.status, QpStatus::Solved, "{i:?}");
        assert_eq!((f.fallbacks(), f.stages.1.rescued()), (1, 1));
        let mut r = OcpSolution::new(30);
        let c = ClarabelSolver::default().solve(&qp, None, &mut r);
        assert_eq!(c.status, QpStatus::Solved);
        assert!(i.iterations > c.iterations);
        assert!(sol.primal_rel_diff(&r) < 1e-9);
    }
}
