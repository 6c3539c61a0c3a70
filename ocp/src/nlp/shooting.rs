//! One shooting interval: `M` RK4 substeps with the input held, its exact first-order
//! sensitivities and the exact second-order term of the Lagrangian Hessian.
//!
//! With `z = (x_k, u_k)` and the interval map `Phi(z)`, the forward pass carries
//! `dxi_i/dz` for every RK4 stage point `xi_i` (40 of them for 10 substeps); the backward pass
//! propagates the adjoint of `lam' Phi (+ substep costs)` through the Butcher tableau and gives
//! each stage its adjoint `kbar_i` (the derivative of the contracted output with respect to the
//! stage derivative `k_i`). Because the only nonlinear operations in RK4 are the evaluations
//! of `f`, the Hessian of the contracted map is exactly
//! `sum_i D_i' [d^2 (kbar_i' f) / dz^2](xi_i, u) D_i` with `D_i = d(xi_i, u)/dz`
//! (the second-order adjoint identity for a chain of linear combinations and elementary
//! functions). [`super::second_order::contracted_hessian`] supplies the inner Hessians in
//! closed form. The first-order sensitivities are mathematically the same as
//! `qube_plant::integrate::steps_sens` (checked in a test).

use super::kernel;
use super::second_order::{contracted_hessian_sc, Matrix5};
use nalgebra::{Matrix4, SMatrix, SVector, Vector2, Vector4};
use qube_plant::{Model, State};

/// 5-vector over `z = (x, u)`.
pub type Vector5 = SVector<f64, 5>;

/// A diagonal quadratic cost `sum_i wx_i (x_i - xref_i)^2 + wu (u - uref)^2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuadCost {
    /// Weights on `(x - xref)^2`, per state component.
    pub wx: Vector4<f64>,
    /// Reference state.
    pub xref: Vector4<f64>,
    /// Weight on `(u - uref)^2`.
    pub wu: f64,
    /// Reference input \[V\].
    pub uref: f64,
}

impl QuadCost {
    /// The cost at `(x, u)`.
    #[inline]
    pub fn value(&self, x: &State, u: f64) -> f64 {
        let d = x - self.xref;
        self.wx.component_mul(&d).dot(&d) + self.wu * (u - self.uref) * (u - self.uref)
    }
    /// Its gradient with respect to `x`.
    #[inline]
    pub fn grad_x(&self, x: &State) -> Vector4<f64> {
        (x - self.xref).component_mul(&self.wx) * 2.0
    }
    /// Its derivative with respect to `u`.
    #[inline]
    pub fn grad_u(&self, u: f64) -> f64 {
        2.0 * self.wu * (u - self.uref)
    }
}

/// What one interval evaluation returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntervalEval {
    /// `Phi(x_k, u_k)`: the state at the end of the interval.
    pub x_end: State,
    /// `dPhi/dx_k`.
    pub a: Matrix4<f64>,
    /// `dPhi/du_k`.
    pub b: Vector4<f64>,
    /// The running cost of the interval (node cost, or the sum over its substep points).
    pub cost: f64,
    /// Its gradient with respect to `z = (x_k, u_k)`.
    pub grad: Vector5,
    /// Hessian block: cost Hessian plus (exact mode) `d^2 (lam' Phi)/dz^2`, or (Gauss-Newton)
    /// the cost's Gauss-Newton part only.
    pub hess: Matrix5,
}

#[derive(Debug, Clone, Copy, Default)]
struct StagePoint {
    xi: State,
    /// `d(xi, u)/dz`: rows 0..4 the state sensitivity, row 4 = e_u.
    d: Matrix5,
    jx: Matrix4<f64>,
    ju: Vector4<f64>,
    acc: Vector2<f64>,
    sc: (f64, f64),
}

/// Per-interval scratch, sized once for the substep count.
#[derive(Debug, Clone)]
pub struct IntervalWorkspace {
    stages: Vec<StagePoint>,
    gx: Vec<Vector4<f64>>,
}

impl IntervalWorkspace {
    /// Workspace for an interval of `substeps` RK4 steps (allocated once, reused per solve).
    pub fn new(substeps: usize) -> Self {
        Self {
            stages: vec![StagePoint::default(); 4 * substeps],
            gx: vec![Vector4::zeros(); substeps],
        }
    }
}

