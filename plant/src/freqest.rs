//! Steady-state gain and phase of a sine response from sampled data (report section 4 and 7).
//!
//! The report measures, by eye, the amplitude ratio and the time shift between an input sine
//! and the output after the transient has died out. Two estimators do the same from samples:
//!
//! - [`FreqMethod::LeastSquares`]: fit `y = a sin(wt) + b cos(wt) + c (+ d t)` to the input and
//!   to the output over the steady-state window, by linear least squares at the known (or
//!   FFT-estimated) frequency. It uses every sample, tolerates a non-integer number of periods,
//!   and with the optional linear term absorbs the slow drift that theta shows on the rig
//!   (cable and static friction, report 2.3.6).
//! - [`FreqMethod::FftPeak`]: find the spectral peak of the input (radix-2 FFT of the
//!   Hann-windowed, zero-padded window, parabolic interpolation, then a golden-section
//!   refinement of the DTFT magnitude), cut the window to a whole number of periods of that
//!   frequency and take the DFT of input and output at it. Leakage vanishes on whole periods,
//!   so this is exact for a pure tone, and it needs no model of the signal besides periodicity.
//!
//! Both estimate the ratio `Y/U` of the complex amplitudes, so the input amplitude and phase
//! need not be known. Phases are radians in `(-pi, pi]`; compare with a model by wrapping the
//! difference ([`crate::angle::wrap_pi`]).

use crate::angle::wrap_pi;
use nalgebra::{Complex, Matrix4, Vector4};
use std::f64::consts::PI;

/// Errors from the estimators (bad input data, never a numerical status).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FreqEstError {
    /// `t` and the signal have different lengths (`t`, signal).
    #[error("t and signal lengths differ ({0} vs {1})")]
    LengthMismatch(usize, usize),
    /// The steady-state window holds too few samples (found, needed).
    #[error("too few samples in the steady-state window ({0}; need at least {1})")]
    TooShort(usize, usize),
    /// Sample times are not strictly increasing and finite.
    #[error("sample times must be strictly increasing and finite")]
    BadTime,
    /// The frequency (rad/s) is not finite and positive.
    #[error("frequency must be finite and > 0, got {0}")]
    BadFrequency(f64),
    /// The window is shorter than one period of `w` [rad/s] (`periods` is how many it holds).
    #[error("the window holds less than one period ({periods:.2}) at {w} rad/s")]
    LessThanOnePeriod {
        /// The frequency [rad/s].
        w: f64,
        /// How many periods of it the window holds.
        periods: f64,
    },
    /// The input has no amplitude at this frequency [rad/s]: the ratio `Y/U` is undefined.
    #[error("the input has no amplitude at {0} rad/s")]
    NoInput(f64),
    /// The signal contains a NaN or an infinite sample.
    #[error("signal contains non-finite values")]
    NonFinite,
}

/// Which estimator to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FreqMethod {
    /// Linear least squares at the known (or FFT-estimated) frequency: uses every sample,
    /// tolerates a non-integer number of periods and (detrended) a slow drift. The default.
    #[default]
    LeastSquares,
    /// Spectral peak of the input, window cut to whole periods, DFT at that frequency: exact for
    /// a pure periodic tone without a model of the signal.
    FftPeak,
}

/// One fitted sinusoid `offset + amplitude sin(w t + phase)` (+ `slope t` when detrended).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SineFit {
    /// Angular frequency [rad/s].
    pub w: f64,
    /// Amplitude of the sine term [unit of the signal] (non-negative).
    pub amplitude: f64,
    /// Phase \[rad\] in `(-pi, pi]` of the sine term at `t = 0`.
    pub phase: f64,
    /// Constant offset [unit of the signal].
    pub offset: f64,
    /// Linear drift [unit/s] (zero unless detrended).
    pub slope: f64,
    /// RMS of the fit residual (noise, quantisation, harmonics).
    pub residual_rms: f64,
}

/// Settings of a gain/phase estimate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FreqEstSettings {
    /// Estimator.
    pub method: FreqMethod,
    /// Known input frequency [rad/s]; `None` = estimate it from the input's spectral peak.
    pub w: Option<f64>,
    /// Samples with `t < t_settle` are the transient and are discarded \[s\].
    pub t_settle: f64,
    /// Fit a linear drift too (least squares only).
    pub detrend: bool,
}

