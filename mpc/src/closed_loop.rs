//! The arm loop `theta_ref -> theta` as a linear state-space model, assembled from a design:
//! plant, estimator and controller states together, for the closed-loop frequency validation
//! of report sections 7 and 9.3 (the model curves of figures 26 and 34-37).
//!
//! Two models of the same loop:
//! - [`ArmLoop::discrete`]: the loop **as the runtime runs it** at `Ts`: the exact ZOH plant
//!   (`Ad`, `Bd`), the estimator's own difference equations (Tustin filtered derivative of
//!   `qube_mpc::estimators::FilteredDerivative`, current-form observer of
//!   `estimators::LinearObserver` fed the previous applied input), the controller of
//!   `qube_runtime::control` (state feedback `u = -K (xhat - x_ref) - k_z z` with the forward
//!   Euler integrator `z+ = z + Ts (theta_ref - thetahat)` updated after the command; the IFB
//!   PID with its exact lag and backward-Euler derivative filter). The command computed from
//!   the sample at `t_k` is held over `[t_k, t_{k+1})`, as the simulator device and the QUBE
//!   apply it. Its response at `z = e^{j w Ts}` is what the sampled sine fit measures, with no
//!   further correction.
//! - [`ArmLoop::continuous`]: the continuous-time design the gains were computed for
//!   (continuous filters, observers with their continuous gain `L`, ideal integrator and PID);
//!   the report's "closed-loop transfer function".
//!
//! Both have two inputs, `[theta_ref, theta_ref_dot]` (the state feedback regulates
//! `theta_dot - theta_ref_dot`, the runtime feeds the reference's analytic rate forward), and
//! one output, the measured arm angle `theta`. For a sine reference the rate is `j w` times the
//! reference in both the continuous and the sampled domain, so
//! [`ArmLoop::theta_over_ref`] = `G_0 + j w G_1`.
//!
//! All of this is about an equilibrium (upright for the state-feedback designs, hanging for
//! the section-7 PID) in deviation coordinates; saturation and the anti-windup freezing are
//! inactive for the small sines of a frequency validation.

use crate::pid::PidGains;
use nalgebra::{Complex, DMatrix, DVector, Matrix4x2};
use qube_plant::lti::LinearPlant;
use qube_plant::lti::{StateSpace, StateSpaceError};

/// How the controller gets the state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopEstimator {
    /// The true state (a reference for tests: `xhat = x`).
    Exact,
    /// Angles passed through, rates by the filtered derivative `wc s / (s + wc)` at
    /// `cutoff_hz` (Tustin at `Ts` in the discrete model).
    FilteredDerivative {
        /// Cutoff of the derivative filter \[Hz\].
        cutoff_hz: f64,
    },
    /// Linear observer: current-form discrete gain `l_current` (the one the runtime runs) and
    /// the continuous gain `l_continuous` for the continuous model.
    Observer {
        /// Discrete current-form observer gain (4x2, columns theta, alpha), for the sampled loop.
        l_current: Matrix4x2<f64>,
        /// Continuous observer gain, for the continuous-time loop.
        l_continuous: Matrix4x2<f64>,
    },
}

/// The controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopController {
    /// `u = -K (xhat - [theta_ref, 0, theta_ref_dot, 0]) - k_z z`, `z' = theta_ref - thetahat`
    /// (`k_z = None`: plain state feedback).
    StateFeedback {
        /// State-feedback gain `K` on `[theta, alpha, theta_dot, alpha_dot]` [V/rad, V s/rad].
        k: [f64; 4],
        /// Integral gain `k_z` [V/(rad s)] on `z`; `None` for plain state feedback.
        kz: Option<f64>,
    },
    /// The report's IFB PID on the measured arm angle (section 6).
    Pid {
        /// The PID gains (report section 6 notation).
        gains: PidGains,
    },
    /// Section 9.6: plain state feedback plus the PID on the estimated arm angle entering with
    /// `sign` (-1 around the upright loop).
    PidPlusStateFeedback {
        /// State-feedback gain `K` (report section 8.1).
        k: [f64; 4],
        /// Gains of the arm-angle PID.
        gains: PidGains,
        /// Sign with which the PID output enters (-1 around the upright loop).
        sign: f64,
    },
}

/// Plant, estimator and controller of one arm loop.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmLoop {
    /// The linearised plant (continuous and ZOH-discretised).
    pub plant: LinearPlant,
    /// How the controller gets its state.
    pub estimator: LoopEstimator,
    /// The control law.
    pub controller: LoopController,
}

