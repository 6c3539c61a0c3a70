//! The pendulum's right-hand side and its Jacobians with one `sin_cos` per point.
//!
//! Why: [`qube_plant::Model::f`] and [`qube_plant::Model::jacobians`] evaluate `sin_cos(alpha)`
//! separately in the mass matrix and in the generalised forces (two or three calls per
//! point), and the SQP evaluates 40 000 such points per iteration on the report's problem
//! (250 intervals x 10 RK4 substeps x 4 stages, plus the line search), where `sin_cos` was
//! measured at 20 % of the solve. These are the same formulas with the same operation order
//! (the test checks them against the plant's to the last bits), computed from one
//! `sin_cos`, which is also handed to the second-order term
//! ([`super::second_order::contracted_hessian_sc`]). Within one RK4 substep the stage points
//! get theirs from the substep start's by [`sin_cos_shift`] (one `sin_cos` per substep
//! instead of four; measured with the next item at about 12 % off both cold solves).

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};
use qube_plant::{Model, State};

#[inline]
fn mass(m: &Model, s: f64, c: f64) -> Matrix2<f64> {
    Matrix2::new(m.jtot + m.jpp * s * s, m.h * c, m.h * c, m.jpp)
}

#[inline]
fn rhs(m: &Model, x: &State, u: f64, s: f64, c: f64) -> Vector2<f64> {
    let (td, ad) = (x[2], x[3]);
    Vector2::new(
        m.kv * u - m.b1 * td - m.ks * x[0] - 2.0 * m.jpp * s * c * td * ad + m.h * s * ad * ad,
        -m.bp * ad - m.gp * s + m.jpp * s * c * td * td,
    )
}

/// `x_dot = f(x, u)`, as [`Model::f`].
#[inline]
pub fn f(m: &Model, x: &State, u: f64) -> State {
    f_sc(m, x, u, x[1].sin_cos())
}

/// [`f`] with `(sin alpha, cos alpha)` given.
#[inline]
pub fn f_sc(m: &Model, x: &State, u: f64, (s, c): (f64, f64)) -> State {
    let mm = mass(m, s, c);
    let r = rhs(m, x, u, s, c);
    let det = mm[(0, 0)] * mm[(1, 1)] - mm[(0, 1)] * mm[(1, 0)];
    let a = Vector2::new(
        (mm[(1, 1)] * r[0] - mm[(0, 1)] * r[1]) / det,
        (mm[(0, 0)] * r[1] - mm[(1, 0)] * r[0]) / det,
    );
    Vector4::new(x[2], x[3], a[0], a[1])
}

/// `(f, df/dx, df/du, (sin alpha, cos alpha))`, as [`Model::jacobians`].
#[inline]
pub fn jacobians(m: &Model, x: &State, u: f64) -> (State, Matrix4<f64>, Vector4<f64>, (f64, f64)) {
    jacobians_sc(m, x, u, x[1].sin_cos())
}

/// [`jacobians`] with `(sin alpha, cos alpha)` given.
#[inline]
pub fn jacobians_sc(
    m: &Model,
    x: &State,
    u: f64,
    (s, c): (f64, f64),
) -> (State, Matrix4<f64>, Vector4<f64>, (f64, f64)) {
    let (td, ad) = (x[2], x[3]);
    let mm = mass(m, s, c);
    let det = mm[(0, 0)] * mm[(1, 1)] - mm[(0, 1)] * mm[(1, 0)];
    let minv = Matrix2::new(mm[(1, 1)], -mm[(0, 1)], -mm[(1, 0)], mm[(0, 0)]) / det;
    let a = minv * rhs(m, x, u, s, c);
    let jpp = m.jpp;
    let c2s2 = c * c - s * s;
    let dr1 = [
        -m.ks,
        -2.0 * jpp * c2s2 * td * ad + m.h * c * ad * ad,
        -m.b1 - 2.0 * jpp * s * c * ad,
        -2.0 * jpp * s * c * td + 2.0 * m.h * s * ad,
    ];
    let dr2 = [
        0.0,
        -m.gp * c + jpp * c2s2 * td * td,
        2.0 * jpp * s * c * td,
        -m.bp,
    ];
    let dm_a = Vector2::new(2.0 * jpp * s * c * a[0] - m.h * s * a[1], -m.h * s * a[0]);
    let mut jx = Matrix4::zeros();
    jx[(0, 2)] = 1.0;
    jx[(1, 3)] = 1.0;
    for j in 0..4 {
        let mut col = Vector2::new(dr1[j], dr2[j]);
        if j == 1 {
            col -= dm_a;
        }
        let da = minv * col;
        jx[(2, j)] = da[0];
        jx[(3, j)] = da[1];
    }
    let du = minv * Vector2::new(m.kv, 0.0);
    let fx = Vector4::new(td, ad, a[0], a[1]);
    (fx, jx, Vector4::new(0.0, 0.0, du[0], du[1]), (s, c))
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

    use super::*;
    use qube_plant::Params;

    #[test]
    fn same_values_as_the_plant_model() {
        let m = Model::new(&Params::default());
        let pts = [
            (Vector4::new(0.3, 1.1, -2.0, 5.0), 3.0),
            (Vector4::new(-1.2, 3.0, 4.0, -7.0), -8.0),
            (Vector4::new(0.7, -2.4, 1.5, 12.0), 6.5),
            (Vector4::new(0.0, 0.0, 0.0, 0.0), 0.0),
            (Vector4::new(2.0, 7.5, -11.0, 30.0), 10.0),
        ];
        for (x, u) in pts {
            let fr = m.f(&x, u);
            let (fj, jxr, jur) = m.jacobians(&x, u);
            let ff = f(&m, &x, u);
            let (fk, jx, ju, (s, c)) = jacobians(&m, &x, u);
            let tol = |a: f64| 4.0 * f64::EPSILON * a.abs().max(1e-300);
            for i in 0..4 {
                assert!(
                    (ff[i] - fr[i]).abs() <= tol(fr[i]),
                    "f {i}: {} vs {}",
                    ff[i],
                    fr[i]
                );
                assert!((fk[i] - fj[i]).abs() <= tol(fj[i]));
                assert!((ju[i] - jur[i]).abs() <= tol(jur[i]));
                for j in 0..4 {
                    assert!((jx[(i, j)] - jxr[(i, j)]).abs() <= tol(jxr[(i, j)]).max(1e-300));
                }
            }
            assert_eq!((s, c), x[1].sin_cos());
        }
    }
}
