//! The stage step of the backward Riccati recursion, written once for the two native QP
//! solvers, the interior point ([`super::riccati`]) and the active set ([`super::active_set`]),
//! and the forward step they share with the SQP's equality-constrained step
//! ([`crate::nlp::sqp`]).
//!
//! For the stage LQ problem `min 1/2 x'Qx + u'Sx + 1/2 u'Ru + gx'x + gu'u` with
//! `x_{k+1} = A x + B u + c` and the cost-to-go `1/2 x'P_{k+1}x + p_{k+1}'x` of the next stage:
//! ```text
//! Re = R + B'PB,  Ke = S + B'PA,  K = -Re^-1 Ke,  P_k = Q + A'PA + Ke'K  (symmetrised)
//! h = P c + p,    kff = -Re^-1 (gu + B'h),        p_k = gx + A'h + Ke'kff
//! u = K x + kff,  lam = P_k x + p_k,              x_{k+1} = A x + B u + c
//! ```
//! What differs between the callers enters as arguments: how `Re` is shaped and factorised
//! (the IPM adds its barrier diagonal and raises a regularisation until the factor exists, the
//! active set masks its fixed inputs and takes a strictly positive pivot), whether the stage
//! has any input to eliminate, the diagonal the IPM adds to `P`, and how `Re^-1` is applied to
//! a right-hand side (the active set zeroes the fixed components first).
//!
//! Also here: the bookkeeping both native solvers share around the recursion (which warm start
//! they accept, how their stage iterates become the solution).
//!
//! The operation order is the one both solvers had before they shared it, so every result is
//! bit for bit what it was; everything is fixed-size and inlined into the callers' loops (no
//! allocation, no call per stage). The operands are copied into the products as the solvers'
//! own expressions did (`*pn * *c`, not `pn * c` on references): with the references the
//! active set's sweeps compiled to about 5 % more instructions.
//!
//! Why the SQP's backward sweeps (its equality step, its Riccati convexification and its
//! feedback gains) are not on this kernel: they evaluate the same formulas in another order
//! (`B'PB` and `A'PA` by dot products, `(PB)'A` for `B'PA`, `-Ke / Re` for `-Ke Re^-1`), and
//! the SQP on a nonconvex problem amplifies rounding. On this kernel the report's two cold
//! solves keep their iterations and their cost to 2e-12, but one variant of the regression
//! tests (`cost_on_substeps` from the ramp) then converges to another local optimum that does
//! not end upright. The figures are in `docs/benchmarks.md` ("The shared Riccati kernel").
use super::OcpSolution;
use nalgebra::{Cholesky, Const, SMatrix, SVector};

/// Factor of the reduced input Hessian `Re = R + B'PB`. For `NU = 1` (the pendulum) just
/// `1 / Re`, a division instead of nalgebra's generic 1x1 Cholesky; otherwise a Cholesky.
#[derive(Debug, Clone)]
pub(crate) struct ReFactor<const NU: usize> {
    chol: Option<Cholesky<f64, Const<NU>>>,
    inv1: f64,
}

impl<const NU: usize> ReFactor<NU> {
    /// No factor yet (solves give zero).
    pub(crate) fn new() -> Self {
        Self {
            chol: None,
            inv1: 0.0,
        }
    }

    /// Factorise `re`. False when it is not positive definite (for `NU = 1`: the pivot is not
    /// strictly positive, NaN included); the factor is then unchanged.
    #[inline(always)]
    pub(crate) fn factor(&mut self, re: &SMatrix<f64, NU, NU>) -> bool {
        if NU == 1 {
            let r = re[(0, 0)];
            if r > 0.0 {
                self.inv1 = 1.0 / r;
                return true;
            }
            false
        } else {
            match Cholesky::new(*re) {
                Some(c) => {
                    self.chol = Some(c);
                    true
                }
                None => false,
            }
        }
    }

    /// The factor of an empty block (no input to eliminate): solves give zero.
    #[inline(always)]
    pub(crate) fn clear(&mut self) {
        self.inv1 = 0.0;
        self.chol = None;
    }

    /// `Re^-1 rhs`.
    #[inline(always)]
    pub(crate) fn solve<const C: usize>(&self, rhs: &SMatrix<f64, NU, C>) -> SMatrix<f64, NU, C> {
        if NU == 1 {
            rhs * self.inv1
        } else {
            match &self.chol {
                Some(c) => c.solve(rhs),
                None => SMatrix::zeros(),
            }
        }
    }
}

/// Dynamics and quadratic cost of one stage as the recursion sees them (`q`, `r` symmetric).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StageLq<'a, const NX: usize, const NU: usize> {
    pub a: &'a SMatrix<f64, NX, NX>,
    pub b: &'a SMatrix<f64, NX, NU>,
    pub s: &'a SMatrix<f64, NU, NX>,
    pub q: &'a SMatrix<f64, NX, NX>,
    pub r: &'a SMatrix<f64, NU, NU>,
}

/// What one backward stage of the matrix recursion leaves: cost-to-go `P_k`, gain `K`,
/// `Ke = S + B'PA` (for the vector sweeps) and the factor of `Re`.
#[derive(Debug, Clone)]
pub(crate) struct StageFactor<const NX: usize, const NU: usize> {
    pub p: SMatrix<f64, NX, NX>,
    pub k: SMatrix<f64, NU, NX>,
    pub ke: SMatrix<f64, NU, NX>,
    pub re: ReFactor<NU>,
}