/// A linear form over `[states..., theta_ref, theta_ref_dot]`.
type Form = DVector<f64>;

/// Builds the forms of the loop quantities: `x` occupies states `0..4`, then the estimator's
/// and the controller's states.
struct Builder {
    n: usize,
}

impl Builder {
    fn var(&self, i: usize) -> Form {
        let mut f = Form::zeros(self.n + 2);
        f[i] = 1.0;
        f
    }
    fn zero(&self) -> Form {
        Form::zeros(self.n + 2)
    }
    fn r(&self) -> Form {
        self.var(self.n)
    }
    fn rd(&self) -> Form {
        self.var(self.n + 1)
    }
}

fn comb(terms: &[(f64, &Form)]) -> Form {
    let mut out = terms[0].1 * terms[0].0;
    for (c, f) in &terms[1..] {
        out += *f * *c;
    }
    out
}

fn n_est(e: &LoopEstimator, discrete: bool) -> usize {
    match e {
        LoopEstimator::Exact => 0,
        // Discrete: previous angles and rates; continuous: the two filter states.
        LoopEstimator::FilteredDerivative { .. } => {
            if discrete {
                4
            } else {
                2
            }
        }
        // Discrete: previous estimate and previous applied input; continuous: the estimate.
        LoopEstimator::Observer { .. } => {
            if discrete {
                5
            } else {
                4
            }
        }
    }
}

fn n_ctl(c: &LoopController, discrete: bool) -> usize {
    match c {
        LoopController::StateFeedback { kz, .. } => usize::from(kz.is_some()),
        // Discrete: IFB lag w, derivative d, previous angle; continuous: integral, filter.
        LoopController::Pid { .. } | LoopController::PidPlusStateFeedback { .. } => {
            if discrete {
                3
            } else {
                2
            }
        }
    }
}

/// Discrete PID coefficients as `qube_runtime::control::Pid::new` computes them.
struct PidCoef {
    kp: f64,
    a: f64,
    cd: f64,
    kd_eff: f64,
    ti: f64,
    td: f64,
    tf: f64,
}

fn pid_coef(g: &PidGains, ts: f64) -> PidCoef {
    let ti = g.kp / g.ki;
    let td = g.kd / g.kp;
    let tf = td / g.n;
    PidCoef {
        kp: g.kp,
        a: (-ts / ti).exp(),
        cd: tf / (tf + ts),
        kd_eff: g.kp * td / (tf + ts),
        ti,
        td,
        tf,
    }
}

fn sf_law(b: &Builder, k: &[f64; 4], xhat: &[Form; 4]) -> Form {
    let mut u = comb(&[(k[0], &b.r()), (k[2], &b.rd())]);
    for i in 0..4 {
        u -= &xhat[i] * k[i];
    }
    u
}

impl ArmLoop {
    /// A loop of `plant`, `estimator` and `controller`.
    pub fn new(plant: LinearPlant, estimator: LoopEstimator, controller: LoopController) -> Self {
        Self {
            plant,
            estimator,
            controller,
        }
    }

