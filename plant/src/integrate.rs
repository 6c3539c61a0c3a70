//! Explicit Runge-Kutta steps with the input held over the step, and their exact sensitivities.
//!
//! The sensitivities are the derivatives of the *discrete* map `x+ = Phi(x, u)` itself (not of
//! the continuous model), propagated stage by stage through the Butcher tableau with the
//! model's analytic Jacobians. They are what multiple shooting, the EKF and the LTV-MPC need:
//! `A_d = dPhi/dx`, `B_d = dPhi/du`, and `dPhi/dp` for identification.

use crate::model::{sin_cos_shift, IdParam, Model, State};
use nalgebra::{Matrix4, SMatrix, SVector, Vector4};

/// Which explicit Runge-Kutta scheme to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Heun's method (explicit trapezoid), the report's RK2 of section 2.3.6.
    Rk2,
    /// The classical fourth-order Runge-Kutta method.
    #[default]
    Rk4,
}

/// A discrete step with its sensitivities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepSens {
    /// The next state.
    pub x: State,
    /// `dx+/dx`.
    pub a: Matrix4<f64>,
    /// `dx+/du`.
    pub b: Vector4<f64>,
}

/// The model at the start of a step: `f(x, u)`, the Jacobians `df/dx`, `df/du` and
/// `(sin alpha, cos alpha)`, for [`steps_from`] and [`steps_sens_from`] (whose callers may
/// need the start's Jacobians themselves: the LTV-MPC compares them to decide whether a
/// stage's sensitivities must be recomputed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartEval {
    /// `f(x, u)`.
    pub f: State,
    /// `df/dx` at `(x, u)`.
    pub jx: Matrix4<f64>,
    /// `df/du` at `(x, u)`.
    pub ju: Vector4<f64>,
    /// `(sin alpha, cos alpha)` of `x`.
    pub sc: (f64, f64),
}

impl StartEval {
    /// Evaluate the model at `(x, u)` (one `sin_cos`).
    #[inline]
    pub fn new(m: &Model, x: &State, u: f64) -> Self {
        let sc = x[1].sin_cos();
        let (f, jx, ju) = m.jacobians_sc(x, u, sc);
        Self { f, jx, ju, sc }
    }
}

/// `(sin alpha, cos alpha)` of a step's stage points from the step start's by
/// [`sin_cos_shift`] (the points differ in alpha by at most `h |alpha_dot|`).
#[inline(always)]
fn shifted_sin_cos(x0: &State, sc0: (f64, f64)) -> impl Fn(&State) -> (f64, f64) {
    let a0 = x0[1];
    move |xi: &State| sin_cos_shift(sc0, a0, xi[1] - a0)
}

/// The exact `(sin alpha, cos alpha)` of every point.
#[inline(always)]
fn exact_sin_cos(xi: &State) -> (f64, f64) {
    xi[1].sin_cos()
}

/// One step of length `h` with `u` held.
#[inline]
pub fn step(m: &Model, method: Method, x: &State, u: f64, h: f64) -> State {
    step_with(m, method, x, u, h, m.f(x, u), exact_sin_cos)
}

/// One step from its start's `k1 = f(x, u)`, the stage points' `sin_cos` from `sc`.
#[inline(always)]
fn step_with(
    m: &Model,
    method: Method,
    x: &State,
    u: f64,
    h: f64,
    k1: State,
    sc: impl Fn(&State) -> (f64, f64),
) -> State {
    let f = |xi: &State| m.f_sc(xi, u, sc(xi));
    match method {
        Method::Rk4 => {
            let k2 = f(&(x + k1 * (0.5 * h)));
            let k3 = f(&(x + k2 * (0.5 * h)));
            let k4 = f(&(x + k3 * h));
            x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
        }
        Method::Rk2 => {
            let k2 = f(&(x + k1 * h));
            x + (k1 + k2) * (0.5 * h)
        }
    }
}

/// One step of length `h` with its exact sensitivities `A_d`, `B_d`.
pub fn step_sens(m: &Model, method: Method, x: &State, u: f64, h: f64) -> StepSens {
    step_sens_with(m, method, x, u, h, m.jacobians(x, u), exact_sin_cos)
}

