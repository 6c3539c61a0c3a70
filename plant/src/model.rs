//! The nonlinear Euler-Lagrange model of report section 2.2 in first-order form.
//!
//! State `x = [theta, alpha, theta_dot, alpha_dot]`, `alpha = 0` hanging down, upright at
//! `alpha = pi`; input `V` in volts. With `Jpp = mp lp^2 + Jp` and `h = mp lp Lr`:
//!
//! ```text
//! M(alpha) = [ Jtot + Jpp sin^2 a    h cos a ]
//!            [ h cos a               Jpp     ]
//! M qdd = [ Km/Rm V - (Br + Km^2/Rm) td - Ks th - 2 Jpp s c td ad + h s ad^2 ]
//!         [ -Bp ad - mp lp g s + Jpp s c td^2                               ]
//! ```
//!
//! `Jtot` is the whole theta-axis inertia at `alpha = 0` (it already contains `mp Lr^2`), so
//! the model is derived from the Lagrangian directly and does not use section 3's printed
//! matrices, which count `mp Lr^2` twice and carry sign and square typos. Static friction is a
//! simulator effect (see `sim`), not part of this smooth design model.

use crate::params::Params;
use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};

/// State vector `[theta, alpha, theta_dot, alpha_dot]`.
pub type State = Vector4<f64>;

/// The parameters the model can be differentiated with respect to (for identification).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum IdParam {
    /// Pendulum inertia term `Jp` [kg m^2] (pivot inertia `mp lp^2 + Jp`).
    Jp,
    /// Total arm-axis inertia `Jtot` [kg m^2] at alpha = 0.
    Jtot,
    /// Arm joint viscous damping `Br` [N m s/rad].
    Br,
    /// Pendulum joint viscous damping `Bp` [N m s/rad].
    Bp,
    /// Encoder cable stiffness `Ks` [N m/rad].
    Ks,
    /// Motor back-EMF/torque constant `Km` [V s/rad].
    Km,
}

impl IdParam {
    /// Every identifiable parameter, in the order of the identification's parameter vector.
    pub const ALL: [IdParam; 6] = [
        IdParam::Jp,
        IdParam::Jtot,
        IdParam::Br,
        IdParam::Bp,
        IdParam::Ks,
        IdParam::Km,
    ];

    /// The key of this parameter in a params file.
    pub fn key(self) -> &'static str {
        match self {
            IdParam::Jp => "Jp",
            IdParam::Jtot => "Jtot",
            IdParam::Br => "Br",
            IdParam::Bp => "Bp",
            IdParam::Ks => "Ks",
            IdParam::Km => "Km",
        }
    }

    /// Read this parameter from a `Params`.
    pub fn get(self, p: &Params) -> f64 {
        match self {
            IdParam::Jp => p.Jp,
            IdParam::Jtot => p.jtot(),
            IdParam::Br => p.Br,
            IdParam::Bp => p.Bp,
            IdParam::Ks => p.Ks,
            IdParam::Km => p.Km,
        }
    }

    /// Write this parameter into a `Params` (`Jtot` becomes explicit). `Km` sets `Kt` too,
    /// since the report's model uses one motor constant.
    pub fn set(self, p: &mut Params, v: f64) {
        match self {
            IdParam::Jp => p.Jp = v,
            IdParam::Jtot => p.Jtot = Some(v),
            IdParam::Br => p.Br = v,
            IdParam::Bp => p.Bp = v,
            IdParam::Ks => p.Ks = v,
            IdParam::Km => {
                p.Km = v;
                p.Kt = v;
            }
        }
    }
}

/// A name that is no [`IdParam`] key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown parameter `{0}` (expected one of Jp, Jtot, Br, Bp, Ks, Km)")]
pub struct UnknownParam(pub String);

impl std::str::FromStr for IdParam {
    type Err = UnknownParam;
    fn from_str(s: &str) -> Result<Self, UnknownParam> {
        IdParam::ALL
            .into_iter()
            .find(|p| p.key().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownParam(s.to_string()))
    }
}

