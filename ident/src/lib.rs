//! `qube-ident`: identification of the plant's parameters from experiments (report section 2.3) and
//! frequency-domain validation of the identified model (sections 4, 7, 9.3).
//!
//! Everything works on arrays of samples ([`Record`]: `t, V, theta, alpha` at a uniform `Ts`),
//! so it is testable without logs; [`log`] turns an MCAP log (read by `qube_plant::log`) or a
//! CSV file into a `Record`. It depends on `qube-plant` only; its Bode figures are drawn by the
//! CLI (`src/figures/bode.rs`).
//!
//! - [`byhand`]: the report's by-hand formulas, one per experiment (2.3.1-2.3.5): static
//!   friction from a slow ramp, cable stiffness from a step equilibrium, the motor's first-order
//!   step, the pendulum's free response, the arm's second-order step.
//! - [`sem`]: the simulation-error method (2.3.6): a bounded Levenberg-Marquardt fit of the
//!   nonlinear model's simulated response to the measured one, with exact sensitivities.
//! - [`freqval`]: open-loop (4) and closed-loop (7, 9.3) frequency validation against the
//!   linear model.
//! - [`excite`]: the experiments' input signals (ramp, step, sine, chirp, sine at resonance +
//!   sawtooth) and [`synth`]: a reference "true plant" to generate data from them.
//! - [`noise`]: the generative process-noise estimate (8.2.3, 11).
//! - [`plan`]: the next experiment placed on the unit's own resonance (sine frequency, chirp
//!   band, amplitudes within limits) from the parameters a first log gave.

#![warn(missing_docs)]
// `!(x > 0.0)` is deliberate throughout: it rejects NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod byhand;
pub mod excite;
pub mod freqval;
pub mod log;
pub mod noise;
pub mod plan;
pub mod sem;
pub mod synth;

use qube_plant::freqest::FreqEstError;

/// Errors of the identification functions: bad data or settings (a fit that merely does not
/// converge is a status in its result, not an error).
#[derive(Debug, thiserror::Error)]
pub enum IdentError {
    /// The record's channels have different lengths.
    #[error("record channels have different lengths (t {t}, V {v}, theta {theta}, alpha {alpha})")]
    LengthMismatch {
        /// Samples of `t`.
        t: usize,
        /// Samples of `V`.
        v: usize,
        /// Samples of `theta`.
        theta: usize,
        /// Samples of `alpha`.
        alpha: usize,
    },
    /// The record is too short (samples, samples needed).
    #[error("record too short: {0} samples, need at least {1}")]
    TooShort(usize, usize),
    /// Sample times are not finite, strictly increasing and uniform (first bad sample).
    #[error("sample times must be finite, strictly increasing and uniform (sample {0})")]
    BadTime(usize),
    /// A channel has a NaN or infinite value (channel, sample).
    #[error("non-finite value in channel `{0}` at sample {1}")]
    NonFinite(&'static str, usize),
    /// The feature an estimate needs is not in the data (no step, no crossing, ...).
    #[error("{0}")]
    NotFound(String),
    /// A setting is out of range (the message names it).
    #[error("invalid settings: {0}")]
    Settings(String),
    /// A frequency estimate failed.
    #[error(transparent)]
    Freq(#[from] FreqEstError),
    /// The parameters are invalid.
    #[error(transparent)]
    Params(#[from] qube_plant::ParamsError),
    /// The input file could not be read (missing, not a regular file, too large, not UTF-8):
    /// the reader's error, with the operating system's in its source chain.
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    /// The MCAP log could not be read or is not an MCAP log.
    #[error(transparent)]
    Log(#[from] qube_plant::log::LogError),
}

/// One experiment's samples: time \[s\], motor voltage \[V\], arm angle theta \[rad\] and pendulum
/// angle alpha \[rad\] (alpha = 0 hanging down), at a uniform sample time.
///
/// `v[k]` is the voltage applied (held) over `[t[k], t[k+1])`, and `theta[k]`, `alpha[k]` are
/// the encoder readings at `t[k]`, as the runtime logs them.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Record {
    /// Sample times \[s\], uniform.
    pub t: Vec<f64>,
    /// Voltage \[V\] held over `[t[k], t[k+1])`.
    pub v: Vec<f64>,
    /// Arm angle \[rad\].
    pub theta: Vec<f64>,
    /// Pendulum angle \[rad\] (0 hanging down).
    pub alpha: Vec<f64>,
}

impl Record {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// No samples.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// The sample time (mean spacing).
    pub fn ts(&self) -> f64 {
        let n = self.t.len();
        if n < 2 {
            return f64::NAN;
        }
        (self.t[n - 1] - self.t[0]) / (n - 1) as f64
    }

    /// Check lengths, finiteness and a uniform time base (within 1 % jitter, which logs from a
    /// real-time loop respect; the identification assumes the input held over `Ts`).
    pub fn validate(&self, min_len: usize) -> Result<(), IdentError> {
        let (t, v, th, al) = (
            self.t.len(),
            self.v.len(),
            self.theta.len(),
            self.alpha.len(),
        );
        if v != t || th != t || al != t {
            return Err(IdentError::LengthMismatch {
                t,
                v,
                theta: th,
                alpha: al,
            });
        }
        if t < min_len.max(2) {
            return Err(IdentError::TooShort(t, min_len.max(2)));
        }
        for (name, ch) in [
            ("t", &self.t),
            ("V", &self.v),
            ("theta", &self.theta),
            ("alpha", &self.alpha),
        ] {
            if let Some(i) = ch.iter().position(|x| !x.is_finite()) {
                return Err(IdentError::NonFinite(name, i));
            }
        }
        let ts = self.ts();
        if !(ts > 0.0) {
            return Err(IdentError::BadTime(1));
        }
        for i in 1..t {
            let d = self.t[i] - self.t[i - 1];
            if (d - ts).abs() > 0.01 * ts {
                return Err(IdentError::BadTime(i));
            }
        }
        Ok(())
    }

    /// The samples with `t0 <= t <= t1`, time kept as is.
    pub fn window(&self, t0: f64, t1: f64) -> Record {
        let i0 = self.t.partition_point(|&t| t < t0);
        let i1 = self.t.partition_point(|&t| t <= t1);
        Record {
            t: self.t[i0..i1].to_vec(),
            v: self.v[i0..i1].to_vec(),
            theta: self.theta[i0..i1].to_vec(),
            alpha: self.alpha[i0..i1].to_vec(),
        }
    }
}

/// Mean of a slice (NaN when empty).
pub(crate) fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Least-squares line `y = a + b x`; returns `(a, b)`.
pub(crate) fn line_fit(x: &[f64], y: &[f64]) -> (f64, f64) {
    let mx = mean(x);
    let my = mean(y);
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (&xi, &yi) in x.iter().zip(y) {
        sxy += (xi - mx) * (yi - my);
        sxx += (xi - mx) * (xi - mx);
    }
    let b = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    (my - b * mx, b)
}

/// Normalised RMS error `||y - y_sim|| / ||y - mean(y)||` (0 = perfect; MATLAB's "fit" is
/// `100 (1 - nrmse)` percent).
pub fn nrmse(y: &[f64], y_sim: &[f64]) -> f64 {
    let m = mean(y);
    let (mut e, mut d) = (0.0, 0.0);
    for (&a, &b) in y.iter().zip(y_sim) {
        e += (a - b) * (a - b);
        d += (a - m) * (a - m);
    }
    if d > 0.0 {
        (e / d).sqrt()
    } else if e == 0.0 {
        0.0
    } else {
        f64::INFINITY
    }
}