impl<const NX: usize, const NU: usize> StageFactor<NX, NU> {
    pub(crate) fn new() -> Self {
        Self {
            p: SMatrix::zeros(),
            k: SMatrix::zeros(),
            ke: SMatrix::zeros(),
            re: ReFactor::new(),
        }
    }

    /// One backward step of the matrix recursion from the next stage's cost-to-go `pn`.
    ///
    /// With `inputs` false the stage has no input to eliminate (the active set's stages whose
    /// inputs are all fixed): `K = 0`, `P = Q + A'PA`. Otherwise `eliminate(Re, Ke, factor)`
    /// shapes `Re`, `Ke` as the caller needs and factorises `Re` (false: the step fails and
    /// this returns false). `p_diag` is added to the diagonal of `P` before it is
    /// symmetrised (the IPM's barrier diagonal; zero for the others: pass `None`).
    #[inline(always)]
    pub(crate) fn backward(
        &mut self,
        pn: &SMatrix<f64, NX, NX>,
        st: StageLq<'_, NX, NU>,
        inputs: bool,
        eliminate: impl FnOnce(
            &mut SMatrix<f64, NU, NU>,
            &mut SMatrix<f64, NU, NX>,
            &mut ReFactor<NU>,
        ) -> bool,
        p_diag: Option<&SVector<f64, NX>>,
    ) -> bool {
        let pa = pn * *st.a;
        let mut p = *st.q + st.a.transpose() * pa;
        if inputs {
            let pb = pn * *st.b;
            let mut re = *st.r + st.b.transpose() * pb;
            let mut ke = *st.s + st.b.transpose() * pa;
            if !eliminate(&mut re, &mut ke, &mut self.re) {
                return false;
            }
            let k = -self.re.solve(&ke);
            p += ke.transpose() * k;
            self.k = k;
            self.ke = ke;
        } else {
            self.k = SMatrix::zeros();
            self.ke = SMatrix::zeros();
            self.re.clear();
        }
        if let Some(d) = p_diag {
            for i in 0..NX {
                p[(i, i)] += d[i];
            }
        }
        self.p = (p + p.transpose()) * 0.5;
        true
    }

    /// One backward step of the vector recursion from the next stage's `pn`, `pvn`, with this
    /// stage's offset `c` and cost gradients `gx`, `gu`: returns `(kff, p_k)`. `solve` applies
    /// `Re^-1` (the factor's own [`ReFactor::solve`] unless the caller masks).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward_vec(
        &self,
        pn: &SMatrix<f64, NX, NX>,
        pvn: &SVector<f64, NX>,
        a: &SMatrix<f64, NX, NX>,
        b: &SMatrix<f64, NX, NU>,
        c: &SVector<f64, NX>,
        gx: SVector<f64, NX>,
        gu: SVector<f64, NU>,
        solve: impl FnOnce(&SVector<f64, NU>) -> SVector<f64, NU>,
    ) -> (SVector<f64, NU>, SVector<f64, NX>) {
        let h = *pn * *c + *pvn;
        let kff = -solve(&(gu + b.transpose() * h));
        let p = gx + a.transpose() * h + self.ke.transpose() * kff;
        (kff, p)
    }
}

/// One forward step from `x` with the stage's gain `k`, feedforward `kff`, cost-to-go `p`, `pv`:
/// returns `(v, lam, x_next)` with `v = K x + kff`, `lam = P x + p`, `x_next = A x + B v + c`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward<const NX: usize, const NU: usize>(
    k: &SMatrix<f64, NU, NX>,
    kff: &SVector<f64, NU>,
    p: &SMatrix<f64, NX, NX>,
    pv: &SVector<f64, NX>,
    a: &SMatrix<f64, NX, NX>,
    b: &SMatrix<f64, NX, NU>,
    c: &SVector<f64, NX>,
    x: &SVector<f64, NX>,
) -> (SVector<f64, NU>, SVector<f64, NX>, SVector<f64, NX>) {
    let v = *k * *x + *kff;
    let lam = *p * *x + *pv;
    let x_next = *a * *x + *b * v + *c;
    (v, lam, x_next)
}

/// The warm start if it has horizon `n`; the native solvers start cold from one of another
/// horizon.
#[inline]
pub(crate) fn warm_of_horizon<const NX: usize, const NU: usize>(
    warm: Option<&OcpSolution<NX, NU>>,
    n: usize,
) -> Option<&OcpSolution<NX, NU>> {
    warm.filter(|ws| ws.x.len() == n + 1 && ws.u.len() == n && ws.lam.len() == n + 1)
}

/// Write the iterates `(x_k, u_k, lam_k) = stage(k)` of a horizon-`n` solve into `sol` (the
/// terminal stage's `u_N` is not read).
#[inline]
pub(crate) fn write_solution<const NX: usize, const NU: usize>(
    sol: &mut OcpSolution<NX, NU>,
    n: usize,
    stage: impl Fn(usize) -> (SVector<f64, NX>, SVector<f64, NU>, SVector<f64, NX>),
) {
    sol.fit_horizon(n);
    for k in 0..=n {
        let (x, u, lam) = stage(k);
        sol.x[k] = x;
        sol.lam[k] = lam;
        if k < n {
            sol.u[k] = u;
        }
    }
}