/// How the running cost is counted on an interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntervalSpec {
    /// Length of one substep \[s\] (interval length / `substeps`).
    pub h: f64,
    /// RK4 substeps per interval.
    pub substeps: usize,
    /// Cost at every substep point (the fine grid) instead of at the node only.
    pub cost_on_substeps: bool,
}

const RK4_C: [f64; 4] = [0.0, 0.5, 0.5, 1.0];
const RK4_W: [f64; 4] = [1.0, 2.0, 2.0, 1.0];

#[inline]
fn embed(s: &SMatrix<f64, 4, 5>) -> Matrix5 {
    let mut d = Matrix5::zeros();
    d.fixed_view_mut::<4, 5>(0, 0).copy_from(s);
    d[(4, 4)] = 1.0;
    d
}

/// Add the cost at `(x, u)` with state sensitivity `s` (4 x 5) to `(cost, grad, hess)`; the
/// Hessian part is the Gauss-Newton term `S~' diag(2w) S~` (exact for the cost itself; the
/// second-order sensitivity term is added by the adjoint pass).
#[inline]
fn add_cost(
    c: &QuadCost,
    x: &State,
    u: f64,
    s: &SMatrix<f64, 4, 5>,
    cost: &mut f64,
    grad: &mut Vector5,
    hess: &mut Matrix5,
) -> Vector4<f64> {
    *cost += c.value(x, u);
    let gx = c.grad_x(x);
    *grad += s.transpose() * gx;
    grad[4] += c.grad_u(u);
    for i in 0..4 {
        if c.wx[i] != 0.0 {
            let row = s.row(i);
            *hess += row.transpose() * row * (2.0 * c.wx[i]);
        }
    }
    hess[(4, 4)] += 2.0 * c.wu;
    gx
}

/// `hd += D' Hf D` for a contracted model Hessian `Hf`, which is nonzero only in row and
/// column 1 (alpha) and in the (theta_dot, alpha_dot) block
/// ([`super::second_order::contracted_hessian`]): with `v` its row 1 and `D1`, `D23` rows 1
/// and 2..4 of `D`, `D' Hf D = D1' w + w' D1 + D23' Hf_23 D23` with `w = v D - v_1/2 D1`
/// (~150 multiplications instead of ~500 for the dense product).
#[inline]
fn add_congruence(hd: &mut Matrix5, hf: &Matrix5, d: &Matrix5) {
    let d1 = d.fixed_view::<1, 5>(1, 0);
    let w = hf.fixed_view::<1, 5>(1, 0) * d - d1 * (0.5 * hf[(1, 1)]);
    let g = hf.fixed_view::<2, 2>(2, 2);
    let d23 = d.fixed_view::<2, 5>(2, 0);
    let o = d1.tr_mul(&w);
    *hd += o + o.transpose() + d23.tr_mul(&(g * d23));
}

/// `d k / dz = J_x D + [0 | J_u]` for a stage with state sensitivity `dxi` (4 x 5), using
/// the kinematic rows of the pendulum's Jacobian (`J_x` rows 0, 1 select `theta_dot`,
/// `alpha_dot`; `J_u` rows 0, 1 are zero): half the multiplications of the dense product.
#[inline]
fn stage_sens(
    jx: &Matrix4<f64>,
    ju: &Vector4<f64>,
    dxi: &SMatrix<f64, 4, 5>,
) -> SMatrix<f64, 4, 5> {
    let mut dk = SMatrix::<f64, 4, 5>::zeros();
    dk.fixed_rows_mut::<2>(0).copy_from(&dxi.fixed_rows::<2>(2));
    dk.fixed_rows_mut::<2>(2)
        .copy_from(&(jx.fixed_rows::<2>(2) * dxi));
    dk[(2, 4)] += ju[2];
    dk[(3, 4)] += ju[3];
    dk
}

/// `J_x' v` with the same structure as [`stage_sens`].
#[inline]
fn jt_mul(jx: &Matrix4<f64>, v: &Vector4<f64>) -> Vector4<f64> {
    let mut r = jx.fixed_rows::<2>(2).tr_mul(&v.fixed_rows::<2>(2));
    r[2] += v[0];
    r[3] += v[1];
    r
}

