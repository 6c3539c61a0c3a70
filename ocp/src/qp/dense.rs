//! A dense reference solver for tests: the KKT system of the OCP-QP with its equality
//! constraints only (bounds and soft bounds ignored), solved by faer's partially pivoted
//! (blocked) LU: the KKT matrix is 2258 x 2258 at N = 250, where it solves about 7 times
//! faster than nalgebra's unblocked LU (`docs/benchmarks.md`).
//!
//! Independent of every backend's code path (no Riccati recursion, no sparse form), it gives
//! the closed-form solution of an unconstrained LQ problem, and of any QP whose bounds are
//! inactive at the optimum, including the dynamics multipliers in the convention of
//! [`super`].

use super::{OcpQp, OcpSolution};
use faer::linalg::solvers::Solve;
use faer::{Col, Mat};

/// Solve `min f s.t. x_0 = x0, dynamics` densely. `None` if the KKT matrix is singular (the
/// LU's solution is not finite).
pub fn solve_equality_only<const NX: usize, const NU: usize>(
    qp: &OcpQp<NX, NU>,
) -> Option<OcpSolution<NX, NU>> {
    let nn = qp.horizon();
    let nz = nn * (NX + NU) + NX;
    let (k, rhs) = kkt(qp);
    let z = k.partial_piv_lu().solve(&rhs);
    if !z.iter().all(|v| v.is_finite()) {
        return None;
    }
    let ix = |k: usize| k * (NX + NU);
    let iu = |k: usize| k * (NX + NU) + NX;
    let mut sol = OcpSolution::new(nn);
    for s in 0..=nn {
        for i in 0..NX {
            sol.x[s][i] = z[ix(s) + i];
            sol.lam[s][i] = -z[nz + NX * s + i];
        }
        if s < nn {
            for j in 0..NU {
                sol.u[s][j] = z[iu(s) + j];
            }
        }
    }
    Some(sol)
}

/// The KKT matrix and right-hand side of the equality-constrained QP, unknowns
/// `[x_0 u_0 x_1 u_1 ... x_N; y]` with `y` the multipliers of `x_0 = x0` and the dynamics.
fn kkt<const NX: usize, const NU: usize>(qp: &OcpQp<NX, NU>) -> (Mat<f64>, Col<f64>) {
    let nn = qp.horizon();
    let nxu = NX + NU;
    let nz = nn * nxu + NX;
    let ne = (nn + 1) * NX;
    let dim = nz + ne;
    let mut k = Mat::<f64>::zeros(dim, dim);
    let mut rhs = Col::<f64>::zeros(dim);
    let ix = |k: usize| k * nxu;
    let iu = |k: usize| k * nxu + NX;
    for (s, st) in qp.stages.iter().enumerate() {
        for i in 0..NX {
            for j in 0..NX {
                k[(ix(s) + i, ix(s) + j)] = 0.5 * (st.q[(i, j)] + st.q[(j, i)]);
            }
            for j in 0..NU {
                k[(iu(s) + j, ix(s) + i)] = st.s[(j, i)];
                k[(ix(s) + i, iu(s) + j)] = st.s[(j, i)];
            }
            rhs[ix(s) + i] = -st.qv[i];
        }
        for i in 0..NU {
            for j in 0..NU {
                k[(iu(s) + i, iu(s) + j)] = 0.5 * (st.r[(i, j)] + st.r[(j, i)]);
            }
            rhs[iu(s) + i] = -st.rv[i];
        }
    }
    for i in 0..NX {
        for j in 0..NX {
            k[(ix(nn) + i, ix(nn) + j)] = 0.5 * (qp.terminal.q[(i, j)] + qp.terminal.q[(j, i)]);
        }
        rhs[ix(nn) + i] = -qp.terminal.qv[i];
    }
    // Rows E z = e; multipliers y with Lagrangian f + y'(E z - e): [H E'; E 0][z; y] = [-p; e].
    let mut put = |r: usize, c: usize, v: f64| {
        k[(nz + r, c)] = v;
        k[(c, nz + r)] = v;
    };
    for i in 0..NX {
        put(i, ix(0) + i, 1.0);
        rhs[nz + i] = qp.x0[i];
    }
    for (s, st) in qp.stages.iter().enumerate() {
        let r0 = NX * (s + 1);
        for i in 0..NX {
            put(r0 + i, ix(s + 1) + i, 1.0);
            for j in 0..NX {
                put(r0 + i, ix(s) + j, -st.a[(i, j)]);
            }
            for j in 0..NU {
                put(r0 + i, iu(s) + j, -st.b[(i, j)]);
            }
            rhs[nz + r0 + i] = st.c[i];
        }
    }
    (k, rhs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qp::examples;

    /// The LU solves the KKT system (residual at rounding) and agrees with nalgebra's
    /// unblocked LU of the same matrix (the reference's former path).
    #[test]
    fn faer_lu_solves_the_kkt_system_as_nalgebra_does() {
        let qp = examples::pendulum_qp(40, 10);
        let (k, rhs) = kkt(&qp);
        let z = k.partial_piv_lu().solve(&rhs);
        let res = &k * &z - &rhs;
        let scale = rhs.norm_max().max(1.0);
        assert!(
            res.norm_max() < 1e-10 * scale,
            "residual {:e}",
            res.norm_max()
        );
        let n = k.nrows();
        let kn = nalgebra::DMatrix::from_fn(n, n, |i, j| k[(i, j)]);
        let rn = nalgebra::DVector::from_fn(n, |i, _| rhs[i]);
        let zn = kn.lu().solve(&rn).expect("regular KKT");
        let err = (0..n).map(|i| (z[i] - zn[i]).abs()).fold(0.0, f64::max);
        let zmax = zn.amax().max(1.0);
        assert!(
            err < 1e-9 * zmax,
            "faer vs nalgebra LU: {err:e} (|z| {zmax:e})"
        );
        let sol = solve_equality_only(&qp).expect("regular KKT");
        assert_eq!(sol.x[0][0], z[0]);
    }
}
