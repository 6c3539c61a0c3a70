//! Measured states for the "generative" process-noise estimate (report 8.2.3 and 11).
//!
//! The estimate itself, `Q = 1/N sum e e'` with `e(i) = x~(i) - Phi(x~(i-1), u(i-1))`, lives
//! in `qube_mpc::kalman` (`generative_q_linear`, `generative_q_nonlinear`), next to the
//! filters it tunes; `qube identify noise` feeds it the states built here: the encoder angles
//! and their filtered derivatives, as the report does.

use super::{IdentError, Record};
use qube_plant::State;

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

/// `[theta, alpha, theta_dot, alpha_dot]` per sample: measured angles, velocities by the
/// filtered derivative with cut-off `wc` [rad/s].
pub fn measured_states(rec: &Record, wc: f64) -> Result<Vec<State>, IdentError> {
    rec.validate(2)?;
    if !(wc > 0.0) {
        return Err(IdentError::Settings(format!(
            "derivative cut-off must be > 0, got {wc}"
        )));
    }
    let ts = rec.ts();
    let td = filtered_derivative(&rec.theta, ts, wc);
    let ad = filtered_derivative(&rec.alpha, ts, wc);
    Ok((0..rec.len())
        .map(|i| State::new(rec.theta[i], rec.alpha[i], td[i], ad[i]))
        .collect())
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
    fn filtered_derivative_of_a_sine_has_the_filter_gain() {
        // |s wc / (s + wc)| at w: w wc / sqrt(w^2 + wc^2) (Tustin warps negligibly at w Ts << 1).
        let (ts, w, wc) = (1e-3, 5.0, 50.0);
        let y: Vec<f64> = (0..20_000).map(|k| (w * k as f64 * ts).sin()).collect();
        let d = filtered_derivative(&y, ts, wc);
        let amp = d[10_000..].iter().fold(0.0f64, |a, b| a.max(b.abs()));
        let want = w * wc / (w * w + wc * wc).sqrt();
        assert!((amp - want).abs() < 2e-3 * want, "{amp} vs {want}");
    }
}
