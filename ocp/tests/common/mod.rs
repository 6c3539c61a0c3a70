//! Shared generators and checks of the QP and FHOCP integration tests.
#![allow(dead_code)]

use nalgebra::{SMatrix, SVector};
use qube_ocp::fhocp::{solve_default, Init, Problem, Trajectory};
use qube_ocp::nlp::{SqpSettings, SqpStatus};
use qube_ocp::qp::{
    examples, ClarabelSettings, ClarabelSolver, OcpQp, OcpSolution, QpSolver, QpStatus, SoftBounds,
};
use qube_plant::Params;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn mat<const R: usize, const C: usize>(g: &mut ChaCha8Rng, s: f64) -> SMatrix<f64, R, C> {
    SMatrix::from_fn(|_, _| g.random_range(-s..s))
}

/// A random PSD matrix `M M' + eps I` (`eps = 0` gives a singular one when `rank < N`).
fn psd<const N: usize>(g: &mut ChaCha8Rng, rank: usize, eps: f64) -> SMatrix<f64, N, N> {
    let mut p = SMatrix::<f64, N, N>::identity() * eps;
    for _ in 0..rank {
        let v: SVector<f64, N> = SVector::from_fn(|_, _| g.random_range(-1.0..1.0));
        p += v * v.transpose();
    }
    p
}

/// A random OCP-QP with stable-ish dynamics, PSD costs (sometimes singular Q), input and state
/// boxes and soft bounds chosen so that some of them are active. Feasible by construction: the
/// state boxes are placed around a trajectory simulated with admissible random inputs. With
/// `bounds = false`, no inequality at all.
pub fn random_qp<const NX: usize, const NU: usize>(
    g: &mut ChaCha8Rng,
    n: usize,
    bounds: bool,
) -> OcpQp<NX, NU> {
    let mut qp = OcpQp::<NX, NU>::new(n);
    qp.x0 = SVector::from_fn(|_, _| g.random_range(-2.0..2.0));
    let a0: SMatrix<f64, NX, NX> = SMatrix::identity() * 0.97 + mat::<NX, NX>(g, 0.2);
    let mut xbar = qp.x0;
    for (k, st) in qp.stages.iter_mut().enumerate() {
        st.a = a0 + mat::<NX, NX>(g, 0.05);
        st.b = mat::<NX, NU>(g, 1.0);
        st.c = SVector::from_fn(|_, _| g.random_range(-0.1..0.1));
        st.q = psd::<NX>(g, NX - 1, 0.0);
        st.r = psd::<NU>(g, NU, 0.1);
        st.s = mat::<NU, NX>(g, 0.05);
        st.qv = SVector::from_fn(|_, _| g.random_range(-1.0..1.0)) * 3.0;
        st.rv = SVector::from_fn(|_, _| g.random_range(-1.0..1.0));
        if bounds {
            st.u_lo = SVector::repeat(-g.random_range(0.2..1.0));
            st.u_hi = SVector::repeat(g.random_range(0.2..1.0));
            if k > 0 {
                st.x_lo[0] = xbar[0] - g.random_range(0.05..0.5);
                st.x_hi[0] = xbar[0] + g.random_range(0.05..0.5);
                if NX > 1 {
                    st.soft = SoftBounds::none();
                    st.soft.lo[1] = xbar[1] - g.random_range(0.0..0.3);
                    st.soft.hi[1] = xbar[1] + g.random_range(0.0..0.3);
                    st.soft.l1[1] = g.random_range(0.0..5.0);
                    st.soft.l2[1] = g.random_range(0.5..20.0);
                }
            }
            let ubar: SVector<f64, NU> =
                SVector::from_fn(|j, _| g.random_range(st.u_lo[j]..st.u_hi[j]));
            xbar = st.a * xbar + st.b * ubar + st.c;
        }
    }
    qp.terminal.q = psd::<NX>(g, NX, 0.5) * 5.0;
    qp.terminal.qv = SVector::from_fn(|_, _| g.random_range(-1.0..1.0));
    if bounds {
        qp.terminal.x_lo[0] = xbar[0] - 0.3;
        qp.terminal.x_hi[0] = xbar[0] + 0.3;
    }
    qp
}

