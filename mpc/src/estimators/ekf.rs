//! Continuous-discrete extended Kalman filter (report section 11).
//!
//! Prediction integrates the nonlinear model with RK4 over the sample (input held) and
//! propagates the covariance with the *exact* Jacobian of that discrete map
//! (`qube_plant::integrate::steps_sens`), so linearisation error is that of the discrete map
//! itself; correction uses the two encoder angles:
//!
//! ```text
//! x_pred = Phi(x, u)            A_k = dPhi/dx, B_k = dPhi/du
//! P_pred = A_k P A_k^T + Qd     Qd = Ts/2 (A_k Q A_k^T + Q)   (trapezoidal Van Loan)
//! K = P_pred C^T (C P_pred C^T + R)^-1
//! x = x_pred + K (y - C x_pred),  P = (I - K C) P_pred (I - K C)^T + K R K^T   (Joseph form)
//! ```
//!
//! `Q` is a continuous-time spectral density, like the report's `Q~` (it uses the
//! generative estimate in the continuous filters of 8.2.3 as well, which is what reproduces
//! its poles); `R` is the per-sample variance of the angle measurements. The model is the
//! nonlinear one, valid at every angle, so the filter works hanging down, swinging and
//! upright. The linearisation of the last prediction, `(A_k, B_k)`, is exposed for the MPC.
//!
//! Start: a filter that was never [`Estimator::reset`] does not know where the pendulum is
//! (a balance run starts upright, a swing-up hanging). Like [`super::FilteredDerivative`], it
//! takes each angle from its first accepted sample with zero rate, and says so in the
//! covariance: the angle known to the sample's variance `R`, the rate to `P0`'s, no
//! correlation with anything yet. A reset, which states the whole state, primes both.

use super::Estimator;
use crate::kalman::{mat4, REPORT_Q_EKF, REPORT_R};
use nalgebra::{Matrix2, Matrix2x4, Matrix4, Matrix4x2, Vector2, Vector4};
use qube_plant::integrate::{steps_sens, Method, StepSens};
use qube_plant::{Model, Params, State};

/// EKF settings; `Default` is the report's section 11 filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfSettings {
    /// Continuous process-noise density (default: section 11, symmetrised, see
    /// [`crate::kalman::REPORT_Q_EKF`]).
    pub q: Matrix4<f64>,
    /// Measurement-noise covariance of `[theta, alpha]` (default `diag(7.84e-7, 7.84e-7)`).
    pub r: Matrix2<f64>,
    /// Initial covariance used by `reset` (default: angles known to a few encoder counts,
    /// velocities to about 1 rad/s).
    pub p0: Matrix4<f64>,
    /// RK4 substeps per sample.
    pub substeps: usize,
    /// Sample time, s.
    pub ts: f64,
}

impl Default for EkfSettings {
    fn default() -> Self {
        Self {
            q: mat4(&REPORT_Q_EKF),
            r: Matrix2::new(REPORT_R[0], 0.0, 0.0, REPORT_R[1]),
            p0: Matrix4::from_diagonal(&Vector4::new(1e-5, 1e-5, 1.0, 1.0)),
            substeps: 1,
            ts: 2e-3,
        }
    }
}

impl EkfSettings {
    /// The default settings at the sample time of `p`.
    pub fn for_params(p: &Params) -> Self {
        Self {
            ts: p.Ts,
            ..Self::default()
        }
    }

    /// Check the settings (covariances symmetric PSD, `R` and `P0` positive definite).
    pub fn validate(&self) -> Result<(), EkfSettingsError> {
        crate::kalman::check_covariance(&self.q, "EKF Q")?;
        crate::kalman::check_covariance(&self.p0, "EKF P0")?;
        if self.r.iter().any(|v| !v.is_finite())
            || (self.r - self.r.transpose()).amax() > 0.0
            || self.r.cholesky().is_none()
        {
            return Err(EkfSettingsError::MeasurementNoise);
        }
        if self.substeps == 0 || !(self.ts > 0.0 && self.ts.is_finite()) {
            return Err(EkfSettingsError::Steps);
        }
        Ok(())
    }
}

/// Settings an EKF cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EkfSettingsError {
    /// `Q` or `P0` is not a covariance (the message names which).
    #[error(transparent)]
    Covariance(#[from] crate::lqr::DesignError),
    /// `R` is not symmetric positive definite.
    #[error("EKF R must be symmetric positive definite")]
    MeasurementNoise,
    /// No substep, or a sample time that is not a positive number.
    #[error("EKF substeps must be >= 1 and ts > 0")]
    Steps,
}