/// Evaluate one interval from `(x, u)`. With `lam = Some(lam_{k+1})` the Hessian includes the
/// exact second-order term of `lam' Phi` (and of the substep costs); with `None` it is the
/// Gauss-Newton Hessian of the cost.
pub fn eval_interval(
    m: &Model,
    spec: &IntervalSpec,
    cost: &QuadCost,
    x: &State,
    u: f64,
    lam: Option<&Vector4<f64>>,
    ws: &mut IntervalWorkspace,
) -> IntervalEval {
    let h = spec.h;
    let mut s = SMatrix::<f64, 4, 5>::zeros();
    for i in 0..4 {
        s[(i, i)] = 1.0;
    }
    let mut xj = *x;
    let mut c = 0.0;
    let mut grad = Vector5::zeros();
    let mut hess = Matrix5::zeros();
    if !spec.cost_on_substeps {
        add_cost(cost, &xj, u, &s, &mut c, &mut grad, &mut hess);
    }
    for j in 0..spec.substeps {
        if spec.cost_on_substeps {
            ws.gx[j] = add_cost(cost, &xj, u, &s, &mut c, &mut grad, &mut hess);
        }
        let mut kprev = Vector4::zeros();
        let mut dkprev = SMatrix::<f64, 4, 5>::zeros();
        let mut ksum = Vector4::zeros();
        let mut dksum = SMatrix::<f64, 4, 5>::zeros();
        let sc0 = xj[1].sin_cos();
        for i in 0..4 {
            let ch = RK4_C[i] * h;
            let xi = xj + kprev * ch;
            let dxi = s + dkprev * ch;
            let sci = kernel::sin_cos_shift(sc0, xj[1], kprev[1] * ch);
            let (fk, jx, ju, sc) = kernel::jacobians_sc(m, &xi, u, sci);
            let dk = stage_sens(&jx, &ju, &dxi);
            let sp = &mut ws.stages[4 * j + i];
            sp.xi = xi;
            sp.d = embed(&dxi);
            sp.jx = jx;
            sp.ju = ju;
            sp.acc = Vector2::new(fk[2], fk[3]);
            sp.sc = sc;
            ksum += fk * RK4_W[i];
            dksum += dk * RK4_W[i];
            kprev = fk;
            dkprev = dk;
        }
        xj += ksum * (h / 6.0);
        s += dksum * (h / 6.0);
    }
    if let Some(lam) = lam {
        let mut lb = *lam;
        let mut hd = Matrix5::zeros();
        for j in (0..spec.substeps).rev() {
            if spec.cost_on_substeps && j + 1 < spec.substeps {
                lb += ws.gx[j + 1];
            }
            let st = &ws.stages[4 * j..4 * j + 4];
            let kb4 = lb * (h / 6.0);
            let xb4 = jt_mul(&st[3].jx, &kb4);
            let kb3 = lb * (h / 3.0) + xb4 * h;
            let xb3 = jt_mul(&st[2].jx, &kb3);
            let kb2 = lb * (h / 3.0) + xb3 * (0.5 * h);
            let xb2 = jt_mul(&st[1].jx, &kb2);
            let kb1 = lb * (h / 6.0) + xb2 * (0.5 * h);
            let xb1 = jt_mul(&st[0].jx, &kb1);
            for (sp, kb) in st.iter().zip([kb1, kb2, kb3, kb4]) {
                let hf = contracted_hessian_sc(m, &sp.xi, sp.sc, &sp.acc, &sp.jx, &sp.ju, &kb);
                add_congruence(&mut hd, &hf, &sp.d);
            }
            lb += xb1 + xb2 + xb3 + xb4;
        }
        hess += hd;
    }
    IntervalEval {
        x_end: xj,
        a: s.fixed_view::<4, 4>(0, 0).into_owned(),
        b: s.column(4).into_owned(),
        cost: c,
        grad,
        hess,
    }
}

/// The end state and running cost of one interval, without derivatives (line search).
pub fn simulate_interval(
    m: &Model,
    spec: &IntervalSpec,
    cost: &QuadCost,
    x: &State,
    u: f64,
) -> (State, f64) {
    let h = spec.h;
    let mut xj = *x;
    let mut c = 0.0;
    if !spec.cost_on_substeps {
        c += cost.value(&xj, u);
    }
    for _ in 0..spec.substeps {
        if spec.cost_on_substeps {
            c += cost.value(&xj, u);
        }
        xj = rk4(m, &xj, u, h);
    }
    (xj, c)
}