impl Default for FreqEstSettings {
    fn default() -> Self {
        Self {
            method: FreqMethod::LeastSquares,
            w: None,
            t_settle: 0.0,
            detrend: true,
        }
    }
}

/// Gain and phase of one output relative to the input at one frequency, as measured from a
/// tone, with the amplitudes that judge the measurement. Its point on a Bode plot, in the form
/// the model's responses take, is [`ToneResponse::point`] (a [`crate::lti::FreqPoint`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ToneResponse {
    /// Angular frequency [rad/s].
    pub w: f64,
    /// `|Y| / |U|`.
    pub gain: f64,
    /// `arg Y - arg U` \[rad\] in `(-pi, pi]`.
    pub phase: f64,
    /// Output amplitude (to judge it against the quantisation floor).
    pub out_amplitude: f64,
    /// Input amplitude.
    pub in_amplitude: f64,
    /// RMS of what is not the fitted tone in the output (least squares), or of the output
    /// minus its reconstructed tone (FFT).
    pub out_residual_rms: f64,
}

impl ToneResponse {
    /// Gain `20 log10 |Y/U|` \[dB\], the Bode magnitude.
    pub fn gain_db(&self) -> f64 {
        20.0 * self.gain.log10()
    }
    /// Phase of `Y/U` \[deg\], the Bode phase (wrapped like `phase`).
    pub fn phase_deg(&self) -> f64 {
        self.phase.to_degrees()
    }
    /// The measured `Y/U` as a point of a frequency response, comparable with the model's
    /// ([`crate::lti::Ss::bode`]); the phase stays wrapped to `(-pi, pi]`.
    pub fn point(&self) -> crate::lti::FreqPoint {
        let g = Complex::from_polar(self.gain, self.phase);
        crate::lti::FreqPoint {
            omega: self.w,
            re: g.re,
            im: g.im,
            mag_db: self.gain_db(),
            phase_deg: self.phase_deg(),
        }
    }
}

fn check(t: &[f64], y: &[f64]) -> Result<(), FreqEstError> {
    if t.len() != y.len() {
        return Err(FreqEstError::LengthMismatch(t.len(), y.len()));
    }
    if t.iter().any(|v| !v.is_finite()) || t.windows(2).any(|w| w[1] <= w[0]) {
        return Err(FreqEstError::BadTime);
    }
    if y.iter().any(|v| !v.is_finite()) {
        return Err(FreqEstError::NonFinite);
    }
    Ok(())
}

/// Least-squares fit of a sinusoid of known angular frequency `w` to `(t, y)`.
pub fn fit_sine(t: &[f64], y: &[f64], w: f64, detrend: bool) -> Result<SineFit, FreqEstError> {
    check(t, y)?;
    if !(w.is_finite() && w > 0.0) {
        return Err(FreqEstError::BadFrequency(w));
    }
    let n = t.len();
    let need = if detrend { 8 } else { 6 };
    if n < need {
        return Err(FreqEstError::TooShort(n, need));
    }
    let periods = (t[n - 1] - t[0]) * w / (2.0 * PI);
    if periods < 1.0 {
        return Err(FreqEstError::LessThanOnePeriod { w, periods });
    }
    // Centre and scale time for the drift column so the normal equations stay well scaled.
    let tm = 0.5 * (t[0] + t[n - 1]);
    let ts = 0.5 * (t[n - 1] - t[0]);
    let k = if detrend { 4 } else { 3 };
    let mut ata = Matrix4::<f64>::zeros();
    let mut aty = Vector4::<f64>::zeros();
    for (&ti, &yi) in t.iter().zip(y) {
        let (s, c) = (w * ti).sin_cos();
        let row = Vector4::new(s, c, 1.0, if detrend { (ti - tm) / ts } else { 0.0 });
        ata += row * row.transpose();
        aty += row * yi;
    }
    if !detrend {
        ata[(3, 3)] = 1.0;
    }
    let sol = ata
        .cholesky()
        .map(|c| c.solve(&aty))
        .ok_or(FreqEstError::TooShort(n, need))?;
    let (a, b) = (sol[0], sol[1]);
    let slope_scaled = if detrend { sol[3] } else { 0.0 };
    let mut ss = 0.0;
    for (&ti, &yi) in t.iter().zip(y) {
        let (s, c) = (w * ti).sin_cos();
        let e = yi - (a * s + b * c + sol[2] + slope_scaled * (ti - tm) / ts);
        ss += e * e;
    }
    let dof = (n - k).max(1) as f64;
    Ok(SineFit {
        w,
        amplitude: a.hypot(b),
        phase: b.atan2(a),
        offset: sol[2] - slope_scaled * tm / ts,
        slope: slope_scaled / ts,
        residual_rms: (ss / dof).sqrt(),
    })
}

