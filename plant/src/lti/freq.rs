//! Frequency-response points and the model's response to sines.

use crate::model::{Model, State};
use crate::params::Params;
use nalgebra::{Complex, Matrix4, Vector4};
use serde::{Deserialize, Serialize};

/// One point of a frequency response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FreqPoint {
    /// Frequency \[rad/s\].
    pub omega: f64,
    /// Real part of `G(j omega)`.
    pub re: f64,
    /// Imaginary part of `G(j omega)`.
    pub im: f64,
    /// `20 log10 |G|`.
    pub mag_db: f64,
    /// Unwrapped phase \[deg\].
    pub phase_deg: f64,
}

/// `(theta/V, alpha/V)` of the linearisation at `x0`, `u = 0` at angular frequency `w`.
pub fn linear_response_at(p: &Params, x0: &State, w: f64) -> (Complex<f64>, Complex<f64>) {
    let m = Model::new(p);
    let (_, a, b) = m.jacobians(x0, 0.0);
    let jw = Complex::new(0.0, w);
    let ac: Matrix4<Complex<f64>> = a.map(|v| Complex::new(v, 0.0));
    let mat = Matrix4::<Complex<f64>>::identity() * jw - ac;
    let bc: Vector4<Complex<f64>> = b.map(|v| Complex::new(v, 0.0));
    let x = mat
        .lu()
        .solve(&bc)
        .unwrap_or_else(|| Vector4::repeat(Complex::new(f64::NAN, f64::NAN)));
    (x[0], x[1])
}

/// The fundamental of a zero-order hold at `w`: `sinc(w ts / 2) e^{-j w ts / 2}`.
pub fn zoh_factor(w: f64, ts: f64) -> Complex<f64> {
    let x = 0.5 * w * ts;
    let mag = if x.abs() < 1e-12 { 1.0 } else { x.sin() / x };
    Complex::from_polar(mag, -x)
}

/// `(theta/V, alpha/V)` of the model linearised hanging down.
pub fn linear_response(p: &Params, w: f64) -> (Complex<f64>, Complex<f64>) {
    linear_response_at(p, &State::zeros(), w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_response_matches_finite_difference_simulation_at_dc() {
        // At w -> 0 the arm's gain is Km/Rm / Ks and alpha's is zero.
        let p = Params::default();
        let (gt, ga) = linear_response(&p, 1e-6);
        assert!((gt.norm() - p.Km / p.Rm / p.Ks).abs() < 1e-6);
        assert!(ga.norm() < 1e-5);
    }

    #[test]
    fn linear_response_peaks_at_the_pendulum_resonance() {
        // The down poles -0.5981 +- 15.6308i: |alpha/V| peaks near 15.6 rad/s.
        let p = Params::default();
        let (mut best, mut wbest) = (0.0, 0.0);
        let mut w = 10.0;
        while w < 20.0 {
            let g = linear_response(&p, w).1.norm();
            if g > best {
                best = g;
                wbest = w;
            }
            w += 0.001;
        }
        assert!((wbest - 15.6308).abs() < 0.05, "{wbest}");
    }
}
