//! Frequency validation (report sections 4, 7, 9.3): measured or simulated sine responses
//! against the linear model's frequency response.
//!
//! Open loop (4): each experiment applies `V = A sin(w t)` to the plant hanging down; the
//! steady-state gain and phase of theta and alpha (by [`qube_plant::freqest`]) are compared
//! with `G(jw) = C (jw I - A)^-1 B` of the linearisation at the hanging rest. Closed loop
//! (7, 9.3): the same for `theta_ref -> theta` with a controller, against a closed-loop
//! frequency response supplied by the caller (`qube freq closed` assembles it from the design
//! with `qube_mpc::closed_loop::ArmLoop`, the loop as run at `Ts`, and evaluates it with
//! [`qube_plant::lti::StateSpace`]: this crate does not know the controllers).
//!
//! The logged voltage is the sequence of samples `V(k Ts)`, but the plant sees it held over
//! each sample: the fundamental of the held staircase is the sampled sine times
//! `sinc(w Ts / 2) e^{-j w Ts / 2}` (half a sample of delay: 0.57 deg at 10 rad/s, 1.1 deg at
//! 20). The model value a point is compared with includes that factor ([`qube_plant::lti::zoh_factor`]).
//!
//! A point is only meaningful where the output's amplitude is well above the encoder
//! quantisation (one count is 3.07 mrad): [`OpenLoopPoint::theta_valid`] and
//! [`OpenLoopPoint::alpha_valid`] say so with a floor of `floor_counts` counts.

use super::synth::{synthesize, Rig, SynthSettings, ENCODER_RES};
use super::{IdentError, Record};
use nalgebra::Complex;
use qube_plant::angle::wrap_pi;
use qube_plant::freqest::{frequency_response, FreqEstSettings, ToneResponse};
use qube_plant::lti::{linear_response, zoh_factor};
use qube_plant::Params;
use serde::Serialize;

/// One open-loop validation point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OpenLoopPoint {
    /// Frequency [rad/s].
    pub w: f64,
    /// Measured `theta / V` at `w`.
    pub theta: ToneResponse,
    /// Measured `alpha / V` at `w`.
    pub alpha: ToneResponse,
    /// Model gain \[dB\] and phase \[deg\] (phase unwrapped near the measured one).
    pub model_theta_db: f64,
    /// Model phase of `theta / V` \[deg\], unwrapped near the measured one.
    pub model_theta_deg: f64,
    /// Model gain of `alpha / V` \[dB\].
    pub model_alpha_db: f64,
    /// Model phase of `alpha / V` \[deg\].
    pub model_alpha_deg: f64,
    /// Measured minus model: dB, and degrees wrapped to (-180, 180].
    pub theta_err_db: f64,
    /// Measured minus model phase of `theta / V` \[deg\], wrapped to (-180, 180].
    pub theta_err_deg: f64,
    /// Measured minus model gain of `alpha / V` \[dB\].
    pub alpha_err_db: f64,
    /// Measured minus model phase of `alpha / V` \[deg\], wrapped.
    pub alpha_err_deg: f64,
    /// Output amplitude above the quantisation floor.
    pub theta_valid: bool,
    /// The alpha amplitude is above the quantisation floor.
    pub alpha_valid: bool,
}

/// A row of the open-loop validation table (`qube freq open`): the frequency [rad/s], then
/// for theta and alpha the measured gain \[dB\] (model), phase \[deg\] (model) and the errors
/// dB/deg, marked `*` where the output is below the quantisation floor.
impl std::fmt::Display for OpenLoopPoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:9.3} | ", self.w)?;
        channel(
            f,
            &self.theta,
            [self.model_theta_db, self.model_theta_deg],
            [self.theta_err_db, self.theta_err_deg],
            self.theta_valid,
        )?;
        f.write_str(" | ")?;
        channel(
            f,
            &self.alpha,
            [self.model_alpha_db, self.model_alpha_deg],
            [self.alpha_err_db, self.alpha_err_deg],
            self.alpha_valid,
        )
    }
}