/// In-place iterative radix-2 FFT (`buf.len()` must be a power of two).
pub fn fft_in_place(buf: &mut [Complex<f64>]) {
    let n = buf.len();
    assert!(n.is_power_of_two(), "fft length must be a power of two");
    let mut j = 0usize;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            buf.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let ang = -2.0 * PI / len as f64;
        let wl = Complex::new(ang.cos(), ang.sin());
        for start in (0..n).step_by(len) {
            let mut wk = Complex::new(1.0, 0.0);
            for k in 0..len / 2 {
                let a = buf[start + k];
                let b = buf[start + k + len / 2] * wk;
                buf[start + k] = a + b;
                buf[start + k + len / 2] = a - b;
                wk *= wl;
            }
        }
        len <<= 1;
    }
}

/// Sum `y_i e^{-j w t_i}` (a DTFT sample at arbitrary `w`), optionally Hann-weighted.
fn dtft(t: &[f64], y: &[f64], mean: f64, w: f64, hann: bool) -> Complex<f64> {
    let n = t.len();
    let mut acc = Complex::new(0.0, 0.0);
    for (i, (&ti, &yi)) in t.iter().zip(y).enumerate() {
        let win = if hann {
            0.5 - 0.5 * (2.0 * PI * i as f64 / (n - 1) as f64).cos()
        } else {
            1.0
        };
        let (s, c) = (w * ti).sin_cos();
        acc += Complex::new(c, -s) * ((yi - mean) * win);
    }
    acc
}