/// One RK4 step with the same arithmetic as the sensitivity pass.
#[inline]
pub fn rk4(m: &Model, x: &State, u: f64, h: f64) -> State {
    let sc0 = x[1].sin_cos();
    let stage = |k: &State, ch: f64| {
        let sc = kernel::sin_cos_shift(sc0, x[1], k[1] * ch);
        kernel::f_sc(m, &(x + k * ch), u, sc)
    };
    let k1 = kernel::f_sc(m, x, u, sc0);
    let k2 = stage(&k1, 0.5 * h);
    let k3 = stage(&k2, 0.5 * h);
    let k4 = stage(&k3, h);
    x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_plant::{integrate, Method, Params};

    fn cost() -> QuadCost {
        QuadCost {
            wx: Vector4::new(1.0, 1.0, 0.0, 0.0),
            xref: Vector4::new(0.0, std::f64::consts::PI, 0.0, 0.0),
            wu: 10.0,
            uref: 0.0,
        }
    }

    #[test]
    fn first_order_matches_plant_sensitivities() {
        let m = Model::new(&Params::default());
        let x = Vector4::new(0.3, 2.2, -1.5, 6.0);
        let spec = IntervalSpec {
            h: 2e-3,
            substeps: 10,
            cost_on_substeps: false,
        };
        let mut ws = IntervalWorkspace::new(10);
        let e = eval_interval(&m, &spec, &cost(), &x, 4.0, None, &mut ws);
        let r = integrate::steps_sens(&m, Method::Rk4, &x, 4.0, 2e-3, 10);
        assert!((e.x_end - r.x).amax() < 1e-12);
        assert!((e.a - r.a).amax() < 1e-10 * r.a.amax());
        assert!((e.b - r.b).amax() < 1e-10 * r.b.amax());
        let (xs, _) = simulate_interval(&m, &spec, &cost(), &x, 4.0);
        assert!((xs - r.x).amax() < 1e-12);
    }

    /// Gradient of `lam' Phi + cost` with respect to z, from the first-order pass.
    fn lagr_grad(m: &Model, spec: &IntervalSpec, z: &Vector5, lam: &Vector4<f64>) -> Vector5 {
        let mut ws = IntervalWorkspace::new(spec.substeps);
        let x = Vector4::new(z[0], z[1], z[2], z[3]);
        let e = eval_interval(m, spec, &cost(), &x, z[4], None, &mut ws);
        let mut g = e.grad;
        let gx = e.a.tr_mul(lam);
        for i in 0..4 {
            g[i] += gx[i];
        }
        g[4] += e.b.dot(lam);
        g
    }

    #[test]
    fn exact_hessian_matches_finite_differences_of_the_gradient() {
        let m = Model::new(&Params::default());
        let lam = Vector4::new(3.0, -20.0, 0.7, -1.1);
        for on_sub in [false, true] {
            let spec = IntervalSpec {
                h: 2e-3,
                substeps: 10,
                cost_on_substeps: on_sub,
            };
            for z in [
                Vector5::new(0.3, 2.2, -1.5, 6.0, 4.0),
                Vector5::new(-0.8, 0.4, 3.0, -9.0, -7.0),
            ] {
                let mut ws = IntervalWorkspace::new(10);
                let x = Vector4::new(z[0], z[1], z[2], z[3]);
                let e = eval_interval(&m, &spec, &cost(), &x, z[4], Some(&lam), &mut ws);
                for j in 0..5 {
                    let eps = 1e-5 * (1.0 + z[j].abs());
                    let (mut zp, mut zm) = (z, z);
                    zp[j] += eps;
                    zm[j] -= eps;
                    let fd = (lagr_grad(&m, &spec, &zp, &lam) - lagr_grad(&m, &spec, &zm, &lam))
                        / (2.0 * eps);
                    for i in 0..5 {
                        let sc = fd[i].abs().max(e.hess[(i, j)].abs()).max(1.0);
                        assert!(
                            (fd[i] - e.hess[(i, j)]).abs() < 1e-6 * sc,
                            "sub={on_sub} ({i},{j}): {} vs fd {}",
                            e.hess[(i, j)],
                            fd[i]
                        );
                    }
                }
                assert!((e.hess - e.hess.transpose()).amax() < 1e-9 * e.hess.amax());
            }
        }
    }
}
