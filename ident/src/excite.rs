//! Input signals of the identification and validation experiments.
//!
//! Each is a function of time, sampled at `Ts` and held (ZOH) by the loop. The informative
//! excitation for the SEM is a chirp over the two resonances (about 0.44 Hz for the arm and
//! 2.5 Hz for the pendulum) or the report's "sine at the pendulum resonance followed by a
//! sawtooth at lower frequency" (section 11), which excites the pendulum strongly (Jp, Bp) and
//! then the arm over its whole range (Jtot, Br).

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// An experiment's voltage input (volts as a function of time).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Excitation {
    /// `slope (t - t0)` for `t >= t0`, zero before (report 2.3.1 uses 5e-3 V/s).
    Ramp {
        /// Slope [V/s].
        slope: f64,
        /// Start \[s\].
        t0: f64,
    },
    /// `amplitude` for `t >= t0`, zero before.
    Step {
        /// Height \[V\].
        amplitude: f64,
        /// Time of the step \[s\].
        t0: f64,
    },
    /// `amplitude sin(w t)`, `w` in rad/s.
    Sine {
        /// Amplitude \[V\].
        amplitude: f64,
        /// Frequency [rad/s].
        w: f64,
    },
    /// Linear chirp from `w0` to `w1` rad/s over `[0, duration]` (then held at `w1`):
    /// `amplitude sin(w0 t + (w1 - w0) t^2 / (2 duration))`.
    Chirp {
        /// Amplitude \[V\].
        amplitude: f64,
        /// Start frequency [rad/s].
        w0: f64,
        /// End frequency [rad/s].
        w1: f64,
        /// Length of the sweep \[s\].
        duration: f64,
    },
    /// `sine_amplitude sin(sine_w t)` for `t < sine_duration`, then a symmetric sawtooth
    /// (rising ramp from `-saw_amplitude` to `+saw_amplitude` each `saw_period`).
    SineThenSawtooth {
        /// Sine amplitude \[V\].
        sine_amplitude: f64,
        /// Sine frequency [rad/s].
        sine_w: f64,
        /// How long the sine lasts \[s\].
        sine_duration: f64,
        /// Sawtooth amplitude \[V\].
        saw_amplitude: f64,
        /// Sawtooth period \[s\].
        saw_period: f64,
    },
}

impl Excitation {
    /// The voltage at time `t`.
    pub fn value(&self, t: f64) -> f64 {
        match *self {
            Excitation::Ramp { slope, t0 } => {
                if t >= t0 {
                    slope * (t - t0)
                } else {
                    0.0
                }
            }
            Excitation::Step { amplitude, t0 } => {
                if t >= t0 {
                    amplitude
                } else {
                    0.0
                }
            }
            Excitation::Sine { amplitude, w } => amplitude * (w * t).sin(),
            Excitation::Chirp {
                amplitude,
                w0,
                w1,
                duration,
            } => {
                let tc = t.min(duration);
                let phase = w0 * tc + (w1 - w0) * tc * tc / (2.0 * duration) + w1 * (t - tc);
                amplitude * phase.sin()
            }
            Excitation::SineThenSawtooth {
                sine_amplitude,
                sine_w,
                sine_duration,
                saw_amplitude,
                saw_period,
            } => {
                if t < sine_duration {
                    sine_amplitude * (sine_w * t).sin()
                } else {
                    let ph = ((t - sine_duration) / saw_period).fract();
                    saw_amplitude * (2.0 * ph - 1.0)
                }
            }
        }
    }

    /// `n` samples at `ts` starting at `t = 0`.
    pub fn sample(&self, n: usize, ts: f64) -> Vec<f64> {
        (0..n).map(|k| self.value(k as f64 * ts)).collect()
    }

    /// The report's "sine at the pendulum resonance + sawtooth" with the resonance of the
    /// given model's lightly damped pendulum mode.
    pub fn resonance_plus_sawtooth(w_res: f64) -> Self {
        Excitation::SineThenSawtooth {
            sine_amplitude: 1.0,
            sine_w: w_res,
            sine_duration: 8.0,
            saw_amplitude: 0.5,
            saw_period: 4.0,
        }
    }

    /// A chirp from just above the arm's resonance (0.44 Hz) through the pendulum's (2.5 Hz):
    /// 0.7 to 4 Hz in 20 s at 0.8 V, so the arm stays within about +-1.2 rad (sweeping through
    /// the arm resonance itself would drive it past the rig's +-120 deg).
    pub fn default_chirp() -> Self {
        Excitation::Chirp {
            amplitude: 0.8,
            w0: 2.0 * PI * 0.7,
            w1: 2.0 * PI * 4.0,
            duration: 20.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chirp_instantaneous_frequency_sweeps() {
        let c = Excitation::Chirp {
            amplitude: 1.0,
            w0: 1.0,
            w1: 11.0,
            duration: 10.0,
        };
        // Instantaneous frequency d(phase)/dt = w0 + (w1 - w0) t / T: check by zero spacing.
        let f = |t: f64| c.value(t);
        assert!(f(0.0).abs() < 1e-15);
        // Near t = 5 the frequency is 6 rad/s, half-period pi/6.
        let mut zeros = vec![];
        let n = 200_000;
        for i in 0..n {
            let (a, b) = (
                4.0 + 2.0 * i as f64 / n as f64,
                4.0 + 2.0 * (i + 1) as f64 / n as f64,
            );
            if f(a) * f(b) < 0.0 {
                zeros.push(a);
            }
        }
        let mid = zeros
            .windows(2)
            .map(|w| 0.5 * (w[0] + w[1]))
            .zip(zeros.windows(2).map(|w| w[1] - w[0]));
        for (tm, half) in mid {
            let w = 1.0 + tm;
            assert!((half - PI / w).abs() < 2e-3, "{tm} {half}");
        }
    }

    #[test]
    fn sawtooth_after_sine() {
        let e = Excitation::SineThenSawtooth {
            sine_amplitude: 1.0,
            sine_w: 15.6,
            sine_duration: 2.0,
            saw_amplitude: 2.0,
            saw_period: 4.0,
        };
        assert!((e.value(1.0) - 15.6f64.sin()).abs() < 1e-12);
        assert!((e.value(2.0) + 2.0).abs() < 1e-12);
        assert!((e.value(4.0) - 0.0).abs() < 1e-12);
        assert!((e.value(5.999) - 1.999).abs() < 1e-9);
    }
}
