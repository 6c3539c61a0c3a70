//! The "generative" process-noise estimate (report 8.2.3 and 11).
//!
//! With measured states `x~(i)` (angles from the encoders, velocities from a filtered
//! derivative) and the measured input, the one-step-ahead prediction error of the model is
//! taken as the process noise: `Q = 1/N sum e e'`, `e(i) = x~(i) - Phi(x~(i-1), u(i-1))`, with
//! `Phi` the nonlinear model's RK step (section 11) or the ZOH discretisation of its
//! linearisation at the hanging rest (section 8.2.3).
//!
//! The estimate absorbs everything the model does not explain, including the derivative
//! filter's lag and the quantisation of the angles; that is the method's intent (a filter
//! tuned with it trusts the encoders and distrusts the modelled velocities).

use super::{IdentError, Record};
use nalgebra::{Matrix4, Vector4};
use qube_plant::integrate::{step, zoh_siso};
use qube_plant::{Method, Model, Params, State};

/// Which one-step predictor to use.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Predictor {
    /// The nonlinear model integrated over one sample (section 11).
    Nonlinear(Method),
    /// Exact ZOH of the linearisation at `x = 0` (pendulum down, section 8.2.3).
    LinearDown,
}

/// Settings of the estimate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseSettings {
    pub predictor: Predictor,
    /// Cut-off of the filtered derivative `s wc / (s + wc)` [rad/s] (the runtime's default
    /// estimator uses the same form).
    pub wc: f64,
    /// Samples discarded at the start while the derivative filter settles.
    pub skip: usize,
}

impl Default for NoiseSettings {
    fn default() -> Self {
        Self {
            predictor: Predictor::Nonlinear(Method::Rk4),
            wc: 2.0 * std::f64::consts::PI * 25.0,
            skip: 50,
        }
    }
}

/// Filtered derivative `s wc / (s + wc)` discretised by Tustin, started at rest.
pub fn filtered_derivative(y: &[f64], ts: f64, wc: f64) -> Vec<f64> {
    let a = (2.0 - wc * ts) / (2.0 + wc * ts);
    let b = 2.0 * wc / (2.0 + wc * ts);
    let mut out = Vec::with_capacity(y.len());
    let mut d = 0.0;
    for k in 0..y.len() {
        if k > 0 {
            d = a * d + b * (y[k] - y[k - 1]);
        }
        out.push(d);
    }
    out
}

/// The process-noise covariance `Q` (4 x 4, state order `[theta, alpha, theta_dot, alpha_dot]`).
pub fn generative_q(
    rec: &Record,
    p: &Params,
    s: &NoiseSettings,
) -> Result<Matrix4<f64>, IdentError> {
    rec.validate(s.skip + 10)?;
    if !(s.wc > 0.0) {
        return Err(IdentError::Settings(format!(
            "derivative cut-off must be > 0, got {}",
            s.wc
        )));
    }
    let ts = rec.ts();
    let td = filtered_derivative(&rec.theta, ts, s.wc);
    let ad = filtered_derivative(&rec.alpha, ts, s.wc);
    let x = |i: usize| State::new(rec.theta[i], rec.alpha[i], td[i], ad[i]);
    let m = Model::new(p);
    let lin = match s.predictor {
        Predictor::LinearDown => {
            let (_, a, b) = m.jacobians(&State::zeros(), 0.0);
            Some(zoh_siso(&a, &b, ts))
        }
        Predictor::Nonlinear(_) => None,
    };
    let mut q = Matrix4::zeros();
    let mut n = 0usize;
    for i in s.skip.max(1)..rec.len() {
        let xp = x(i - 1);
        let pred: Vector4<f64> = match (s.predictor, &lin) {
            (Predictor::Nonlinear(method), _) => step(&m, method, &xp, rec.v[i - 1], ts),
            (Predictor::LinearDown, Some((f, g))) => f * xp + g * rec.v[i - 1],
            (Predictor::LinearDown, None) => unreachable!("linear model built above"),
        };
        let e = x(i) - pred;
        q += e * e.transpose();
        n += 1;
    }
    Ok(q / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filtered_derivative_of_a_ramp_converges_to_its_slope() {
        let ts = 2e-3;
        let y: Vec<f64> = (0..2000).map(|k| 0.7 * k as f64 * ts).collect();
        let d = filtered_derivative(&y, ts, 100.0);
        assert!((d[1999] - 0.7).abs() < 1e-9);
    }

    #[test]
    fn exact_data_gives_only_the_derivative_error() {
        // Noise-free, unquantised data from the model itself: the angle rows of Q are tiny
        // (the predictor starts from filtered velocities, so not exactly zero).
        let p = Params::default();
        let m = Model::new(&p);
        let mut x = State::new(0.0, 0.1, 0.0, 0.0);
        let mut rec = Record::default();
        for k in 0..3000 {
            let t = k as f64 * 2e-3;
            let v = (3.0 * t).sin();
            rec.t.push(t);
            rec.v.push(v);
            rec.theta.push(x[0]);
            rec.alpha.push(x[1]);
            x = step(&m, Method::Rk4, &x, v, 2e-3);
        }
        let q = generative_q(&rec, &p, &NoiseSettings::default()).unwrap();
        assert!(q[(0, 0)] < 1e-8 && q[(1, 1)] < 1e-8, "{q}");
        assert!(q.symmetric_part() == q);
    }
}
