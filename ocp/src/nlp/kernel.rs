//! The pendulum's right-hand side and its Jacobians with one `sin_cos` per RK4 substep.
//!
//! Why: the SQP evaluates 40 000 model points per iteration on the report's problem
//! (250 intervals x 10 RK4 substeps x 4 stages, plus the line search), and `sin_cos` is a
//! large share of each evaluation. The model itself is the plant's ([`Model::f_sc`],
//! [`Model::jacobians_sc`], which take `(sin alpha, cos alpha)`); this module hands the
//! `sin_cos` along (also to the second-order term,
//! [`super::second_order::contracted_hessian_sc`]) and, within one RK4 substep, gets the
//! stage points' from the substep start's by [`sin_cos_shift`] (one `sin_cos` per substep
//! instead of four; the profile and the gain are in `docs/benchmarks.md`, "SQP design
//! figures").

use nalgebra::{Matrix4, Vector4};
use qube_plant::{Model, State};

/// `x_dot = f(x, u)`, as [`Model::f`].
#[inline]
pub fn f(m: &Model, x: &State, u: f64) -> State {
    m.f(x, u)
}

/// [`f`] with `(sin alpha, cos alpha)` given.
#[inline]
pub fn f_sc(m: &Model, x: &State, u: f64, sc: (f64, f64)) -> State {
    m.f_sc(x, u, sc)
}

/// `(f, df/dx, df/du, (sin alpha, cos alpha))`, as [`Model::jacobians`].
#[inline]
pub fn jacobians(m: &Model, x: &State, u: f64) -> (State, Matrix4<f64>, Vector4<f64>, (f64, f64)) {
    jacobians_sc(m, x, u, x[1].sin_cos())
}

/// [`jacobians`] with `(sin alpha, cos alpha)` given (and handed back).
#[inline]
pub fn jacobians_sc(
    m: &Model,
    x: &State,
    u: f64,
    sc: (f64, f64),
) -> (State, Matrix4<f64>, Vector4<f64>, (f64, f64)) {
    let (fx, jx, ju) = m.jacobians_sc(x, u, sc);
    (fx, jx, ju, sc)
}

/// `(sin(a + d), cos(a + d))` from `(sin a, cos a)` for a small `d`
/// ([`qube_plant::model::sin_cos_shift`]: the model's, shared with the LTV-MPC's steps).
pub use qube_plant::model::sin_cos_shift;
