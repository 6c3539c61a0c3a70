//! Second derivatives of the pendulum's right-hand side, contracted with a weight vector.
//!
//! The exact Lagrangian Hessian of the multiple-shooting NLP needs, at every RK4 stage point,
//! `d^2 (w' f(x, u)) / dz^2` with `z = (theta, alpha, theta_dot, alpha_dot, V)`. Only the
//! accelerations `a = M(alpha)^-1 r(x, u)` are nonlinear; `theta` and `V` enter `r` linearly and
//! `M` depends on `alpha` alone, so with `y = M^-1 [w_2, w_3]`, `M' = dM/dalpha`,
//! `a_v = da/dv` (rows 2, 3 of the model's Jacobian):
//!
//! ```text
//! H_{v v'}     = y' r_{v v'}                              (v, v' != alpha)
//! H_{alpha v}  = y' r_{alpha v} - y' M' a_v
//! H_{alpha^2}  = y' (r_{alpha alpha} - M'' a) - 2 y' M' a_alpha
//! ```
//! (differentiate `M a = r` twice). A closed form costs a few dozen flops, against thousands
//! for forward-over-forward dual numbers; the test checks it against finite differences of the
//! model's analytic Jacobian.

use nalgebra::{Matrix2, Matrix4, SMatrix, Vector2, Vector4};
use qube_plant::{Model, State};

/// 5 x 5 matrix over `z = (x, u)`.
pub type Matrix5 = SMatrix<f64, 5, 5>;

/// `d^2 (w' f) / dz^2` at `(x, u)`, given the model's Jacobian there (`jx = df/dx`,
/// `ju = df/du`) and the accelerations `acc = f(x, u)[2..4]`. Components 0 and 1 of `w` do not
/// matter (the kinematic rows of `f` are linear).
#[inline]
pub fn contracted_hessian(
    m: &Model,
    x: &State,
    acc: &Vector2<f64>,
    jx: &Matrix4<f64>,
    ju: &Vector4<f64>,
    w: &Vector4<f64>,
) -> Matrix5 {
    contracted_hessian_sc(m, x, x[1].sin_cos(), acc, jx, ju, w)
}

/// [`contracted_hessian`] with `(sin alpha, cos alpha)` given (already computed with the
/// Jacobians, [`super::kernel::jacobians`]).
#[inline]
pub fn contracted_hessian_sc(
    m: &Model,
    x: &State,
    (s, c): (f64, f64),
    acc: &Vector2<f64>,
    jx: &Matrix4<f64>,
    ju: &Vector4<f64>,
    w: &Vector4<f64>,
) -> Matrix5 {
    let (td, ad) = (x[2], x[3]);
    let jpp = m.jpp;
    let sc = s * c;
    let c2 = c * c - s * s;
    let mass = Matrix2::new(m.jtot + jpp * s * s, m.h * c, m.h * c, jpp);
    let det = mass[(0, 0)] * mass[(1, 1)] - mass[(0, 1)] * mass[(1, 0)];
    let (w2, w3) = (w[2], w[3]);
    // y = M^-1 w_hat (M symmetric).
    let y = Vector2::new(
        (mass[(1, 1)] * w2 - mass[(0, 1)] * w3) / det,
        (mass[(0, 0)] * w3 - mass[(1, 0)] * w2) / det,
    );
    let dm = Matrix2::new(2.0 * jpp * sc, -m.h * s, -m.h * s, 0.0);
    let ddm = Matrix2::new(2.0 * jpp * c2, -m.h * c, -m.h * c, 0.0);
    let ym = dm * y; // M' y (M' symmetric)
    let a_of = |j: usize| Vector2::new(jx[(2, j)], jx[(3, j)]);
    let a_u = Vector2::new(ju[2], ju[3]);
    // Second derivatives of r.
    let r_aa = Vector2::new(
        8.0 * jpp * sc * td * ad - m.h * s * ad * ad,
        m.gp * s - 4.0 * jpp * sc * td * td,
    );
    let r_atd = Vector2::new(-2.0 * jpp * c2 * ad, 2.0 * jpp * c2 * td);
    let r_aad = Vector2::new(-2.0 * jpp * c2 * td + 2.0 * m.h * c * ad, 0.0);
    let r_tdtd = Vector2::new(0.0, 2.0 * jpp * sc);
    let r_tdad = Vector2::new(-2.0 * jpp * sc, 0.0);
    let r_adad = Vector2::new(2.0 * m.h * s, 0.0);

    let mut hm = Matrix5::zeros();
    hm[(1, 1)] = y.dot(&(r_aa - ddm * acc)) - 2.0 * ym.dot(&a_of(1));
    let h_at = -ym.dot(&a_of(0));
    let h_atd = y.dot(&r_atd) - ym.dot(&a_of(2));
    let h_aad = y.dot(&r_aad) - ym.dot(&a_of(3));
    let h_au = -ym.dot(&a_u);
    hm[(1, 0)] = h_at;
    hm[(0, 1)] = h_at;
    hm[(1, 2)] = h_atd;
    hm[(2, 1)] = h_atd;
    hm[(1, 3)] = h_aad;
    hm[(3, 1)] = h_aad;
    hm[(1, 4)] = h_au;
    hm[(4, 1)] = h_au;
    hm[(2, 2)] = y.dot(&r_tdtd);
    let h_tdad = y.dot(&r_tdad);
    hm[(2, 3)] = h_tdad;
    hm[(3, 2)] = h_tdad;
    hm[(3, 3)] = y.dot(&r_adad);
    hm
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_plant::Params;

    #[test]
    fn contracted_hessian_matches_finite_differences_of_the_jacobian() {
        let m = Model::new(&Params::default());
        let pts = [
            (Vector4::new(0.3, 1.1, -2.0, 5.0), 3.0),
            (Vector4::new(-1.2, 3.0, 4.0, -7.0), -8.0),
            (Vector4::new(0.7, -2.4, 1.5, 12.0), 6.5),
            (Vector4::new(0.0, 0.0, 0.0, 0.0), 0.0),
        ];
        let w = Vector4::new(0.4, -1.3, 2.1, 0.7);
        for (x, u) in pts {
            let (fx, jx, ju) = m.jacobians(&x, u);
            let acc = Vector2::new(fx[2], fx[3]);
            let h = contracted_hessian(&m, &x, &acc, &jx, &ju, &w);
            // gradient of w'f as a function of z = (x, u)
            let grad = |z: &[f64; 5]| -> [f64; 5] {
                let (_, jx, ju) = m.jacobians(&Vector4::new(z[0], z[1], z[2], z[3]), z[4]);
                let gx = jx.transpose() * w;
                [gx[0], gx[1], gx[2], gx[3], ju.dot(&w)]
            };
            let z = [x[0], x[1], x[2], x[3], u];
            for j in 0..5 {
                let e = 1e-6 * (1.0 + z[j].abs());
                let (mut zp, mut zm) = (z, z);
                zp[j] += e;
                zm[j] -= e;
                let (gp, gm) = (grad(&zp), grad(&zm));
                for i in 0..5 {
                    let fd = (gp[i] - gm[i]) / (2.0 * e);
                    let sc = fd.abs().max(h[(i, j)].abs()).max(1.0);
                    assert!(
                        (fd - h[(i, j)]).abs() < 1e-6 * sc,
                        "({i},{j}) at {x:?}: {} vs fd {fd}",
                        h[(i, j)]
                    );
                }
            }
            assert_eq!(h, h.transpose());
        }
    }
}