/// The model coefficients, computed once from a `Params` (cheap to copy, no allocation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    /// Theta-axis inertia at alpha = 0.
    pub jtot: f64,
    /// Pendulum pivot inertia `mp lp^2 + Jp`.
    pub jpp: f64,
    /// Coupling `mp lp Lr`.
    pub h: f64,
    /// Gravity torque coefficient `mp lp g`.
    pub gp: f64,
    /// Effective arm damping `Br + Km^2/Rm` (viscous plus back-EMF).
    pub b1: f64,
    /// Pendulum damping `Bp`.
    pub bp: f64,
    /// Cable stiffness `Ks`.
    pub ks: f64,
    /// Input gain `Km/Rm` [N m / V].
    pub kv: f64,
    /// Kept for parameter sensitivities.
    pub br: f64,
    /// Back-EMF constant `Km` [V s/rad] (kept for parameter sensitivities).
    pub km: f64,
    /// Motor resistance `Rm` \[ohm\] (kept for parameter sensitivities).
    pub rm: f64,
}

impl Model {
    /// The coefficients of the report's section 2.2 model for these parameters.
    pub fn new(p: &Params) -> Self {
        Self {
            jtot: p.jtot(),
            jpp: p.jp_pivot(),
            h: p.mp * p.lp * p.Lr,
            gp: p.mp * p.lp * p.g,
            b1: p.Br + p.Km * p.Km / p.Rm,
            bp: p.Bp,
            ks: p.Ks,
            kv: p.Km / p.Rm,
            br: p.Br,
            km: p.Km,
            rm: p.Rm,
        }
    }

    /// Mass matrix `M(alpha)`.
    #[inline]
    pub fn mass(&self, alpha: f64) -> Matrix2<f64> {
        let (s, c) = alpha.sin_cos();
        self.mass_sc(s, c)
    }

    /// [`Model::mass`] from `(sin alpha, cos alpha)`.
    ///
    /// Why the `_sc` forms: `sin_cos(alpha)` is the most expensive operation of a model
    /// evaluation, and callers that evaluate many nearby points (the SQP's RK4 stage points)
    /// can update it incrementally; every `_sc` form is the same formula as its plain twin,
    /// which calls it.
    #[inline]
    pub fn mass_sc(&self, s: f64, c: f64) -> Matrix2<f64> {
        Matrix2::new(
            self.jtot + self.jpp * s * s,
            self.h * c,
            self.h * c,
            self.jpp,
        )
    }

    /// Generalised forces (everything but `M qdd`) for torque input `tau` on theta.
    #[inline]
    fn rhs(&self, x: &State, u: f64, tau_extra: f64) -> Vector2<f64> {
        let (s, c) = x[1].sin_cos();
        self.rhs_sc(x, u, tau_extra, s, c)
    }

    #[inline]
    fn rhs_sc(&self, x: &State, u: f64, tau_extra: f64, s: f64, c: f64) -> Vector2<f64> {
        let (td, ad) = (x[2], x[3]);
        Vector2::new(
            self.kv * u - self.b1 * td - self.ks * x[0] - 2.0 * self.jpp * s * c * td * ad
                + self.h * s * ad * ad
                + tau_extra,
            -self.bp * ad - self.gp * s + self.jpp * s * c * td * td,
        )
    }

    /// Accelerations `[theta_ddot, alpha_ddot]` with an extra torque on theta (e.g. friction).
    #[inline]
    pub fn accel_with_torque(&self, x: &State, u: f64, tau_extra: f64) -> Vector2<f64> {
        let m = self.mass(x[1]);
        solve2(&m, &self.rhs(x, u, tau_extra))
    }

    /// `x_dot = f(x, u)`.
    #[inline]
    pub fn f(&self, x: &State, u: f64) -> State {
        self.f_sc(x, u, x[1].sin_cos())
    }

    /// [`Model::f`] with `(sin alpha, cos alpha)` given.
    #[inline]
    pub fn f_sc(&self, x: &State, u: f64, (s, c): (f64, f64)) -> State {
        let a = solve2(&self.mass_sc(s, c), &self.rhs_sc(x, u, 0.0, s, c));
        Vector4::new(x[2], x[3], a[0], a[1])
    }

    /// `x_dot = f(x, u)` with an extra torque on theta.
    #[inline]
    pub fn f_with_torque(&self, x: &State, u: f64, tau_extra: f64) -> State {
        let a = self.accel_with_torque(x, u, tau_extra);
        Vector4::new(x[2], x[3], a[0], a[1])
    }

    /// Analytic Jacobians `(df/dx, df/du)` and the value `f(x, u)`.
    pub fn jacobians(&self, x: &State, u: f64) -> (State, Matrix4<f64>, Vector4<f64>) {
        self.jacobians_sc(x, u, x[1].sin_cos())
    }

