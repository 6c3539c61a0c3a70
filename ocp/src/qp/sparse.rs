//! The OCP-QP flattened into one sparse QP, shared by the general-purpose backends
//! (Clarabel, OSQP):
//!
//! ```text
//! min 1/2 z'P z + p'z   s.t.   E z = e   (x_0 = x0 and the dynamics),   G z <= g   (bounds)
//! ```
//! with `z = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N, slacks]`. Each soft-bounded
//! component `i` of `x_k` (k >= 1) gets one slack `s >= 0` shared by its lower and upper side
//! (`x_lo - s <= x <= x_hi + s`), costing `l1 s + l2/2 s^2`. Infinite bounds produce no rows.
//!
//! The dynamics rows are written `x_{k+1} - A_k x_k - B_k u_k = c_k` and `x_0 = x0`; a
//! general solver whose Lagrangian is `f + y'(E z - e)` therefore returns `y = -lam` in the
//! convention of [`super`].

use super::{OcpQp, OcpSolution};

/// A compressed-sparse-column matrix (rows sorted within each column, no duplicates).
#[derive(Debug, Clone, Default)]
pub(crate) struct Csc {
    pub m: usize,
    pub colptr: Vec<usize>,
    pub rowval: Vec<usize>,
    pub nzval: Vec<f64>,
}

/// Triplets summed into a [`Csc`].
#[derive(Debug, Default)]
struct Triplets {
    t: Vec<(usize, usize, f64)>,
}

impl Triplets {
    fn push(&mut self, i: usize, j: usize, v: f64) {
        if v != 0.0 {
            self.t.push((i, j, v));
        }
    }
    /// Like `push` but keeps structural zeros (so the pattern does not depend on the data).
    fn push_s(&mut self, i: usize, j: usize, v: f64) {
        self.t.push((i, j, v));
    }
    fn into_csc(mut self, m: usize, n: usize) -> Csc {
        self.t.sort_unstable_by_key(|&(i, j, _)| (j, i));
        let mut colptr = vec![0usize; n + 1];
        let mut rowval = Vec::with_capacity(self.t.len());
        let mut nzval: Vec<f64> = Vec::with_capacity(self.t.len());
        let mut last: Option<(usize, usize)> = None;
        for &(i, j, v) in &self.t {
            if last == Some((i, j)) {
                *nzval.last_mut().expect("entry exists") += v;
            } else {
                rowval.push(i);
                nzval.push(v);
                colptr[j + 1] += 1;
                last = Some((i, j));
            }
        }
        for j in 0..n {
            colptr[j + 1] += colptr[j];
        }
        Csc {
            m,
            colptr,
            rowval,
            nzval,
        }
    }
}

/// The flattened QP and where each OCP variable lives in it.
#[derive(Debug, Clone)]
pub(crate) struct SparseQp {
    pub n: usize,
    /// Upper triangle of the Hessian.
    pub p: Csc,
    pub pv: Vec<f64>,
    /// `[E; G]` stacked: the first `m_eq` rows are equalities, the rest `<=` rows.
    pub a: Csc,
    /// `[e; g]`.
    pub b: Vec<f64>,
    pub m_eq: usize,
    horizon: usize,
    nx: usize,
    nu: usize,
}

impl SparseQp {
    /// Index of `x_k` in `z`.
    pub fn ix(&self, k: usize) -> usize {
        k * (self.nx + self.nu)
    }
    /// Index of `u_k` in `z`.
    pub fn iu(&self, k: usize) -> usize {
        k * (self.nx + self.nu) + self.nx
    }
    /// Number of inequality rows.
    pub fn m_in(&self) -> usize {
        self.a.m - self.m_eq
    }

