//! Typed fallbacks: a solver timeout, a NaN estimate and a state outside the catch set each
//! give the right `Fallback` within the same tick; the failed tick's QP is captured as an
//! artefact that re-solves with another backend to the same answer; and with the LQR applied
//! on the failed ticks (what the supervisor does) the pendulum stays up.

use crate::common::*;
use nalgebra::Vector4;
use qube_mpc::ltv::{
    BudgetedSolver, FallbackReason, LtvMpc, LtvSettings, NativeWithRescue, QpArtefact, Reference,
    TickOutcome,
};
use qube_ocp::qp::{ClarabelSolver, OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus};
use qube_plant::{Model, Params};
use std::f64::consts::PI;
use std::time::Duration;

/// The native solver, but calls listed in `timeouts` end as `TimeLimit` (as if the budget ran
/// out), so a timeout can be injected at a chosen tick.
struct Flaky {
    inner: NativeWithRescue,
    calls: usize,
    timeouts: Vec<usize>,
}

impl QpSolver<4, 1> for Flaky {
    fn solve(
        &mut self,
        qp: &OcpQp<4, 1>,
        warm: Option<&OcpSolution<4, 1>>,
        sol: &mut OcpSolution<4, 1>,
    ) -> QpInfo {
        let mut info = self.inner.solve(qp, warm, sol);
        if self.timeouts.contains(&self.calls) {
            info.status = QpStatus::TimeLimit;
        }
        self.calls += 1;
        info
    }
    fn prepare(&mut self, qp: &OcpQp<4, 1>, warm: Option<&OcpSolution<4, 1>>) {
        self.inner.prepare(qp, warm)
    }
    fn name(&self) -> &'static str {
        "flaky-riccati"
    }
}

impl BudgetedSolver for Flaky {
    fn set_time_limit(&mut self, limit: Option<Duration>) {
        self.inner.set_time_limit(limit)
    }
}

fn settings() -> LtvSettings {
    LtvSettings {
        realtime: false,
        ..Default::default()
    }
}

#[test]
fn injected_timeout_and_nan_fall_back_in_the_tick_and_the_pendulum_stays_up() {
    let m = Model::new(&Params::default());
    let s = settings();
    let flaky = Flaky {
        inner: NativeWithRescue::new(s.horizon),
        calls: 0,
        timeouts: vec![300, 301, 302, 700],
    };
    let mut mpc = LtvMpc::new(m, s, Reference::set_point(&m, 0.0).unwrap(), flaky).unwrap();
    let mut plant = Plant::new(
        &mismatched([0.1, 0.1, 0.1, 0.1]),
        Vector4::new(0.0, PI + 0.05, 0.0, 0.0),
    );
    let mut artefacts = Vec::new();
    let mut reasons = Vec::new();
    let st = run_mpc(&mut mpc, &mut plant, 3.0, 1.0, |i, xh| {
        if i == 500 || i == 501 {
            xh[1] = f64::NAN;
        }
    });
    // replay the run's fallbacks from the stats: timeouts at solver calls 300-302 and 700 are
    // ticks 300-302 and 702 (the two NaN ticks do not reach the solver)
    assert_eq!(st.fallbacks, 6, "{:?}", st.first_fallback);
    assert_eq!(st.first_fallback, Some((300, "Timeout".to_string())));
    assert!(
        st.tail_alpha_err < 5f64.to_radians(),
        "fell: {} deg",
        st.tail_alpha_err.to_degrees()
    );
    assert!(st.max_v <= 10.0);

    // the same, tick by tick, with the outcome and the artefact of each failed tick
    let flaky = Flaky {
        inner: NativeWithRescue::new(s.horizon),
        calls: 0,
        timeouts: vec![5],
    };
    let mut mpc = LtvMpc::new(m, s, Reference::set_point(&m, 0.0).unwrap(), flaky).unwrap();
    let mut x = Vector4::new(0.0, PI + 0.05, 0.0, 0.0);
    mpc.reset(0.0, &x).unwrap();
    for i in 0..10 {
        let xh = if i == 7 {
            Vector4::new(x[0], f64::NAN, x[2], x[3])
        } else {
            x
        };
        let o = mpc.feedback(&xh);
        let u = match o {
            TickOutcome::Solved { u, iterations, .. } => {
                assert!(iterations > 0);
                u
            }
            TickOutcome::Fallback { reason } => {
                reasons.push((i, reason));
                artefacts.push(mpc.capture_artefact());
                0.0
            }
        };
        x = qube_plant::integrate::step(&m, qube_plant::Method::Rk4, &x, u, TS);
        mpc.prepare();
    }
    assert_eq!(
        reasons,
        vec![(5, FallbackReason::Timeout), (7, FallbackReason::NaN)]
    );

    // the timeout artefact: through JSON, re-solved by Riccati and Clarabel, same answer
    let a = QpArtefact::from_json(&artefacts[0].to_json()).unwrap();
    assert_eq!(a, artefacts[0]);
    assert_eq!(a.solver, "flaky-riccati");
    let (i1, s1) = a.replay(&mut NativeWithRescue::new(s.horizon)).unwrap();
    let (i2, s2) = a.replay(&mut ClarabelSolver::default()).unwrap();
    assert_eq!(i1.status, QpStatus::Solved);
    assert_eq!(i2.status, QpStatus::Solved);
    let du = (QpArtefact::first_deviation(&s1) - QpArtefact::first_deviation(&s2)).abs();
    assert!(du < 1e-5, "backends disagree on du_0 by {du}");
    assert!((i1.objective - i2.objective).abs() < 1e-6 * i1.objective.abs().max(1.0));
    // the NaN artefact keeps the NaN estimate readable
    let b = QpArtefact::from_json(&artefacts[1].to_json()).unwrap();
    assert!(b.estimate().unwrap()[1].is_nan());
}