    /// [`Model::jacobians`] with `(sin alpha, cos alpha)` given.
    #[inline]
    pub fn jacobians_sc(
        &self,
        x: &State,
        u: f64,
        (s, c): (f64, f64),
    ) -> (State, Matrix4<f64>, Vector4<f64>) {
        let (td, ad) = (x[2], x[3]);
        let minv = inv2(&self.mass_sc(s, c));
        let a = minv * self.rhs_sc(x, u, 0.0, s, c);
        let jpp = self.jpp;
        let c2s2 = c * c - s * s;
        // d rhs / d x (2 x 4)
        let dr1 = [
            -self.ks,
            -2.0 * jpp * c2s2 * td * ad + self.h * c * ad * ad,
            -self.b1 - 2.0 * jpp * s * c * ad,
            -2.0 * jpp * s * c * td + 2.0 * self.h * s * ad,
        ];
        let dr2 = [
            0.0,
            -self.gp * c + jpp * c2s2 * td * td,
            2.0 * jpp * s * c * td,
            -self.bp,
        ];
        // d M / d alpha applied to the accelerations: (dM/da) a.
        let dm_a = Vector2::new(
            2.0 * jpp * s * c * a[0] - self.h * s * a[1],
            -self.h * s * a[0],
        );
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
        let du = minv * Vector2::new(self.kv, 0.0);
        let fx = Vector4::new(td, ad, a[0], a[1]);
        (fx, jx, Vector4::new(0.0, 0.0, du[0], du[1]))
    }

    /// `df/dp` for one identified parameter (analytic).
    pub fn jacobian_param(&self, x: &State, u: f64, p: IdParam) -> Vector4<f64> {
        let (s, c) = x[1].sin_cos();
        let (td, ad) = (x[2], x[3]);
        let m = self.mass(x[1]);
        let minv = inv2(&m);
        let a = minv * self.rhs(x, u, 0.0);
        // d(M a - r)/dp = 0  =>  da/dp = M^-1 (dr/dp - dM/dp a)
        let rhs = match p {
            IdParam::Jp => {
                Vector2::new(-2.0 * s * c * td * ad, s * c * td * td)
                    - Vector2::new(s * s * a[0], a[1])
            }
            IdParam::Jtot => Vector2::new(-a[0], 0.0),
            IdParam::Br => Vector2::new(-td, 0.0),
            IdParam::Bp => Vector2::new(0.0, -ad),
            IdParam::Ks => Vector2::new(-x[0], 0.0),
            IdParam::Km => Vector2::new(u / self.rm - 2.0 * self.km / self.rm * td, 0.0),
        };
        let da = minv * rhs;
        Vector4::new(0.0, 0.0, da[0], da[1])
    }

    /// Pendulum energy with zero at the hanging rest position:
    /// `1/2 (mp lp^2 + Jp) alpha_dot^2 + mp g lp (1 - cos alpha)` (report section 10).
    pub fn pendulum_energy(&self, x: &State) -> f64 {
        0.5 * self.jpp * x[3] * x[3] + self.gp * (1.0 - x[1].cos())
    }

    /// Pendulum energy at rest upright, `2 mp g lp`.
    pub fn upright_energy(&self) -> f64 {
        2.0 * self.gp
    }

    /// Total mechanical energy: kinetic `1/2 qd^T M(alpha) qd`, gravity (zero hanging down) and
    /// cable spring `1/2 Ks theta^2`. Its time derivative is the input power minus damping.
    pub fn total_energy(&self, x: &State) -> f64 {
        let qd = Vector2::new(x[2], x[3]);
        let kin = 0.5 * (qd.transpose() * self.mass(x[1]) * qd)[(0, 0)];
        kin + self.gp * (1.0 - x[1].cos()) + 0.5 * self.ks * x[0] * x[0]
    }
}

#[inline]
fn inv2(m: &Matrix2<f64>) -> Matrix2<f64> {
    let det = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)];
    Matrix2::new(m[(1, 1)], -m[(0, 1)], -m[(1, 0)], m[(0, 0)]) / det
}

#[inline]
fn solve2(m: &Matrix2<f64>, r: &Vector2<f64>) -> Vector2<f64> {
    let det = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)];
    Vector2::new(
        (m[(1, 1)] * r[0] - m[(0, 1)] * r[1]) / det,
        (m[(0, 0)] * r[1] - m[(1, 0)] * r[0]) / det,
    )
}

