//! The pendulum's right-hand side and its Jacobians with one `sin_cos` per RK4 substep.
//!
//! Why: the SQP evaluates 40 000 model points per iteration on the report's problem
//! (250 intervals x 10 RK4 substeps x 4 stages, plus the line search), where `sin_cos` was
//! measured at 20 % of the solve. The model itself is the plant's ([`Model::f_sc`],
//! [`Model::jacobians_sc`], which take `(sin alpha, cos alpha)`); this module hands the
//! `sin_cos` along (also to the second-order term,
//! [`super::second_order::contracted_hessian_sc`]) and, within one RK4 substep, gets the
//! stage points' from the substep start's by [`sin_cos_shift`] (one `sin_cos` per substep
//! instead of four; measured with the structured stage products at about 12 % off both cold
//! solves).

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

/// `(sin(a + d), cos(a + d))` from `(sin a, cos a)` for a small increment `d`: the angle
/// addition with Taylor polynomials of `sin d`, `cos d` (truncation below 3e-19 for
/// `|d| <= 0.1`), `sin_cos` beyond that.
///
/// Why: the RK4 stage points of one substep differ from its start only by `c_i h k_i`
/// (`|d|` is a few 1e-2 at the fastest swings with 2 ms substeps), and `sin_cos` was
/// measured at 18 % of the whole solve with one call per stage point; this makes it one
/// call per substep.
#[inline]
pub fn sin_cos_shift((s, c): (f64, f64), a: f64, d: f64) -> (f64, f64) {
    if d.abs() > 0.1 {
        return (a + d).sin_cos();
    }
    // Horner in d^2 with the reciprocal factorials (multiplications, no divisions).
    const S: [f64; 4] = [1.0 / 6.0, 1.0 / 120.0, 1.0 / 5040.0, 1.0 / 362880.0];
    const C: [f64; 5] = [0.5, 1.0 / 24.0, 1.0 / 720.0, 1.0 / 40320.0, 1.0 / 3628800.0];
    let d2 = d * d;
    let sd = d - d * d2 * (S[0] - d2 * (S[1] - d2 * (S[2] - d2 * S[3])));
    let cd = 1.0 - d2 * (C[0] - d2 * (C[1] - d2 * (C[2] - d2 * (C[3] - d2 * C[4]))));
    (s * cd + c * sd, c * cd - s * sd)
}

#[cfg(test)]
mod tests {
    #[test]
    fn sin_cos_shift_matches_sin_cos() {
        for &a in &[0.0, 0.7, -2.4, 3.1, 7.5, -12.0] {
            for &d in &[0.0, 1e-8, -3e-4, 0.02, -0.06, 0.1, -0.1, 0.3] {
                let (s, c) = super::sin_cos_shift(f64::sin_cos(a), a, d);
                let (se, ce) = (a + d).sin_cos();
                let tol = 2.0 * f64::EPSILON * (1.0 + a.abs());
                assert!((s - se).abs() < tol && (c - ce).abs() < tol, "a {a} d {d}");
            }
        }
    }
}