/// [`step_sens`] from the start's `(f, df/dx, df/du)`, the stage points' `sin_cos` from `sc`.
#[inline(always)]
fn step_sens_with(
    m: &Model,
    method: Method,
    x: &State,
    u: f64,
    h: f64,
    start: (State, Matrix4<f64>, Vector4<f64>),
    sc: impl Fn(&State) -> (f64, f64),
) -> StepSens {
    let eye = Matrix4::identity();
    let jac = |xi: &State| m.jacobians_sc(xi, u, sc(xi));
    match method {
        Method::Rk4 => {
            let (k1, j1, b1) = start;
            let (kx1, ku1) = (j1, b1);
            let x2 = x + k1 * (0.5 * h);
            let (k2, j2, b2) = jac(&x2);
            let kx2 = jac_mul(&j2, &(eye + kx1 * (0.5 * h)));
            let ku2 = jac_mul(&j2, &(ku1 * (0.5 * h))) + b2;
            let x3 = x + k2 * (0.5 * h);
            let (k3, j3, b3) = jac(&x3);
            let kx3 = jac_mul(&j3, &(eye + kx2 * (0.5 * h)));
            let ku3 = jac_mul(&j3, &(ku2 * (0.5 * h))) + b3;
            let x4 = x + k3 * h;
            let (k4, j4, b4) = jac(&x4);
            let kx4 = jac_mul(&j4, &(eye + kx3 * h));
            let ku4 = jac_mul(&j4, &(ku3 * h)) + b4;
            let w = h / 6.0;
            StepSens {
                x: x + (k1 + (k2 + k3) * 2.0 + k4) * w,
                a: eye + (kx1 + (kx2 + kx3) * 2.0 + kx4) * w,
                b: (ku1 + (ku2 + ku3) * 2.0 + ku4) * w,
            }
        }
        Method::Rk2 => {
            let (k1, j1, b1) = start;
            let x2 = x + k1 * h;
            let (k2, j2, b2) = jac(&x2);
            let kx2 = jac_mul(&j2, &(eye + j1 * h));
            let ku2 = jac_mul(&j2, &(b1 * h)) + b2;
            StepSens {
                x: x + (k1 + k2) * (0.5 * h),
                a: eye + (j1 + kx2) * (0.5 * h),
                b: (b1 + ku2) * (0.5 * h),
            }
        }
    }
}

/// `n` steps of length `h` with `u` held (one shooting interval), with composed sensitivities.
pub fn steps_sens(m: &Model, method: Method, x: &State, u: f64, h: f64, n: usize) -> StepSens {
    if n == 0 {
        return StepSens {
            x: *x,
            a: Matrix4::identity(),
            b: Vector4::zeros(),
        };
    }
    // The first step is the composition's start (`A I`, `A 0 + B` are `A`, `B`): one step
    // per stage (the LTV-MPC's `stage_ticks = 1`) costs one `step_sens` and no products.
    compose(n, step_sens(m, method, x, u, h), |xs| {
        step_sens(m, method, xs, u, h)
    })
}

/// The sensitivities of `n` steps from the first one's and those of each further step.
#[inline(always)]
fn compose(n: usize, first: StepSens, next: impl Fn(&State) -> StepSens) -> StepSens {
    let mut acc = first;
    for _ in 1..n {
        let s = next(&acc.x);
        acc.b = s.a * acc.b + s.b;
        acc.a = s.a * acc.a;
        acc.x = s.x;
    }
    acc
}

/// [`steps`] (`n >= 1` steps) from the first step's start evaluation `e`, with one `sin_cos`
/// a step: the stage points' come from their step start's by [`sin_cos_shift`]. The same
/// arithmetic as [`steps`] but for those few-ulp differences of `sin`, `cos` (not its bits).
/// For the LTV-MPC, which needs the start's Jacobians anyway and evaluates 50 stages a tick.
pub fn steps_from(
    m: &Model,
    method: Method,
    x: &State,
    u: f64,
    h: f64,
    n: usize,
    e: &StartEval,
) -> State {
    if n == 0 {
        return *x;
    }
    let mut xn = step_with(m, method, x, u, h, e.f, shifted_sin_cos(x, e.sc));
    for _ in 1..n {
        let sc0 = xn[1].sin_cos();
        let k1 = m.f_sc(&xn, u, sc0);
        xn = step_with(m, method, &xn, u, h, k1, shifted_sin_cos(&xn, sc0));
    }
    xn
}