/// `(sin(a + d), cos(a + d))` from `(sin a, cos a)` for a small increment `d`: the angle
/// addition with Taylor polynomials of `sin d`, `cos d` (truncation below 3e-19 for
/// `|d| <= 0.1`), `sin_cos` beyond that.
///
/// Why: the RK4 stage points of one substep differ from its start only by `c_i h k_i`
/// (`|d|` is a few 1e-2 at the fastest swings with 2 ms substeps), and `sin_cos` is the most
/// expensive operation of a model evaluation (measured at 18 % of the FHOCP's SQP solve with
/// one call per stage point, and the largest single cost of an LTV-MPC tick); this makes it
/// one call per substep (the SQP's kernel, [`crate::integrate::steps_sens_from`]).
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
    use super::*;

    fn points() -> Vec<(State, f64)> {
        vec![
            (Vector4::new(0.0, 0.0, 0.0, 0.0), 0.0),
            (Vector4::new(0.3, 1.1, -2.0, 5.0), 3.0),
            (Vector4::new(-1.2, 3.0, 4.0, -7.0), -8.0),
            (Vector4::new(0.7, -2.4, 1.5, 12.0), 6.5),
        ]
    }

    fn rel_close(a: f64, b: f64, tol: f64, scale: f64) -> bool {
        (a - b).abs() <= tol * (a.abs().max(b.abs()).max(scale))
    }

    #[test]
    fn sin_cos_shift_matches_sin_cos() {
        for &a in &[0.0, 0.7, -2.4, 3.1, 7.5, -12.0] {
            for &d in &[0.0, 1e-8, -3e-4, 0.02, -0.06, 0.1, -0.1, 0.3] {
                let (s, c) = sin_cos_shift(f64::sin_cos(a), a, d);
                let (se, ce) = (a + d).sin_cos();
                let tol = 2.0 * f64::EPSILON * (1.0 + a.abs());
                assert!((s - se).abs() < tol && (c - ce).abs() < tol, "a {a} d {d}");
            }
        }
    }

    #[test]
    fn state_jacobian_matches_finite_differences() {
        let m = Model::new(&Params::default());
        for (x, u) in points() {
            let (_, jx, ju) = m.jacobians(&x, u);
            for j in 0..4 {
                let h = 1e-6 * (1.0 + x[j].abs());
                let mut xp = x;
                let mut xm = x;
                xp[j] += h;
                xm[j] -= h;
                let fd = (m.f(&xp, u) - m.f(&xm, u)) / (2.0 * h);
                for i in 0..4 {
                    assert!(
                        rel_close(jx[(i, j)], fd[i], 1e-6, 1e-3),
                        "dx {i},{j}: {} vs {}",
                        jx[(i, j)],
                        fd[i]
                    );
                }
            }
            let h = 1e-5;
            let fd = (m.f(&x, u + h) - m.f(&x, u - h)) / (2.0 * h);
            for i in 0..4 {
                assert!(rel_close(ju[i], fd[i], 1e-6, 1e-3), "du {i}");
            }
        }
    }

    #[test]
    fn parameter_jacobian_matches_finite_differences() {
        let p0 = Params::default();
        for (x, u) in points() {
            for ip in IdParam::ALL {
                let an = Model::new(&p0).jacobian_param(&x, u, ip);
                let v = ip.get(&p0);
                let h = 1e-6 * v;
                let mut pp = p0;
                let mut pm = p0;
                ip.set(&mut pp, v + h);
                ip.set(&mut pm, v - h);
                let fd = (Model::new(&pp).f(&x, u) - Model::new(&pm).f(&x, u)) / (2.0 * h);
                let scale = fd.amax().max(an.amax()).max(1e-12);
                for i in 0..4 {
                    assert!(
                        (an[i] - fd[i]).abs() <= 1e-6 * scale,
                        "{ip:?} row {i}: {} vs {}",
                        an[i],
                        fd[i]
                    );
                }
            }
        }
    }

    #[test]
    fn energy_balance_without_damping_or_input() {
        // No damping; a vanishing motor constant removes the back-EMF damping too.
        let p = Params {
            Br: 0.0,
            Bp: 0.0,
            Km: 1e-12,
            Kt: 1e-12,
            ..Params::default()
        };
        let m = Model::new(&p);
        let x = Vector4::new(0.2, 2.0, 1.0, -3.0);
        // dE/dt = grad E . f must vanish for the conservative system.
        let h = 1e-6;
        let fx = m.f(&x, 0.0);
        let de = (m.total_energy(&(x + fx * h)) - m.total_energy(&(x - fx * h))) / (2.0 * h);
        assert!(de.abs() < 1e-9, "{de}");
        assert!(
            (m.upright_energy()
                - m.pendulum_energy(&Vector4::new(0.0, std::f64::consts::PI, 0.0, 0.0)))
            .abs()
                < 1e-15
        );
    }
}