/// A QP that cannot be feasible: |u| <= 0.01 while x_1 must exceed x0 by far more than B
/// can move it.
pub fn infeasible_qp<const NX: usize, const NU: usize>(
    g: &mut ChaCha8Rng,
    n: usize,
) -> OcpQp<NX, NU> {
    let mut qp = random_qp::<NX, NU>(g, n, true);
    qp.x0 = SVector::zeros();
    for st in qp.stages.iter_mut() {
        st.a = SMatrix::identity();
        st.c = SVector::zeros();
        st.b = SMatrix::from_fn(|_, _| 0.5);
        st.u_lo = SVector::repeat(-0.01);
        st.u_hi = SVector::repeat(0.01);
    }
    qp.stages[1].x_lo[0] = 1.0;
    qp.stages[1].x_hi[0] = 2.0;
    qp
}

/// Max relative difference of two primal solutions ([`OcpSolution::primal_rel_diff`]).
pub fn primal_rel_diff<const NX: usize, const NU: usize>(
    a: &OcpSolution<NX, NU>,
    b: &OcpSolution<NX, NU>,
) -> f64 {
    a.primal_rel_diff(b)
}

/// Max relative difference of the dynamics multipliers.
pub fn dual_rel_diff<const NX: usize, const NU: usize>(
    a: &OcpSolution<NX, NU>,
    b: &OcpSolution<NX, NU>,
) -> f64 {
    let scale = b.lam.iter().map(|v| v.amax()).fold(1.0, f64::max);
    let d = a
        .lam
        .iter()
        .zip(&b.lam)
        .map(|(p, q)| (p - q).amax())
        .fold(0.0, f64::max);
    d / scale
}

/// Primal agreement with the reference, relative ([`primal_rel_diff`]).
pub const AGREE: f64 = 1e-6;

/// The reference solution: Clarabel at a tight tolerance (1e-11), which must solve the QP.
pub fn reference<const NX: usize, const NU: usize>(qp: &OcpQp<NX, NU>) -> OcpSolution<NX, NU> {
    let mut sol = OcpSolution::new(qp.horizon());
    let mut clarabel = ClarabelSolver::new(ClarabelSettings {
        tol: 1e-11,
        ..Default::default()
    })
    .unwrap();
    let info = clarabel.solve(qp, None, &mut sol);
    assert_eq!(info.status, QpStatus::Solved, "clarabel: {info:?}");
    sol
}

/// The linearised pendulum QPs along a swing, each with its label: N = 50 from four points of
/// the swing, and N = 250 from the start.
pub fn pendulum_swing_qps() -> Vec<(OcpQp<4, 1>, String)> {
    let mut v: Vec<_> = [0usize, 25, 60, 100]
        .iter()
        .map(|&start| {
            (
                examples::pendulum_qp(50, start),
                format!("pendulum N=50 start={start}"),
            )
        })
        .collect();
    v.push((examples::pendulum_qp(250, 0), "pendulum N=250".to_string()));
    v
}

/// The FHOCP `p` from `init` on the report's plant with the default QP backend, quietly.
pub fn solve_nominal(p: &Problem, init: &Init, settings: SqpSettings) -> Trajectory {
    solve_default(p, &Params::default(), init, settings, |_| {}).unwrap()
}

/// Solved or feasible, and [`check_at_target_within_bounds`].
pub fn check_reaches_target(tr: &Trajectory) {
    assert!(
        matches!(tr.status, SqpStatus::Feasible | SqpStatus::Solved),
        "{:?}",
        tr.status
    );
    check_at_target_within_bounds(tr);
}

/// At x_N = [0, pi, 0, 0] within 1e-6, |V| <= 10 V and |theta| <= 120 deg on the 2 ms
/// re-simulation.
pub fn check_at_target_within_bounds(tr: &Trajectory) {
    let xn = tr.x.last().unwrap();
    let target = [0.0, std::f64::consts::PI, 0.0, 0.0];
    for i in 0..4 {
        assert!((xn[i] - target[i]).abs() <= 1e-6, "x_N[{i}] = {}", xn[i]);
    }
    assert!(tr.resim.max_abs_voltage <= 10.0 + 1e-9);
    assert!(tr.resim.max_abs_theta <= 120f64.to_radians() + 1e-6);
}