#[test]
fn a_real_time_budget_too_small_for_any_solve_times_out() {
    let m = Model::new(&Params::default());
    // 2 ns: no solver can make it
    let s = LtvSettings {
        budget_fraction: 1e-6,
        ..Default::default()
    };
    let mut mpc = LtvMpc::new(
        m,
        s,
        Reference::set_point(&m, 0.0).unwrap(),
        NativeWithRescue::new(s.horizon),
    )
    .unwrap();
    assert_eq!(mpc.solver().ipm().settings().time_limit, Some(s.budget()));
    let x = Vector4::new(0.0, PI + 0.05, 0.0, 0.0);
    mpc.reset(0.0, &x).unwrap();
    mpc.prepare();
    assert_eq!(
        mpc.feedback(&x),
        TickOutcome::Fallback {
            reason: FallbackReason::Timeout
        }
    );
    // and with the default budget (1 ms) the same tick solves
    let s = LtvSettings::default();
    let mut mpc = LtvMpc::new(
        m,
        s,
        Reference::set_point(&m, 0.0).unwrap(),
        NativeWithRescue::new(s.horizon),
    )
    .unwrap();
    mpc.reset(0.0, &x).unwrap();
    // several attempts: a loaded test machine may preempt one tick beyond 1 ms
    let solved = (0..20).any(|_| matches!(mpc.tick(&x), TickOutcome::Solved { .. }));
    assert!(solved);
}

#[test]
fn a_state_far_from_the_reference_is_outside_the_catch_set() {
    let m = Model::new(&Params::default());
    let s = settings();
    let mut mpc = LtvMpc::new(
        m,
        s,
        Reference::set_point(&m, 0.0).unwrap(),
        NativeWithRescue::new(s.horizon),
    )
    .unwrap();
    let up = Vector4::new(0.0, PI, 0.0, 0.0);
    mpc.reset(0.0, &up).unwrap();
    assert!(mpc.tick(&up).input().is_some());
    // hanging down: 180 deg from the upright on either branch
    let down = Vector4::new(0.0, 0.0, 0.0, 0.0);
    assert_eq!(
        mpc.tick(&down),
        TickOutcome::Fallback {
            reason: FallbackReason::OutsideCatchSet
        }
    );
    // 60 deg off with the default 1.2 rad catch set: still inside
    let off = Vector4::new(0.0, PI - 60f64.to_radians(), 0.0, 0.0);
    mpc.reset(mpc.time(), &off).unwrap();
    assert!(mpc.tick(&off).input().is_some());
}