    /// The loop as run at `plant.ts` (see the module docs).
    pub fn discrete(&self) -> Result<StateSpace, StateSpaceError> {
        let p = &self.plant;
        let ts = p.ts;
        let ne = n_est(&self.estimator, true);
        let n = 4 + ne + n_ctl(&self.controller, true);
        let b = Builder { n };
        let x: [Form; 4] = std::array::from_fn(|i| b.var(i));
        let y = [x[0].clone(), x[1].clone()];
        // The estimate at t_k and the estimator's next memory (except what needs u).
        let mut next = vec![b.zero(); n];
        let xhat: [Form; 4] = match self.estimator {
            LoopEstimator::Exact => x.clone(),
            LoopEstimator::FilteredDerivative { cutoff_hz } => {
                let wc = 2.0 * std::f64::consts::PI * cutoff_hz;
                let c_in = 2.0 * wc / (2.0 + wc * ts);
                let c_fb = (2.0 - wc * ts) / (2.0 + wc * ts);
                let yp = [b.var(4), b.var(5)];
                let vp = [b.var(6), b.var(7)];
                let v: [Form; 2] = std::array::from_fn(|i| {
                    comb(&[(c_fb, &vp[i]), (c_in, &y[i]), (-c_in, &yp[i])])
                });
                next[4] = y[0].clone();
                next[5] = y[1].clone();
                next[6] = v[0].clone();
                next[7] = v[1].clone();
                [y[0].clone(), y[1].clone(), v[0].clone(), v[1].clone()]
            }
            LoopEstimator::Observer { l_current, .. } => {
                let dp: [Form; 4] = std::array::from_fn(|i| b.var(4 + i));
                let up = b.var(8);
                // pred = Ad d_prev + Bd u_prev; d = pred + Lc (y - C pred).
                let pred: [Form; 4] = std::array::from_fn(|i| {
                    let mut f = &up * p.bd[i];
                    for (j, dj) in dp.iter().enumerate() {
                        f += dj * p.ad[(i, j)];
                    }
                    f
                });
                let d: [Form; 4] = std::array::from_fn(|i| {
                    let mut f = pred[i].clone();
                    for o in 0..2 {
                        f += (&y[o] - &pred[o]) * l_current[(i, o)];
                    }
                    f
                });
                next[4..8].clone_from_slice(&d);
                d
            }
        };
        let c0 = 4 + ne;
        let u = match self.controller {
            LoopController::StateFeedback { k, kz } => {
                let mut u = sf_law(&b, &k, &xhat);
                if let Some(kz) = kz {
                    let z = b.var(c0);
                    u -= &z * kz;
                    next[c0] = comb(&[(1.0, &z), (ts, &b.r()), (-ts, &xhat[0])]);
                }
                u
            }
            LoopController::Pid { gains } => {
                self.pid_discrete(&b, &gains, c0, 1.0, &b.r(), &y[0], &b.zero(), &mut next)
            }
            LoopController::PidPlusStateFeedback { k, gains, sign } => {
                let s = if sign < 0.0 { -1.0 } else { 1.0 };
                let us = sf_law(&b, &k, &xhat);
                self.pid_discrete(&b, &gains, c0, s, &b.r(), &xhat[0], &us, &mut next)
            }
        };
        if let LoopEstimator::Observer { .. } = self.estimator {
            next[8] = u.clone();
        }
        for (i, row) in next.iter_mut().take(4).enumerate() {
            let mut f = &u * p.bd[i];
            for (j, xj) in x.iter().enumerate() {
                f += xj * p.ad[(i, j)];
            }
            *row = f;
        }
        assemble(&next, n, Some(ts))
    }

    /// The IFB PID of `qube_runtime::control::Pid::step` on error `sign (r - theta)` and
    /// measurement `sign theta`, plus `other`; returns the total command.
    #[allow(clippy::too_many_arguments)]
    fn pid_discrete(
        &self,
        b: &Builder,
        g: &PidGains,
        c0: usize,
        sign: f64,
        r: &Form,
        theta: &Form,
        other: &Form,
        next: &mut [Form],
    ) -> Form {
        let c = pid_coef(g, self.plant.ts);
        let (w, d, thp) = (b.var(c0), b.var(c0 + 1), b.var(c0 + 2));
        let th = theta * sign;
        let e = (r - theta) * sign;
        let dn = comb(&[(c.cd, &d), (c.kd_eff, &th), (-c.kd_eff, &thp)]);
        let u = comb(&[(c.kp, &e), (1.0, &w), (-1.0, &dn), (1.0, other)]);
        next[c0] = comb(&[
            (c.a, &w),
            (1.0 - c.a, &u),
            (c.a - 1.0, other),
            (1.0 - c.a, &dn),
        ]);
        next[c0 + 1] = dn;
        next[c0 + 2] = th;
        u
    }

