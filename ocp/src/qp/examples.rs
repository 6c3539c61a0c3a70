//! Reproducible OCP-QPs for tests and benchmarks: the pendulum QP of one SQP / LTV-MPC step.
//!
//! A nominal swing is simulated from rest with an open-loop voltage, discretised on 20 ms
//! intervals (10 RK4 substeps of 2 ms, exact sensitivities), and the QP is posed in deviation
//! variables around a window of it with the report's FHOCP weights: stage cost
//! `(pi - alpha)^2 + theta^2 + 10 V^2`, terminal `10000 (pi - alpha)^2 + 10 theta^2`,
//! `|V| <= 10`, soft `|theta| <= 2.09` (L1 100, L2 1000). The linearisation input is offset
//! from the simulated one, so the dynamics carry defects `c_k != 0` as in SQP. Q has zero
//! velocity weights (only positive semidefinite), exactly the case the native solver
//! regularises.

use super::{OcpQp, SoftBounds};
use nalgebra::{Matrix4, SVector, Vector4};
use qube_plant::integrate::{step, step_sens};
use qube_plant::{Method, Model, Params};

/// Shooting interval of the example QPs, in seconds.
pub const DT: f64 = 0.02;
/// RK4 substeps per interval.
pub const SUBSTEPS: usize = 10;
/// Soft bound on theta, in radians (about 120 deg).
pub const THETA_MAX: f64 = 2.09;

/// The nominal open-loop voltage of the swing at interval `k`: a pumping sine that saturates
/// near the limit, so that some input bounds are active in the QPs.
pub fn nominal_voltage(k: usize) -> f64 {
    let t = k as f64 * DT;
    (9.0 * (2.0 * std::f64::consts::PI * 0.45 * t).sin()).clamp(-9.5, 9.5)
}

/// The pendulum QP of horizon `n` linearised along the nominal swing from interval `start`.
pub fn pendulum_qp(n: usize, start: usize) -> OcpQp<4, 1> {
    let m = Model::new(&Params::default());
    let h = DT / SUBSTEPS as f64;
    let mut x = Vector4::zeros();
    let mut xs = Vec::with_capacity(start + n + 1);
    for k in 0..start + n {
        xs.push(x);
        for _ in 0..SUBSTEPS {
            x = step(&m, Method::Rk4, &x, nominal_voltage(k), h);
        }
    }
    xs.push(x);
    let target = Vector4::new(0.0, std::f64::consts::PI, 0.0, 0.0);
    let qs = Matrix4::from_diagonal(&Vector4::new(2.0, 2.0, 0.0, 0.0));
    let qn = Matrix4::from_diagonal(&Vector4::new(20.0, 20000.0, 0.0, 0.0));
    let mut qp = OcpQp::<4, 1>::new(n);
    qp.x0 = Vector4::new(0.02, -0.05, 0.1, -0.2);
    let soft = |xn: &Vector4<f64>| {
        let mut sb = SoftBounds::<4>::none();
        sb.lo[0] = -THETA_MAX - xn[0];
        sb.hi[0] = THETA_MAX - xn[0];
        sb.l1[0] = 100.0;
        sb.l2[0] = 1000.0;
        sb
    };
    for (k, st) in qp.stages.iter_mut().enumerate() {
        let kk = start + k;
        let xn = xs[kk];
        let ul = nominal_voltage(kk) + 0.2;
        // Compose the substep sensitivities of one interval.
        let mut a = Matrix4::identity();
        let mut b = Vector4::zeros();
        let mut xi = xn;
        for _ in 0..SUBSTEPS {
            let s = step_sens(&m, Method::Rk4, &xi, ul, h);
            b = s.a * b + s.b;
            a = s.a * a;
            xi = s.x;
        }
        st.a = a;
        st.b = b;
        st.c = xi - xs[kk + 1];
        st.q = qs;
        st.qv = qs * (xn - target);
        st.r[(0, 0)] = 20.0;
        st.rv[0] = 20.0 * ul;
        st.u_lo = SVector::from([-10.0 - ul]);
        st.u_hi = SVector::from([10.0 - ul]);
        st.soft = soft(&xn);
    }
    let xn = xs[start + n];
    qp.terminal.q = qn;
    qp.terminal.qv = qn * (xn - target);
    qp.terminal.soft = soft(&xn);
    qp
}