/// [`steps_sens`] likewise: from the first step's start evaluation `e`, one `sin_cos` a step.
/// The exact sensitivities of [`steps_from`]'s map (to the same few ulp).
pub fn steps_sens_from(
    m: &Model,
    method: Method,
    x: &State,
    u: f64,
    h: f64,
    n: usize,
    e: &StartEval,
) -> StepSens {
    if n == 0 {
        return steps_sens(m, method, x, u, h, 0);
    }
    let near = |xs: &State, sc0: (f64, f64), start| {
        step_sens_with(m, method, xs, u, h, start, shifted_sin_cos(xs, sc0))
    };
    compose(n, near(x, e.sc, (e.f, e.jx, e.ju)), |xs| {
        let sc0 = xs[1].sin_cos();
        near(xs, sc0, m.jacobians_sc(xs, u, sc0))
    })
}

/// `J M` for a state Jacobian `J = df/dx` of [`Model::jacobians`], whose first two rows are
/// the kinematic rows `[0 0 1 0]`, `[0 0 0 1]` (`d theta/dt = theta_dot`, `d alpha/dt =
/// alpha_dot`): those rows of the product are the last two rows of `M`, and only the two
/// dynamic rows take a product. The dynamic rows sum in nalgebra's order (`((j0 m0 + j1 m1) +
/// j2 m2) + j3 m3`), so the result has the bits of `J * M` for finite `M` (at most the sign
/// of a zero differs in the kinematic rows). Half the multiplications of the dense product
/// in the RK4 sensitivities, which the LTV-MPC evaluates 50 times a tick.
#[inline(always)]
fn jac_mul<const C: usize>(j: &Matrix4<f64>, m: &SMatrix<f64, 4, C>) -> SMatrix<f64, 4, C> {
    debug_assert!(
        j.row(0) == nalgebra::RowVector4::new(0.0, 0.0, 1.0, 0.0)
            && j.row(1) == nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0),
        "jac_mul: not a state Jacobian of the model"
    );
    let mut r = SMatrix::<f64, 4, C>::zeros();
    for c in 0..C {
        r[(0, c)] = m[(2, c)];
        r[(1, c)] = m[(3, c)];
        for i in 2..4 {
            r[(i, c)] = j[(i, 0)] * m[(0, c)]
                + j[(i, 1)] * m[(1, c)]
                + j[(i, 2)] * m[(2, c)]
                + j[(i, 3)] * m[(3, c)];
        }
    }
    r
}

/// `n` steps of length `h` with `u` held.
#[inline]
pub fn steps(m: &Model, method: Method, x: &State, u: f64, h: f64, n: usize) -> State {
    let mut x = *x;
    for _ in 0..n {
        x = step(m, method, &x, u, h);
    }
    x
}

/// The partial derivative of one step with respect to a model parameter, `dPhi/dp` at fixed
/// `(x, u)` (exact, stage by stage). Simulation sensitivities follow as
/// `S_{k+1} = A_d S_k + dPhi/dp`.
pub fn step_param_sens(
    m: &Model,
    method: Method,
    x: &State,
    u: f64,
    h: f64,
    p: IdParam,
) -> Vector4<f64> {
    match method {
        Method::Rk4 => {
            let k1 = m.f(x, u);
            let d1 = m.jacobian_param(x, u, p);
            let x2 = x + k1 * (0.5 * h);
            let (k2, j2, _) = m.jacobians(&x2, u);
            let d2 = j2 * (d1 * (0.5 * h)) + m.jacobian_param(&x2, u, p);
            let x3 = x + k2 * (0.5 * h);
            let (k3, j3, _) = m.jacobians(&x3, u);
            let d3 = j3 * (d2 * (0.5 * h)) + m.jacobian_param(&x3, u, p);
            let x4 = x + k3 * h;
            let (_, j4, _) = m.jacobians(&x4, u);
            let d4 = j4 * (d3 * h) + m.jacobian_param(&x4, u, p);
            (d1 + (d2 + d3) * 2.0 + d4) * (h / 6.0)
        }
        Method::Rk2 => {
            let k1 = m.f(x, u);
            let d1 = m.jacobian_param(x, u, p);
            let x2 = x + k1 * h;
            let (_, j2, _) = m.jacobians(&x2, u);
            let d2 = j2 * (d1 * h) + m.jacobian_param(&x2, u, p);
            (d1 + d2) * (0.5 * h)
        }
    }
}