/// The continuous-discrete EKF on the nonlinear model (report section 11).
///
/// From the encoder angles alone it recovers the rates: a free swing of the hanging pendulum,
/// the filter started with the rate unknown (zero), tracks `alpha_dot` within 0.05 rad/s
/// after half a second.
///
/// ```
/// use nalgebra::{Vector2, Vector4};
/// use qube_mpc::estimators::{Ekf, EkfSettings, Estimator};
/// use qube_plant::integrate::{step, Method};
/// use qube_plant::{Model, Params};
/// let p = Params::default();
/// let m = Model::new(&p);
/// let mut ekf = Ekf::new(&p, EkfSettings::for_params(&p)).unwrap();
/// let mut x = Vector4::new(0.0, 0.3, 0.0, 2.0);
/// ekf.reset(&Vector4::new(0.0, 0.3, 0.0, 0.0));
/// for _ in 0..250 {
///     x = step(&m, Method::Rk4, &x, 0.0, p.Ts);
///     ekf.predict(0.0);
///     ekf.correct(&Vector2::new(x[0], x[1]), [true, true]);
/// }
/// let err = ekf.state() - x;
/// assert!(err[3].abs() < 0.05, "alpha_dot error {}", err[3]);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf {
    model: Model,
    s: EkfSettings,
    h: f64,
    c: Matrix2x4<f64>,
    x: State,
    p: Matrix4<f64>,
    a_k: Matrix4<f64>,
    b_k: Vector4<f64>,
    innovation: Vector2<f64>,
    /// Per angle: the estimate holds a measurement of it (see the module docs, Start).
    primed: [bool; 2],
}

impl Ekf {
    /// Build from parameters and validated settings. The filter starts at rest hanging down
    /// until each angle's first sample (or a reset) primes it (module docs, Start).
    pub fn new(params: &Params, settings: EkfSettings) -> Result<Self, EkfSettingsError> {
        settings.validate()?;
        Ok(Self {
            model: Model::new(params),
            h: settings.ts / settings.substeps as f64,
            c: Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0),
            x: State::zeros(),
            p: settings.p0,
            a_k: Matrix4::identity(),
            b_k: Vector4::zeros(),
            innovation: Vector2::zeros(),
            primed: [false; 2],
            s: settings,
        })
    }

    /// The state covariance after the last update.
    pub fn covariance(&self) -> &Matrix4<f64> {
        &self.p
    }

    /// `(A_k, B_k)`: the exact Jacobians of the discrete map used in the last prediction.
    pub fn linearisation(&self) -> (&Matrix4<f64>, &Vector4<f64>) {
        (&self.a_k, &self.b_k)
    }

    /// The discrete map and its Jacobians from the *current* estimate with input `u` held for
    /// one sample (what the MPC needs for its first stage).
    pub fn linearise_ahead(&self, u: f64) -> StepSens {
        steps_sens(
            &self.model,
            Method::Rk4,
            &self.x,
            u,
            self.h,
            self.s.substeps,
        )
    }

    /// The last innovation `y - C x_pred` (0 for a channel the last correction did not use).
    pub fn innovation(&self) -> &Vector2<f64> {
        &self.innovation
    }

    /// The settings the filter was built with.
    pub fn settings(&self) -> &EkfSettings {
        &self.s
    }

    /// Start angle `j` (0 theta, 1 alpha) from its first sample `y` with zero rate: the angle
    /// known to the measurement's variance, the rate to `P0`'s, uncorrelated.
    fn prime(&mut self, j: usize, y: f64) {
        let (a, r) = (j, j + 2);
        self.x[a] = y;
        self.x[r] = 0.0;
        for i in 0..4 {
            for k in [a, r] {
                self.p[(i, k)] = 0.0;
                self.p[(k, i)] = 0.0;
            }
        }
        self.p[(a, a)] = self.s.r[(j, j)];
        self.p[(r, r)] = self.s.p0[(r, r)];
        self.primed[j] = true;
    }
}

