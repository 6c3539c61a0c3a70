//! A dense reference solver for tests: the KKT system of the OCP-QP with its equality
//! constraints only (bounds and soft bounds ignored), solved by LU on a `DMatrix`.
//!
//! Independent of every backend's code path (no Riccati recursion, no sparse form), it gives
//! the closed-form solution of an unconstrained LQ problem, and of any QP whose bounds are
//! inactive at the optimum, including the dynamics multipliers in the convention of
//! [`super`].

use super::{OcpQp, OcpSolution};
use nalgebra::{DMatrix, DVector};

/// Solve `min f s.t. x_0 = x0, dynamics` densely. `None` if the KKT matrix is singular.
pub fn solve_equality_only<const NX: usize, const NU: usize>(
    qp: &OcpQp<NX, NU>,
) -> Option<OcpSolution<NX, NU>> {
    let nn = qp.horizon();
    let nxu = NX + NU;
    let nz = nn * nxu + NX;
    let ne = (nn + 1) * NX;
    let dim = nz + ne;
    let mut k = DMatrix::<f64>::zeros(dim, dim);
    let mut rhs = DVector::<f64>::zeros(dim);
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
    let z = k.lu().solve(&rhs)?;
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