/// Exact zero-order-hold discretisation of `x_dot = A x + B u` over `ts`:
/// `exp([[A, B], [0, 0]] ts) = [[Ad, Bd], [0, I]]`.
/// Non-finite or overflowing input is an error, never a hang ([`crate::lti::eig::expm`]).
pub fn zoh<const N: usize, const M: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, M>,
    ts: f64,
) -> Result<(SMatrix<f64, N, N>, SMatrix<f64, N, M>), crate::lti::NumericError> {
    let n = N + M;
    let mut aug = nalgebra::DMatrix::<f64>::zeros(n, n);
    aug.view_mut((0, 0), (N, N)).copy_from(&(a * ts));
    aug.view_mut((0, N), (N, M)).copy_from(&(b * ts));
    let e = crate::lti::eig::expm(&aug)?;
    Ok((
        e.fixed_view::<N, N>(0, 0).into_owned(),
        e.fixed_view::<N, M>(0, N).into_owned(),
    ))
}

/// A convenience for `x_dot = A x + B u` with a vector input (`M = 1`).
pub fn zoh_siso<const N: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SVector<f64, N>,
    ts: f64,
) -> Result<(SMatrix<f64, N, N>, SVector<f64, N>), crate::lti::NumericError> {
    zoh::<N, 1>(a, b, ts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;

    /// The structured products equal nalgebra's dense ones exactly (value for value; only a
    /// zero's sign may differ), and the composed `steps_sens` equals the composition started
    /// from `(I, 0)`: the LTV-MPC and the campaigns keep their bits.
    #[test]
    fn structured_products_equal_the_dense_ones() {
        let m = Model::new(&Params::default());
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for _ in 0..500 {
            let x = Vector4::new(rnd() * 2.0, rnd() * 7.0, rnd() * 20.0, rnd() * 40.0);
            let u = rnd() * 10.0;
            let (_, j, _) = m.jacobians(&x, u);
            let mm = Matrix4::from_fn(|_, _| rnd() * 3.0);
            let v = Vector4::from_fn(|_, _| rnd());
            assert_eq!(jac_mul(&j, &mm), j * mm);
            assert_eq!(jac_mul(&j, &v), j * v);
            for method in [Method::Rk4, Method::Rk2] {
                for n in 0..4 {
                    let mut acc = StepSens {
                        x,
                        a: Matrix4::identity(),
                        b: Vector4::zeros(),
                    };
                    for _ in 0..n {
                        let s = step_sens(&m, method, &acc.x, u, 2e-3);
                        acc.b = s.a * acc.b + s.b;
                        acc.a = s.a * acc.a;
                        acc.x = s.x;
                    }
                    assert_eq!(steps_sens(&m, method, &x, u, 2e-3, n), acc);
                }
            }
        }
    }

    /// The one-`sin_cos`-a-step forms equal the plain ones to a few ulp, with and without
    /// sensitivities, on several steps and both methods, including fast swings whose stage
    /// points are more than 0.1 rad apart (where the shift falls back to `sin_cos`).
    #[test]
    fn steps_from_a_start_evaluation_equal_the_plain_steps() {
        let m = Model::new(&Params::default());
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-13 * a.abs().max(b.abs()).max(1.0);
        for (x, u) in [
            (Vector4::new(0.3, 2.2, -1.5, 6.0), 4.0),
            (Vector4::new(-1.0, -7.5, 12.0, -30.0), -9.0),
            (Vector4::new(0.0, 3.1, 0.0, 120.0), 0.0),
        ] {
            for method in [Method::Rk4, Method::Rk2] {
                for n in 0..4 {
                    let e = StartEval::new(&m, &x, u);
                    let h = if x[3].abs() > 100.0 { 5e-3 } else { 2e-3 };
                    let (fast, plain) = (
                        steps_sens_from(&m, method, &x, u, h, n, &e),
                        steps_sens(&m, method, &x, u, h, n),
                    );
                    let xs = steps_from(&m, method, &x, u, h, n, &e);
                    for i in 0..4 {
                        assert!(close(fast.x[i], plain.x[i]), "{method:?} {n} x{i}");
                        assert!(close(xs[i], plain.x[i]), "{method:?} {n} steps x{i}");
                        assert!(close(fast.b[i], plain.b[i]), "{method:?} {n} b{i}");
                        for j in 0..4 {
                            assert!(close(fast.a[(i, j)], plain.a[(i, j)]), "{method:?} a{i}{j}");
                        }
                    }
                }
            }
        }
    }

    fn fd_check(method: Method) {
        let m = Model::new(&Params::default());
        let x = Vector4::new(0.3, 2.2, -1.5, 6.0);
        let (u, h) = (4.0, 2e-3);
        let s = steps_sens(&m, method, &x, u, h, 10);
        for j in 0..4 {
            let e = 1e-6;
            let mut xp = x;
            let mut xm = x;
            xp[j] += e;
            xm[j] -= e;
            let fd =
                (steps(&m, method, &xp, u, h, 10) - steps(&m, method, &xm, u, h, 10)) / (2.0 * e);
            for i in 0..4 {
                let sc = fd[i].abs().max(s.a[(i, j)].abs()).max(1e-3);
                assert!(
                    (s.a[(i, j)] - fd[i]).abs() < 1e-6 * sc,
                    "{method:?} A {i}{j}"
                );
            }
        }
        let e = 1e-5;
        let fd =
            (steps(&m, method, &x, u + e, h, 10) - steps(&m, method, &x, u - e, h, 10)) / (2.0 * e);
        for i in 0..4 {
            let sc = fd[i].abs().max(1e-3);
            assert!((s.b[i] - fd[i]).abs() < 1e-6 * sc, "{method:?} B {i}");
        }
        assert_eq!(s.x, steps(&m, method, &x, u, h, 10));
    }

    #[test]
    fn rk4_sensitivities_are_exact() {
        fd_check(Method::Rk4);
    }

    #[test]
    fn rk2_sensitivities_are_exact() {
        fd_check(Method::Rk2);
    }

    #[test]
    fn parameter_step_sensitivity_matches_fd() {
        let p0 = Params::default();
        let x = Vector4::new(0.3, 2.2, -1.5, 6.0);
        for method in [Method::Rk2, Method::Rk4] {
            for ip in IdParam::ALL {
                let an = step_param_sens(&Model::new(&p0), method, &x, 3.0, 2e-3, ip);
                let v = ip.get(&p0);
                let (mut pp, mut pm) = (p0, p0);
                ip.set(&mut pp, v * (1.0 + 1e-6));
                ip.set(&mut pm, v * (1.0 - 1e-6));
                let fd = (step(&Model::new(&pp), method, &x, 3.0, 2e-3)
                    - step(&Model::new(&pm), method, &x, 3.0, 2e-3))
                    / (2e-6 * v);
                let sc = fd.amax().max(1e-12);
                assert!(
                    (an - fd).amax() < 1e-6 * sc,
                    "{method:?} {ip:?}: {an} vs {fd}"
                );
            }
        }
    }

    #[test]
    fn rk4_converges_at_fourth_order() {
        let m = Model::new(&Params::default());
        let x = Vector4::new(0.0, 3.0, 0.0, 0.0);
        let reference = steps(&m, Method::Rk4, &x, 1.0, 1e-4, 1000);
        let e1 = (steps(&m, Method::Rk4, &x, 1.0, 1e-2, 10) - reference).norm();
        let e2 = (steps(&m, Method::Rk4, &x, 1.0, 5e-3, 20) - reference).norm();
        let order = (e1 / e2).log2();
        assert!(order > 3.7 && order < 4.3, "order {order}");
    }

    #[test]
    fn zoh_matches_closed_form_first_order() {
        // x_dot = -a x + b u  =>  Ad = exp(-a T), Bd = b/a (1 - exp(-a T)).
        let a = SMatrix::<f64, 1, 1>::new(-3.0);
        let b = SMatrix::<f64, 1, 1>::new(2.0);
        let (ad, bd) = zoh(&a, &b, 0.1).unwrap();
        assert!((ad[0] - (-0.3f64).exp()).abs() < 1e-14);
        assert!((bd[0] - 2.0 / 3.0 * (1.0 - (-0.3f64).exp())).abs() < 1e-14);
    }
}