    pub fn build<const NX: usize, const NU: usize>(qp: &OcpQp<NX, NU>) -> Self {
        let nn = qp.horizon();
        let nxu = NX + NU;
        let ix = |k: usize| k * nxu;
        let iu = |k: usize| k * nxu + NX;
        let n_prim = nn * nxu + NX;

        // Slack indices for soft-bounded components, k = 1..N.
        let soft_of = |k: usize| {
            if k < nn {
                &qp.stages[k].soft
            } else {
                &qp.terminal.soft
            }
        };
        let mut n = n_prim;
        for k in 1..=nn {
            let sb = soft_of(k);
            n += (0..NX).filter(|&i| sb.active(i)).count();
        }

        // Hessian (upper triangle) and linear term.
        let mut pt = Triplets::default();
        let mut pv = vec![0.0; n];
        let put_q = |pt: &mut Triplets, off: usize, q: &nalgebra::SMatrix<f64, NX, NX>| {
            for j in 0..NX {
                for i in 0..=j {
                    pt.push(off + i, off + j, 0.5 * (q[(i, j)] + q[(j, i)]));
                }
            }
        };
        for (k, st) in qp.stages.iter().enumerate() {
            put_q(&mut pt, ix(k), &st.q);
            for j in 0..NU {
                for i in 0..NX {
                    pt.push(ix(k) + i, iu(k) + j, st.s[(j, i)]);
                }
                for i in 0..=j {
                    pt.push(iu(k) + i, iu(k) + j, 0.5 * (st.r[(i, j)] + st.r[(j, i)]));
                }
                pv[iu(k) + j] = st.rv[j];
            }
            for i in 0..NX {
                pv[ix(k) + i] = st.qv[i];
            }
        }
        put_q(&mut pt, ix(nn), &qp.terminal.q);
        for i in 0..NX {
            pv[ix(nn) + i] = qp.terminal.qv[i];
        }

        // Equalities.
        let mut at = Triplets::default();
        let mut b = Vec::new();
        for i in 0..NX {
            at.push_s(i, ix(0) + i, 1.0);
            b.push(qp.x0[i]);
        }
        for (k, st) in qp.stages.iter().enumerate() {
            let r0 = NX * (k + 1);
            for i in 0..NX {
                at.push_s(r0 + i, ix(k + 1) + i, 1.0);
                for j in 0..NX {
                    at.push(r0 + i, ix(k) + j, -st.a[(i, j)]);
                }
                for j in 0..NU {
                    at.push(r0 + i, iu(k) + j, -st.b[(i, j)]);
                }
                b.push(st.c[i]);
            }
        }
        let m_eq = b.len();

        // Inequalities.
        // One row per pushed right-hand side: the next row index is `b.len()`.
        let le = |at: &mut Triplets, b: &mut Vec<f64>, j: usize, sign: f64, rhs: f64| {
            at.push_s(b.len(), j, sign);
            b.push(rhs);
        };
        let mut slack = n_prim;
        for k in 0..=nn {
            if k < nn {
                let st = &qp.stages[k];
                for j in 0..NU {
                    if st.u_hi[j].is_finite() {
                        le(&mut at, &mut b, iu(k) + j, 1.0, st.u_hi[j]);
                    }
                    if st.u_lo[j].is_finite() {
                        le(&mut at, &mut b, iu(k) + j, -1.0, -st.u_lo[j]);
                    }
                }
            }
            if k == 0 {
                continue;
            }
            let (lo, hi) = if k < nn {
                (&qp.stages[k].x_lo, &qp.stages[k].x_hi)
            } else {
                (&qp.terminal.x_lo, &qp.terminal.x_hi)
            };
            for i in 0..NX {
                if hi[i].is_finite() {
                    le(&mut at, &mut b, ix(k) + i, 1.0, hi[i]);
                }
                if lo[i].is_finite() {
                    le(&mut at, &mut b, ix(k) + i, -1.0, -lo[i]);
                }
            }
            let sb = soft_of(k);
            for i in 0..NX {
                if !sb.active(i) {
                    continue;
                }
                let s = slack;
                slack += 1;
                pt.push_s(s, s, sb.l2[i]);
                pv[s] = sb.l1[i];
                if sb.hi[i].is_finite() {
                    at.push_s(b.len(), s, -1.0);
                    le(&mut at, &mut b, ix(k) + i, 1.0, sb.hi[i]);
                }
                if sb.lo[i].is_finite() {
                    at.push_s(b.len(), s, -1.0);
                    le(&mut at, &mut b, ix(k) + i, -1.0, -sb.lo[i]);
                }
                le(&mut at, &mut b, s, -1.0, 0.0);
            }
        }
        let m = b.len();
        Self {
            n,
            p: pt.into_csc(n, n),
            pv,
            a: at.into_csc(m, n),
            b,
            m_eq,
            horizon: nn,
            nx: NX,
            nu: NU,
        }
    }

    /// A starting point `(z, y)` from a solution: primal `x, u` with the optimal soft slacks,
    /// equality duals `-lam`, inequality duals zero.
    #[allow(dead_code)] // used by the `osqp` feature only
    pub fn warm_vectors<const NX: usize, const NU: usize>(
        &self,
        qp: &OcpQp<NX, NU>,
        ws: &OcpSolution<NX, NU>,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut z = vec![0.0; self.n];
        let mut y = vec![0.0; self.a.m];
        let mut slack = self.ix(self.horizon) + NX;
        for k in 0..=self.horizon {
            for i in 0..NX {
                z[self.ix(k) + i] = ws.x[k][i];
                y[NX * k + i] = -ws.lam[k][i];
            }
            if k < self.horizon {
                for j in 0..NU {
                    z[self.iu(k) + j] = ws.u[k][j];
                }
            }
            if k == 0 {
                continue;
            }
            let sb = if k < self.horizon {
                &qp.stages[k].soft
            } else {
                &qp.terminal.soft
            };
            for i in 0..NX {
                if sb.active(i) {
                    let x = ws.x[k][i];
                    z[slack] = (x - sb.hi[i]).max(sb.lo[i] - x).max(0.0);
                    slack += 1;
                }
            }
        }
        (z, y)
    }

    /// Copy the primal `z` and the equality duals `y` (Lagrangian `f + y'(E z - e)`) into `sol`.
    pub fn extract<const NX: usize, const NU: usize>(
        &self,
        z: &[f64],
        y: &[f64],
        sol: &mut OcpSolution<NX, NU>,
    ) {
        for k in 0..=self.horizon {
            for i in 0..NX {
                sol.x[k][i] = z[self.ix(k) + i];
                sol.lam[k][i] = -y[NX * k + i];
            }
            if k < self.horizon {
                for j in 0..NU {
                    sol.u[k][j] = z[self.iu(k) + j];
                }
            }
        }
    }

    /// Max-norm of `P z + p + A'y` (the stationarity residual of the flattened QP, with all
    /// constraint duals `y` in the `f + y'(A z - b)` convention).
    pub fn dual_residual(&self, z: &[f64], y: &[f64]) -> f64 {
        let mut g = self.pv.clone();
        // P is stored as its upper triangle.
        for j in 0..self.n {
            for idx in self.p.colptr[j]..self.p.colptr[j + 1] {
                let i = self.p.rowval[idx];
                let v = self.p.nzval[idx];
                g[i] += v * z[j];
                if i != j {
                    g[j] += v * z[i];
                }
            }
        }
        for (j, gj) in g.iter_mut().enumerate() {
            for idx in self.a.colptr[j]..self.a.colptr[j + 1] {
                *gj += self.a.nzval[idx] * y[self.a.rowval[idx]];
            }
        }
        g.iter().fold(0.0, |a, v| a.max(v.abs()))
    }
}