/// The angular frequency [rad/s] of the largest spectral peak of `y` sampled uniformly at `ts`
/// (DC excluded): FFT of the Hann-windowed signal zero-padded to >= 4 N, parabolic
/// interpolation of the log magnitude, then golden-section maximisation of the DTFT magnitude
/// within one padded bin.
pub fn peak_frequency(y: &[f64], ts: f64) -> Result<f64, FreqEstError> {
    let n = y.len();
    if n < 16 {
        return Err(FreqEstError::TooShort(n, 16));
    }
    if y.iter().any(|v| !v.is_finite()) {
        return Err(FreqEstError::NonFinite);
    }
    let mean = y.iter().sum::<f64>() / n as f64;
    let nfft = (4 * n).next_power_of_two();
    let mut buf = vec![Complex::new(0.0, 0.0); nfft];
    for (i, &v) in y.iter().enumerate() {
        let win = 0.5 - 0.5 * (2.0 * PI * i as f64 / (n - 1) as f64).cos();
        buf[i] = Complex::new((v - mean) * win, 0.0);
    }
    fft_in_place(&mut buf);
    let mag: Vec<f64> = buf[..nfft / 2].iter().map(|c| c.norm()).collect();
    // Skip the bins the Hann window smears DC into.
    let k0 = (2 * nfft / n).max(1);
    let (kmax, _) = mag
        .iter()
        .enumerate()
        .skip(k0)
        .take(nfft / 2 - k0 - 1)
        .fold(
            (k0, 0.0),
            |acc, (k, &m)| if m > acc.1 { (k, m) } else { acc },
        );
    let dw = 2.0 * PI / (nfft as f64 * ts);
    let (l, c, r) = (
        mag[kmax - 1].max(1e-300).ln(),
        mag[kmax].max(1e-300).ln(),
        mag[kmax + 1].max(1e-300).ln(),
    );
    let den = l - 2.0 * c + r;
    let delta = if den.abs() > 0.0 {
        (0.5 * (l - r) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    let w0 = (kmax as f64 + delta) * dw;
    let t: Vec<f64> = (0..n).map(|i| i as f64 * ts).collect();
    let f = |w: f64| -dtft(&t, y, mean, w, true).norm();
    let (mut a, mut b) = (w0 - dw, w0 + dw);
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut x1, mut x2) = (b - g * (b - a), a + g * (b - a));
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..40 {
        if f1 < f2 {
            b = x2;
            x2 = x1;
            f2 = f1;
            x1 = b - g * (b - a);
            f1 = f(x1);
        } else {
            a = x1;
            x1 = x2;
            f1 = f2;
            x2 = a + g * (b - a);
            f2 = f(x2);
        }
    }
    Ok(0.5 * (a + b))
}

/// Gain and phase of `y` relative to `u` (both sampled at `t`) at the input frequency.
pub fn frequency_response(
    t: &[f64],
    u: &[f64],
    y: &[f64],
    s: &FreqEstSettings,
) -> Result<ToneResponse, FreqEstError> {
    check(t, u)?;
    check(t, y)?;
    let i0 = t.partition_point(|&ti| ti < s.t_settle);
    let (t, u, y) = (&t[i0..], &u[i0..], &y[i0..]);
    let n = t.len();
    if n < 16 {
        return Err(FreqEstError::TooShort(n, 16));
    }
    let ts = (t[n - 1] - t[0]) / (n - 1) as f64;
    let w = match s.w {
        Some(w) => {
            if !(w.is_finite() && w > 0.0) {
                return Err(FreqEstError::BadFrequency(w));
            }
            w
        }
        None => peak_frequency(u, ts)?,
    };
    match s.method {
        FreqMethod::LeastSquares => {
            let fu = fit_sine(t, u, w, s.detrend)?;
            let fy = fit_sine(t, y, w, s.detrend)?;
            if fu.amplitude <= 0.0 {
                return Err(FreqEstError::NoInput(w));
            }
            Ok(ToneResponse {
                w,
                gain: fy.amplitude / fu.amplitude,
                phase: wrap_pi(fy.phase - fu.phase),
                out_amplitude: fy.amplitude,
                in_amplitude: fu.amplitude,
                out_residual_rms: fy.residual_rms,
            })
        }
        FreqMethod::FftPeak => {
            let period = 2.0 * PI / w;
            let periods = ((t[n - 1] - t[0]) / period).floor();
            if periods < 1.0 {
                return Err(FreqEstError::LessThanOnePeriod {
                    w,
                    periods: (t[n - 1] - t[0]) / period,
                });
            }
            // Last sample of the whole-period window: the window covers [t0, t0 + M T).
            let m = ((periods * period) / ts).round() as usize;
            let m = m.clamp(2, n);
            let (t, u, y) = (&t[..m], &u[..m], &y[..m]);
            let mu = u.iter().sum::<f64>() / m as f64;
            let my = y.iter().sum::<f64>() / m as f64;
            let cu = dtft(t, u, mu, w, false) * (2.0 / m as f64);
            let cy = dtft(t, y, my, w, false) * (2.0 / m as f64);
            if cu.norm() <= 0.0 {
                return Err(FreqEstError::NoInput(w));
            }
            let ratio = cy / cu;
            // Residual of the output around its reconstructed tone.
            let mut ss = 0.0;
            for (&ti, &yi) in t.iter().zip(y) {
                let z = cy * Complex::new((w * ti).cos(), (w * ti).sin());
                let e = yi - my - z.re;
                ss += e * e;
            }
            Ok(ToneResponse {
                w,
                gain: ratio.norm(),
                phase: wrap_pi(ratio.arg()),
                out_amplitude: cy.norm(),
                in_amplitude: cu.norm(),
                out_residual_rms: (ss / m as f64).sqrt(),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    const RES: f64 = 2.0 * PI / 2048.0;

    fn quant(v: f64) -> f64 {
        (v / RES).round() * RES
    }

    /// `u = 1 V sin(w t)`, `y = g sin(w t + phi) + offset + drift + noise`, quantised.
    fn signals(w: f64, g: f64, phi: f64, seed: u64, noise: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let nd = Normal::new(0.0, noise.max(1e-300)).unwrap();
        let ts = 2e-3;
        let n = 6000;
        let t: Vec<f64> = (0..n).map(|i| i as f64 * ts).collect();
        let u: Vec<f64> = t.iter().map(|&t| (w * t + 0.3).sin()).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| quant(g * (w * t + 0.3 + phi).sin() + 0.05 + 0.002 * t + nd.sample(&mut rng)))
            .collect();
        (t, u, y)
    }

    #[test]
    fn fft_matches_direct_dft() {
        let x: Vec<Complex<f64>> = (0..16)
            .map(|i| Complex::new((i as f64 * 0.7).sin(), (i * i) as f64 * 0.01))
            .collect();
        let mut b = x.clone();
        fft_in_place(&mut b);
        for (k, bk) in b.iter().enumerate() {
            let mut d = Complex::new(0.0, 0.0);
            for (i, xi) in x.iter().enumerate() {
                let a = -2.0 * PI * (k * i) as f64 / 16.0;
                d += xi * Complex::new(a.cos(), a.sin());
            }
            assert!((d - bk).norm() < 1e-12);
        }
    }

    #[test]
    fn peak_frequency_is_accurate() {
        let (_, u, _) = signals(9.37, 1.0, 0.0, 1, 0.0);
        let w = peak_frequency(&u, 2e-3).unwrap();
        assert!((w - 9.37).abs() < 1e-4, "{w}");
    }

    #[test]
    fn both_methods_recover_gain_and_phase_under_noise_and_quantisation() {
        for (w, g, phi) in [(3.0, 0.8, -0.6), (15.6, 0.05, -2.9), (40.0, 0.01, 2.0)] {
            let (t, u, y) = signals(w, g, phi, 7, 2e-3);
            for method in [FreqMethod::LeastSquares, FreqMethod::FftPeak] {
                for known in [Some(w), None] {
                    let s = FreqEstSettings {
                        method,
                        w: known,
                        t_settle: 1.0,
                        detrend: true,
                    };
                    let p = frequency_response(&t, &u, &y, &s).unwrap();
                    let db = (p.gain_db() - 20.0 * g.log10()).abs();
                    let deg = wrap_pi(p.phase - phi).to_degrees().abs();
                    // FFT has no drift term: the drift leaks a little; allow a bit more there.
                    let (tdb, tdeg) = match method {
                        FreqMethod::LeastSquares => (0.1, 0.5),
                        FreqMethod::FftPeak => (0.3, 2.0),
                    };
                    assert!(
                        db < tdb && deg < tdeg,
                        "{method:?} w={w} known={known:?}: {db} dB {deg} deg"
                    );
                }
            }
        }
    }

    #[test]
    fn a_measured_tone_is_the_models_point_of_the_response() {
        // y = G u for G = 2 / (s + 3) simulated exactly (steady-state sine): the measured
        // point equals the model's frequency-response point.
        let g = crate::lti::Tf::new(vec![2.0], vec![1.0, 3.0]).unwrap();
        let w = 4.0;
        let gj = g.freq(w);
        let t: Vec<f64> = (0..4000).map(|i| i as f64 * 1e-3).collect();
        let u: Vec<f64> = t.iter().map(|&t| (w * t).sin()).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| gj.norm() * (w * t + gj.arg()).sin())
            .collect();
        let s = FreqEstSettings {
            w: Some(w),
            ..FreqEstSettings::default()
        };
        let p = frequency_response(&t, &u, &y, &s).unwrap().point();
        let model = g.to_ss().unwrap().bode(&[w]).unwrap()[0];
        assert_eq!(p.omega, model.omega);
        assert!(
            (p.re - model.re).abs() < 1e-9 && (p.im - model.im).abs() < 1e-9,
            "{p:?} {model:?}"
        );
        assert!((p.mag_db - model.mag_db).abs() < 1e-8);
        assert!((p.phase_deg - model.phase_deg).abs() < 1e-7);
    }

    #[test]
    fn least_squares_reports_offset_and_drift() {
        let t: Vec<f64> = (0..2000).map(|i| i as f64 * 2e-3).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| 0.4 * (5.0 * t - 1.0).sin() + 0.2 - 0.1 * t)
            .collect();
        let f = fit_sine(&t, &y, 5.0, true).unwrap();
        assert!((f.amplitude - 0.4).abs() < 1e-12);
        assert!((f.phase + 1.0).abs() < 1e-12);
        assert!((f.offset - 0.2).abs() < 1e-10 && (f.slope + 0.1).abs() < 1e-10);
        assert!(f.residual_rms < 1e-10);
    }

    #[test]
    fn bad_input_is_an_error() {
        let t = [0.0, 1.0, 0.5];
        assert_eq!(
            fit_sine(&t, &[0.0; 3], 1.0, false),
            Err(FreqEstError::BadTime)
        );
        assert!(matches!(
            fit_sine(&[0.0, 1.0], &[0.0], 1.0, false),
            Err(FreqEstError::LengthMismatch(2, 1))
        ));
        let t: Vec<f64> = (0..100).map(|i| i as f64 * 1e-3).collect();
        assert!(matches!(
            fit_sine(&t, &t, 1.0, false),
            Err(FreqEstError::LessThanOnePeriod { .. })
        ));
    }
}