/// One channel's cells of an [`OpenLoopPoint`] row.
fn channel(
    f: &mut std::fmt::Formatter<'_>,
    measured: &ToneResponse,
    [model_db, model_deg]: [f64; 2],
    [err_db, err_deg]: [f64; 2],
    valid: bool,
) -> std::fmt::Result {
    write!(
        f,
        "{:+7.2} ({model_db:+7.2}) {:+7.1} ({model_deg:+7.1}) {err_db:+5.2}/{err_deg:+5.1}{}",
        measured.gain_db(),
        measured.phase_deg(),
        if valid { " " } else { "*" }
    )
}

/// Compare one sine experiment with the model.
pub fn open_loop_point(
    rec: &Record,
    model: &Params,
    est: &FreqEstSettings,
    floor_counts: f64,
) -> Result<OpenLoopPoint, IdentError> {
    rec.validate(32)?;
    let th = frequency_response(&rec.t, &rec.v, &rec.theta, est)?;
    let est_w = FreqEstSettings {
        w: Some(th.w),
        ..*est
    };
    let al = frequency_response(&rec.t, &rec.v, &rec.alpha, &est_w)?;
    let (gt, ga) = linear_response(model, th.w);
    let z = zoh_factor(th.w, rec.ts());
    let (gt, ga) = (gt * z, ga * z);
    let floor = floor_counts * ENCODER_RES;
    let db = |c: Complex<f64>| 20.0 * c.norm().log10();
    let te = wrap_pi(th.phase - gt.arg());
    let ae = wrap_pi(al.phase - ga.arg());
    Ok(OpenLoopPoint {
        w: th.w,
        theta: th,
        alpha: al,
        model_theta_db: db(gt),
        model_theta_deg: gt.arg().to_degrees(),
        model_alpha_db: db(ga),
        model_alpha_deg: ga.arg().to_degrees(),
        theta_err_db: th.gain_db() - db(gt),
        theta_err_deg: te.to_degrees(),
        alpha_err_db: al.gain_db() - db(ga),
        alpha_err_deg: ae.to_degrees(),
        theta_valid: th.out_amplitude > floor,
        alpha_valid: al.out_amplitude > floor,
    })
}

/// Cut a record of consecutive sine experiments, each `segment` seconds long, into one record
/// per experiment (time kept as is).
pub fn split_segments(rec: &Record, segment: f64) -> Vec<Record> {
    if rec.is_empty() || !(segment > 0.0) {
        return vec![];
    }
    let t0 = rec.t[0];
    let t_end = rec.t[rec.len() - 1];
    let mut out = vec![];
    let mut a = t0;
    while a + 0.5 * segment <= t_end {
        let r = rec.window(a, a + segment - 0.5 * rec.ts());
        if r.len() > 32 {
            out.push(r);
        }
        a += segment;
    }
    out
}

/// Settings of a simulated open-loop sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSettings {
    /// Angular frequencies [rad/s].
    pub ws: Vec<f64>,
    /// Sine amplitude \[V\].
    pub amplitude: f64,
    /// Cap on the pendulum's predicted amplitude \[rad\]: near the lightly damped resonance
    /// (xi = 0.038) a fixed voltage swings the pendulum far enough for the `sin alpha` and
    /// coupling nonlinearities to shift the resonance (15 deg of phase error at 15.6 rad/s
    /// with 0.1 V), so each frequency uses `min(amplitude, max_alpha / |G_alpha(jw)|)`, as one
    /// lowers the amplitude near resonance on the rig. `f64::INFINITY` = no cap.
    pub max_alpha: f64,
    /// Transient to discard \[s\] and steady-state duration to analyse \[s\] (rounded up to
    /// whole periods of each frequency).
    pub settle: f64,
    /// Steady-state duration to analyse \[s\] (rounded up to whole periods).
    pub measure: f64,
    /// Simulator options (rig is forced to `Full`, `n` is computed).
    pub synth: SynthSettings,
}