    /// The continuous-time design (see the module docs).
    pub fn continuous(&self) -> Result<StateSpace, StateSpaceError> {
        let p = &self.plant;
        let ne = n_est(&self.estimator, false);
        let n = 4 + ne + n_ctl(&self.controller, false);
        let b = Builder { n };
        let x: [Form; 4] = std::array::from_fn(|i| b.var(i));
        let y = [x[0].clone(), x[1].clone()];
        let mut dot = vec![b.zero(); n];
        let xhat: [Form; 4] = match self.estimator {
            LoopEstimator::Exact => x.clone(),
            LoopEstimator::FilteredDerivative { cutoff_hz } => {
                // q' = wc (y - q), rate = wc (y - q) = s wc / (s + wc) y.
                let wc = 2.0 * std::f64::consts::PI * cutoff_hz;
                let q = [b.var(4), b.var(5)];
                let v: [Form; 2] = std::array::from_fn(|i| (&y[i] - &q[i]) * wc);
                dot[4] = v[0].clone();
                dot[5] = v[1].clone();
                [y[0].clone(), y[1].clone(), v[0].clone(), v[1].clone()]
            }
            LoopEstimator::Observer { .. } => std::array::from_fn(|i| b.var(4 + i)),
        };
        let c0 = 4 + ne;
        let u = match self.controller {
            LoopController::StateFeedback { k, kz } => {
                let mut u = sf_law(&b, &k, &xhat);
                if let Some(kz) = kz {
                    u -= b.var(c0) * kz;
                    dot[c0] = &b.r() - &xhat[0];
                }
                u
            }
            LoopController::Pid { gains } => {
                pid_continuous(&b, &gains, c0, 1.0, &y[0], &b.zero(), &mut dot)
            }
            LoopController::PidPlusStateFeedback { k, gains, sign } => {
                let s = if sign < 0.0 { -1.0 } else { 1.0 };
                let us = sf_law(&b, &k, &xhat);
                pid_continuous(&b, &gains, c0, s, &xhat[0], &us, &mut dot)
            }
        };
        if let LoopEstimator::Observer { l_continuous, .. } = self.estimator {
            // xhat' = A xhat + B u + L (y - C xhat).
            for i in 0..4 {
                let mut f = &u * p.b[i];
                for (j, xj) in xhat.iter().enumerate() {
                    f += xj * p.a[(i, j)];
                }
                for o in 0..2 {
                    f += (&y[o] - &xhat[o]) * l_continuous[(i, o)];
                }
                dot[4 + i] = f;
            }
        }
        for (i, row) in dot.iter_mut().take(4).enumerate() {
            let mut f = &u * p.b[i];
            for (j, xj) in x.iter().enumerate() {
                f += xj * p.a[(i, j)];
            }
            *row = f;
        }
        assemble(&dot, n, None)
    }

    /// `theta / theta_ref` at `w` [rad/s] of a model built by [`Self::discrete`] or
    /// [`Self::continuous`] (the reference rate is `j w` times the reference).
    pub fn theta_over_ref(ss: &StateSpace, w: f64) -> Option<Complex<f64>> {
        let g = ss.response(w)?;
        Some(g[(0, 0)] + Complex::new(0.0, w) * g[(0, 1)])
    }
}

/// Continuous report PID `Kp (1 + 1/(s Ti)) e - Kp Td s / (1 + s Td/N) theta` on
/// `sign (r - theta)` and `sign theta`, plus `other`.
fn pid_continuous(
    b: &Builder,
    g: &PidGains,
    c0: usize,
    sign: f64,
    theta: &Form,
    other: &Form,
    dot: &mut [Form],
) -> Form {
    let c = pid_coef(g, 1.0);
    let (iota, f) = (b.var(c0), b.var(c0 + 1));
    let th = theta * sign;
    let e = (b.r() - theta) * sign;
    // f' = (th - f) / Tf, derivative term Kp Td f'.
    let fdot = (&th - &f) / c.tf;
    let u = comb(&[
        (c.kp, &e),
        (c.kp / c.ti, &iota),
        (-c.kp * c.td, &fdot),
        (1.0, other),
    ]);
    dot[c0] = e;
    dot[c0 + 1] = fdot;
    u
}