impl Estimator for Ekf {
    fn name(&self) -> &'static str {
        "ekf"
    }

    fn reset(&mut self, x0: &State) {
        self.x = *x0;
        self.p = self.s.p0;
        self.innovation = Vector2::zeros();
        self.primed = [true; 2];
    }

    fn predict(&mut self, u_applied: f64) {
        let pr = steps_sens(
            &self.model,
            Method::Rk4,
            &self.x,
            u_applied,
            self.h,
            self.s.substeps,
        );
        self.a_k = pr.a;
        self.b_k = pr.b;
        let a = pr.a;
        let qd = (a * self.s.q * a.transpose() + self.s.q) * (0.5 * self.s.ts);
        self.p = a * self.p * a.transpose() + qd;
        self.x = pr.x;
    }

    /// Both angles: the joint update; one angle: the scalar update with its own variance
    /// (exact for the diagonal `R` of the defaults); none: the prediction stands.
    fn correct(&mut self, y: &Vector2<f64>, valid: [bool; 2]) -> &State {
        // an angle's first sample primes it instead of correcting an estimate that knows
        // nothing of it
        let mut valid = valid;
        let mut primed_now = [false; 2];
        for j in 0..2 {
            if valid[j] && !self.primed[j] && y[j].is_finite() {
                self.prime(j, y[j]);
                valid[j] = false;
                primed_now[j] = true;
            }
        }
        if primed_now != [false; 2] {
            self.innovation = Vector2::zeros();
            if valid == [false, false] {
                return &self.x;
            }
        }
        let pp = self.p;
        match valid {
            [true, true] => {
                // C P C^T is the top-left block, P C^T the first two columns.
                let pct: Matrix4x2<f64> = pp.fixed_view::<4, 2>(0, 0).into_owned();
                let s = pp.fixed_view::<2, 2>(0, 0).into_owned() + self.s.r;
                let det = s[(0, 0)] * s[(1, 1)] - s[(0, 1)] * s[(1, 0)];
                let sinv = Matrix2::new(s[(1, 1)], -s[(0, 1)], -s[(1, 0)], s[(0, 0)]) / det;
                let k = pct * sinv;
                self.innovation = y - Vector2::new(self.x[0], self.x[1]);
                self.x += k * self.innovation;
                let ikc = Matrix4::identity() - k * self.c;
                let p = ikc * pp * ikc.transpose() + k * self.s.r * k.transpose();
                self.p = (p + p.transpose()) * 0.5;
            }
            [false, false] => self.innovation = Vector2::zeros(),
            _ => {
                let j = if valid[0] { 0 } else { 1 };
                let r = self.s.r[(j, j)];
                let k: Vector4<f64> = pp.column(j) / (pp[(j, j)] + r);
                let e = y[j] - self.x[j];
                self.innovation = Vector2::zeros();
                self.innovation[j] = e;
                self.x += k * e;
                let mut ikc = Matrix4::<f64>::identity();
                for i in 0..4 {
                    ikc[(i, j)] -= k[i];
                }
                let p: Matrix4<f64> = ikc * pp * ikc.transpose() + (k * k.transpose()) * r;
                self.p = (p + p.transpose()) * 0.5;
            }
        }
        &self.x
    }

    fn state(&self) -> &State {
        &self.x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposed_linearisation_is_the_discrete_jacobian() {
        let p = Params::default();
        let mut ekf = Ekf::new(&p, EkfSettings::for_params(&p)).unwrap();
        let x0 = State::new(0.1, 2.0, -1.0, 3.0);
        ekf.reset(&x0);
        ekf.update(&Vector2::new(0.1, 2.0), 1.5);
        let (a, b) = ekf.linearisation();
        let m = Model::new(&p);
        let e = 1e-6;
        for j in 0..4 {
            let mut xp = x0;
            let mut xm = x0;
            xp[j] += e;
            xm[j] -= e;
            let fd = (qube_plant::integrate::step(&m, Method::Rk4, &xp, 1.5, p.Ts)
                - qube_plant::integrate::step(&m, Method::Rk4, &xm, 1.5, p.Ts))
                / (2.0 * e);
            assert!((a.column(j) - fd).amax() < 1e-6 * fd.amax().max(1e-3));
        }
        let fd = (qube_plant::integrate::step(&m, Method::Rk4, &x0, 1.5 + e, p.Ts)
            - qube_plant::integrate::step(&m, Method::Rk4, &x0, 1.5 - e, p.Ts))
            / (2.0 * e);
        assert!((b - fd).amax() < 1e-6 * fd.amax());
    }

    /// A filter never reset takes each angle from its first sample with zero rate (a balance
    /// run starts near upright, 3 rad from the filter's hanging start), with the angle's
    /// variance that of the sample and the rate's that of P0; a later sample corrects as
    /// usual, and an angle not yet sampled is primed by its own first sample.
    #[test]
    fn first_sample_primes_an_angle_with_zero_rate() {
        let p = Params::default();
        let s = EkfSettings::for_params(&p);
        let mut ekf = Ekf::new(&p, s).unwrap();
        ekf.predict(0.0);
        let y = Vector2::new(0.02, 3.03);
        let x = *ekf.correct(&y, [false, true]);
        assert_eq!((x[1], x[3]), (3.03, 0.0));
        let cov = *ekf.covariance();
        assert_eq!((cov[(1, 1)], cov[(3, 3)]), (s.r[(1, 1)], s.p0[(3, 3)]));
        for i in 0..4 {
            for k in [1, 3] {
                if i != k {
                    assert_eq!((cov[(i, k)], cov[(k, i)]), (0.0, 0.0), "P[{i}, {k}]");
                }
            }
        }
        // theta was not valid: still the start; its first sample primes it next tick
        assert_eq!(x[0], 0.0);
        ekf.predict(0.0);
        let x = *ekf.correct(&y, [true, true]);
        assert_eq!((x[0], x[2]), (0.02, 0.0));
        assert!(
            (x[1] - 3.03).abs() < 1e-4,
            "alpha corrected as usual: {}",
            x[1]
        );
        assert!(ekf.covariance().cholesky().is_some());
        // a reset states the whole state: its next sample corrects
        ekf.reset(&State::new(0.0, 3.0, 0.0, 0.0));
        ekf.predict(0.0);
        let x = *ekf.correct(&y, [true, true]);
        assert!(x[1] > 3.0 && x[1] < 3.03 && x[3] != 0.0, "{x}");
    }

    #[test]
    fn covariance_stays_symmetric_positive_definite() {
        let p = Params::default();
        let mut ekf = Ekf::new(&p, EkfSettings::for_params(&p)).unwrap();
        ekf.reset(&State::new(0.0, 0.5, 0.0, 0.0));
        let mut x = State::new(0.0, 0.5, 0.0, 0.0);
        let m = Model::new(&p);
        for k in 0..2000 {
            let u = 3.0 * (k as f64 * 0.02).sin();
            ekf.update(&Vector2::new(x[0], x[1]), u);
            x = qube_plant::integrate::step(&m, Method::Rk4, &x, u, p.Ts);
        }
        let cov = ekf.covariance();
        assert!((cov - cov.transpose()).amax() == 0.0);
        assert!(cov.cholesky().is_some());
    }

    #[test]
    fn invalid_settings_are_rejected() {
        let p = Params::default();
        let bad = EkfSettings {
            substeps: 0,
            ..EkfSettings::default()
        };
        assert!(Ekf::new(&p, bad).is_err());
        let mut q = mat4(&REPORT_Q_EKF);
        q[(1, 3)] = 2.44e-4;
        assert!(Ekf::new(
            &p,
            EkfSettings {
                q,
                ..EkfSettings::default()
            }
        )
        .is_err());
    }

    /// The one-angle update is the joint update with the other angle's variance made
    /// enormous; none valid leaves the RK4 prediction.
    #[test]
    fn one_channel_update_is_the_limit_of_the_joint_update() {
        let p = Params::default();
        let x0 = State::new(0.1, 2.0, -1.0, 3.0);
        let y = Vector2::new(0.1003, 1.998);
        for j in 0..2 {
            let mut one = Ekf::new(&p, EkfSettings::for_params(&p)).unwrap();
            let mut r = EkfSettings::for_params(&p).r;
            r[(1 - j, 1 - j)] = 1e12;
            let mut joint = Ekf::new(
                &p,
                EkfSettings {
                    r,
                    ..EkfSettings::for_params(&p)
                },
            )
            .unwrap();
            for e in [&mut one, &mut joint] {
                e.reset(&x0);
                e.predict(1.5);
            }
            let mut valid = [false; 2];
            valid[j] = true;
            let a = *one.correct(&y, valid);
            let b = *joint.correct(&y, [true, true]);
            assert!((a - b).amax() < 1e-9, "channel {j}: {a} vs {b}");
            assert!((one.covariance() - joint.covariance()).amax() < 1e-9);
            assert!(one.covariance().cholesky().is_some());
        }
        let mut ekf = Ekf::new(&p, EkfSettings::for_params(&p)).unwrap();
        ekf.reset(&x0);
        ekf.predict(1.5);
        let x = *ekf.correct(&y, [false, false]);
        let m = Model::new(&p);
        let want = qube_plant::integrate::step(&m, Method::Rk4, &x0, 1.5, p.Ts);
        assert!((x - want).amax() < 1e-12, "{x} vs {want}");
    }
}