/// Simulate each sine on the "true" plant `truth` and compare with the model `model`.
pub fn simulated_open_loop(
    truth: &Params,
    model: &Params,
    s: &SweepSettings,
    est: &FreqEstSettings,
    floor_counts: f64,
) -> Result<Vec<OpenLoopPoint>, IdentError> {
    s.ws.iter()
        .map(|&w| {
            let period = 2.0 * std::f64::consts::PI / w;
            let meas = (s.measure / period).ceil() * period;
            let n = ((s.settle + meas) / s.synth.ts).round() as usize + 1;
            let syn = SynthSettings {
                rig: Rig::Full,
                n,
                ..s.synth
            };
            let ga = linear_response(model, w).1.norm();
            let a = s.amplitude.min(s.max_alpha / ga);
            let out = synthesize(truth, |t| a * (w * t).sin(), &syn);
            let e = FreqEstSettings {
                w: Some(w),
                t_settle: s.settle,
                ..*est
            };
            open_loop_point(&out.record, model, &e, floor_counts)
        })
        .collect()
}

/// One closed-loop validation point (`theta_ref -> theta`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClosedLoopPoint {
    /// Frequency [rad/s].
    pub w: f64,
    /// Measured `theta / theta_ref` at `w`.
    pub measured: ToneResponse,
    /// Model gain \[dB\] and phase \[deg\], when a model was given.
    pub model_db: Option<f64>,
    /// Model phase \[deg\] (`None` without a model).
    pub model_deg: Option<f64>,
    /// Measured minus model gain \[dB\] (`None` without a model).
    pub err_db: Option<f64>,
    /// Measured minus model phase \[deg\], wrapped (`None` without a model).
    pub err_deg: Option<f64>,
    /// The arm's amplitude is above the quantisation floor of `floor_counts` counts.
    pub valid: bool,
}

/// Gain and phase of `theta` relative to `theta_ref` (both sampled at `t`), compared with an
/// optional closed-loop frequency response `model(w)` (for a loop run at `Ts`, its response at
/// `z = e^{j w Ts}`: both signals are samples, so no hold factor applies). The point is
/// `valid` when theta's amplitude exceeds `floor_counts` encoder counts.
pub fn closed_loop_point(
    t: &[f64],
    theta_ref: &[f64],
    theta: &[f64],
    est: &FreqEstSettings,
    model: Option<&dyn Fn(f64) -> Complex<f64>>,
    floor_counts: f64,
) -> Result<ClosedLoopPoint, IdentError> {
    let m = frequency_response(t, theta_ref, theta, est)?;
    let g = model.map(|f| f(m.w));
    Ok(ClosedLoopPoint {
        valid: m.out_amplitude > floor_counts * ENCODER_RES,
        w: m.w,
        measured: m,
        model_db: g.map(|g| 20.0 * g.norm().log10()),
        model_deg: g.map(|g| g.arg().to_degrees()),
        err_db: g.map(|g| m.gain_db() - 20.0 * g.norm().log10()),
        err_deg: g.map(|g| wrap_pi(m.phase - g.arg()).to_degrees()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_segments_cuts_a_sine_list_log() {
        let ts = 2e-3;
        let n = 15_000; // 30 s: three 10 s segments
        let rec = Record {
            t: (0..n).map(|k| k as f64 * ts).collect(),
            v: vec![0.0; n],
            theta: vec![0.0; n],
            alpha: vec![0.0; n],
        };
        let parts = split_segments(&rec, 10.0);
        assert_eq!(parts.len(), 3);
        for (i, p) in parts.iter().enumerate() {
            assert!((p.t[0] - 10.0 * i as f64).abs() < 1e-9);
            assert_eq!(p.len(), 5000);
        }
    }
}