/// Rows of `next` (or `dot`) as `[A | B]`, output `theta = x_0`.
fn assemble(rows: &[Form], n: usize, ts: Option<f64>) -> Result<StateSpace, StateSpaceError> {
    let a = DMatrix::from_fn(n, n, |i, j| rows[i][j]);
    let bm = DMatrix::from_fn(n, 2, |i, j| rows[i][n + j]);
    let mut c = DMatrix::zeros(1, n);
    c[(0, 0)] = 1.0;
    StateSpace::new(a, bm, c, DMatrix::zeros(1, 2), ts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::{Estimator, FilteredDerivative, LinearObserver};
    use crate::kalman::{
        kalman_continuous, kalman_discrete, luenberger, luenberger_discrete, mat4,
        report_luenberger_poles, REPORT_Q_KF, REPORT_R,
    };
    use crate::lqr::{
        lqr, lqr_integral, place_integral, report_place_poles, REPORT_LQR_INTEGRAL_Q, REPORT_LQR_Q,
        REPORT_LQR_R,
    };
    use nalgebra::{Vector2, Vector4};
    use qube_plant::Params;

    fn up() -> LinearPlant {
        LinearPlant::upright(&Params::default()).unwrap()
    }

    fn k5(g: &crate::lqr::Gain<5>) -> LoopController {
        LoopController::StateFeedback {
            k: [g.k[0], g.k[1], g.k[2], g.k[3]],
            kz: Some(g.k[4]),
        }
    }

    fn observers(p: &LinearPlant) -> [LoopEstimator; 2] {
        let lp = report_luenberger_poles();
        let q = mat4(&REPORT_Q_KF);
        [
            LoopEstimator::Observer {
                l_current: luenberger_discrete(p, &lp).unwrap().l_current,
                l_continuous: luenberger(p, &lp).unwrap().l,
            },
            LoopEstimator::Observer {
                l_current: kalman_discrete(p, &q, &REPORT_R).unwrap().l_current,
                l_continuous: kalman_continuous(p, &q, &REPORT_R).unwrap().l,
            },
        ]
    }

    #[test]
    fn continuous_state_feedback_poles_are_the_design_poles() {
        // Exact state, continuous: the assembled loop's poles are eig(A5 - B5 K5) of the
        // design, whose dominant three are the report's -1.8962 +- 3.9480i, -3.4778 (9.2).
        let p = up();
        let g = lqr_integral(&p, &REPORT_LQR_Q, REPORT_LQR_INTEGRAL_Q, REPORT_LQR_R).unwrap();
        let ss = ArmLoop::new(p, LoopEstimator::Exact, k5(&g))
            .continuous()
            .unwrap();
        let poles = ss.poles().unwrap();
        assert_eq!(poles.len(), 5);
        for want in &g.poles {
            let d = poles
                .iter()
                .map(|p| (p - want).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(d < 1e-6, "{want} not in {poles:?}");
        }
        for want in [
            Complex::new(-3.4778, 0.0),
            Complex::new(-1.8962, -3.9480),
            Complex::new(-1.8962, 3.9480),
        ] {
            let d = poles
                .iter()
                .map(|p| (p - want).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(d < 1e-3, "{want} not in {poles:?}");
        }
    }

    #[test]
    fn integral_loops_track_at_dc_and_observers_separate() {
        // Zero steady-state error: theta/theta_ref = 1 at w -> 0 for every estimator, in both
        // models. With a current-form observer on the exact model the estimation error is
        // not excited by the reference (separation), so Luenberger, Kalman and the exact state
        // give the same reference response; the filtered derivative does not.
        let p = up();
        let g = place_integral(&p, &report_place_poles(), -20.0).unwrap();
        let fd = LoopEstimator::FilteredDerivative { cutoff_hz: 100.0 };
        let [lu, kf] = observers(&p);
        for w in [0.5, 3.0, 12.0] {
            let h = |e: LoopEstimator, disc: bool| {
                let l = ArmLoop::new(p, e, k5(&g));
                let ss = if disc { l.discrete() } else { l.continuous() }.unwrap();
                assert!(ss.is_stable());
                ArmLoop::theta_over_ref(&ss, w).unwrap()
            };
            for disc in [true, false] {
                let ex = h(LoopEstimator::Exact, disc);
                assert!((h(lu, disc) - ex).norm() < 1e-8 * ex.norm().max(1.0));
                assert!((h(kf, disc) - ex).norm() < 1e-8 * ex.norm().max(1.0));
                assert!((h(fd, disc) - ex).norm() > 1e-6);
            }
            // The 2 ms implementation is close to the continuous design at these speeds.
            let (d, c) = (h(fd, true), h(fd, false));
            assert!(
                (d / c - 1.0).norm() < 0.05 * (1.0 + w / 5.0),
                "{w}: {d} vs {c}"
            );
        }
        for disc in [true, false] {
            let l = ArmLoop::new(p, fd, k5(&g));
            let ss = if disc { l.discrete() } else { l.continuous() }.unwrap();
            let h0 = ArmLoop::theta_over_ref(&ss, 1e-7).unwrap();
            assert!((h0 - 1.0).norm() < 1e-5, "{h0}");
        }
    }

    /// Run the loop sample by sample with the real estimator objects and an independent
    /// controller implementation, fit the steady-state sine and compare.
    fn simulate(
        p: &LinearPlant,
        est: &mut dyn Estimator,
        k: [f64; 4],
        kz: f64,
        w: f64,
    ) -> Complex<f64> {
        let ts = p.ts;
        let mut x = Vector4::zeros();
        let mut z = 0.0;
        let mut u_prev = 0.0;
        est.reset(&p.x_eq);
        let n = (40.0 / ts) as usize;
        let (mut s, mut c) = (0.0, 0.0);
        let mut count = 0.0;
        for i in 0..n {
            let t = i as f64 * ts;
            let (r, rd) = ((w * t).sin(), w * (w * t).cos());
            let y = Vector2::new(x[0], x[1] + p.x_eq[1]);
            let xh = *est.update(&y, u_prev) - p.x_eq;
            let u =
                -(k[0] * (xh[0] - r) + k[1] * xh[1] + k[2] * (xh[2] - rd) + k[3] * xh[3]) - kz * z;
            z += ts * (r - xh[0]);
            if t >= 20.0 {
                s += x[0] * (w * t).sin();
                c += x[0] * (w * t).cos();
                count += 1.0;
            }
            x = p.ad * x + p.bd * u;
            u_prev = u;
        }
        // Projection on sin/cos over (nearly) whole periods: theta ~ Im(H e^{j w t}).
        Complex::new(2.0 * s / count, 2.0 * c / count)
    }

    #[test]
    fn discrete_model_matches_the_runtime_difference_equations() {
        let p = up();
        let g = lqr_integral(&p, &REPORT_LQR_Q, REPORT_LQR_INTEGRAL_Q, REPORT_LQR_R).unwrap();
        let k = [g.k[0], g.k[1], g.k[2], g.k[3]];
        let lp = report_luenberger_poles();
        let cases: Vec<(Box<dyn Estimator>, LoopEstimator)> = vec![
            (
                Box::new(FilteredDerivative::new(100.0, p.ts)),
                LoopEstimator::FilteredDerivative { cutoff_hz: 100.0 },
            ),
            (
                Box::new(LinearObserver::new(
                    &p,
                    &luenberger_discrete(&p, &lp).unwrap(),
                )),
                observers(&p)[0],
            ),
            (
                Box::new(LinearObserver::new(
                    &p,
                    &kalman_discrete(&p, &mat4(&REPORT_Q_KF), &REPORT_R).unwrap(),
                )),
                observers(&p)[1],
            ),
        ];
        for (mut est, le) in cases {
            let ss = ArmLoop::new(p, le, k5(&g)).discrete().unwrap();
            // w = 2 pi / 4 s: 20 s of analysis are exactly five periods.
            let w = std::f64::consts::PI / 2.0;
            let want = ArmLoop::theta_over_ref(&ss, w).unwrap();
            let got = simulate(&p, est.as_mut(), k, g.k[4], w);
            assert!(
                (got - want).norm() < 1e-4 * want.norm(),
                "{le:?}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn discrete_pid_matches_the_continuous_report_loop_at_low_frequency() {
        // Section 7: the hanging plant with the report's PID. Continuous model = the classic
        // L / (1 + L) of `PidGains::loop_at`; the discrete one within the ZOH's half-sample
        // delay of it.
        let prm = Params::default();
        let p = LinearPlant::down(&prm).unwrap();
        let gains = PidGains::REPORT;
        let l = ArmLoop::new(p, LoopEstimator::Exact, LoopController::Pid { gains });
        let (sd, sc) = (l.discrete().unwrap(), l.continuous().unwrap());
        let tf = crate::pid::theta_over_v_down(&prm).unwrap();
        for w in [0.5, 2.0, 6.0] {
            let lw = gains.loop_at(&tf, Complex::new(0.0, w));
            let want = lw / (1.0 + lw);
            let c = ArmLoop::theta_over_ref(&sc, w).unwrap();
            assert!((c - want).norm() < 1e-9 * want.norm(), "{w}: {c} vs {want}");
            let d = ArmLoop::theta_over_ref(&sd, w).unwrap();
            assert!((d / c - 1.0).norm() < 0.02, "{w}: {d} vs {c}");
        }
        // Plain LQR (no integrator) on the upright plant is stable in both models.
        let p = up();
        let g = lqr(&p, &REPORT_LQR_Q, REPORT_LQR_R).unwrap();
        let k = [g.k[0], g.k[1], g.k[2], g.k[3]];
        let l = ArmLoop::new(
            p,
            LoopEstimator::FilteredDerivative { cutoff_hz: 100.0 },
            LoopController::StateFeedback { k, kz: None },
        );
        assert!(l.discrete().unwrap().is_stable() && l.continuous().unwrap().is_stable());
    }
}
