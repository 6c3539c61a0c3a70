//! Reference, disturbance and open-loop input signals: step, pulse, square wave, sine,
//! ramp, sawtooth, linear sine sweep (chirp).
//! Each has a value and a time derivative (feed-forward for the arm-rate reference), both
//! evaluated without allocation.

use crate::settings::{self, KeyError, TableError};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// A list of sines at constant frequencies, back to back (report sections 4 and 7): segment
/// `i` covers `[t0 + i segment_s, t0 + (i + 1) segment_s)` and is
/// `offset + a_i sin(2 pi f_i (t - t_i))`, `t_i` its start, `a_i` the segment's entry of
/// `amplitudes` or else `amplitude`. The open-loop input of a frequency experiment
/// ([`crate::control::OpenLoopSpec::sines`]) or an arm reference added to the scenario's
/// `[reference]` (`[reference_sines]`), read back with `qube freq open|closed --segment
/// segment_s` when `t0 = 0`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sines {
    /// Amplitude of every segment (TOML `amplitude`, default 0; see `amplitudes`).
    #[serde(default)]
    pub amplitude: f64,
    /// One amplitude per frequency (instead of `amplitude`): a closed loop's gain varies
    /// along a sweep.
    #[serde(default)]
    pub amplitudes: Option<Vec<f64>>,
    /// The frequencies \[Hz\], one per segment (TOML `freqs_hz`).
    pub freqs_hz: Vec<f64>,
    /// Length of each segment \[s\] (TOML `segment_s`).
    pub segment_s: f64,
    /// Start of the first segment \[s\] (TOML `t0`, default 0).
    #[serde(default)]
    pub t0: f64,
    /// Constant added throughout (TOML `offset`, default 0).
    #[serde(default)]
    pub offset: f64,
}

impl Sines {
    /// Check the values (finite, positive frequencies and segment, one amplitude per frequency).
    pub fn validate(&self) -> Result<(), TableError> {
        if !(self.amplitude.is_finite() && self.offset.is_finite() && self.t0.is_finite()) {
            return Err(TableError::Keys {
                keys: &["amplitude", "offset", "t0"],
                problem: "must be finite",
            });
        }
        settings::positive("segment_s", self.segment_s)?;
        if self.freqs_hz.is_empty() {
            return Err(KeyError::new("freqs_hz", "give at least one frequency").into());
        }
        if let Some(f) = self.freqs_hz.iter().find(|f| !(**f > 0.0 && f.is_finite())) {
            return Err(KeyError::new(
                "freqs_hz",
                format!(
                    "must be > 0 and finite, got {}",
                    qube_plant::limits::short(*f)
                ),
            )
            .into());
        }
        if self.amplitudes.is_some() == (self.amplitude != 0.0) {
            return Err(TableError::OneOf("`amplitude` (nonzero)", "`amplitudes`"));
        }
        if let Some(a) = &self.amplitudes {
            if a.len() != self.freqs_hz.len() {
                return Err(KeyError::new(
                    "amplitudes",
                    format!(
                        "one per frequency, got {} for {}",
                        a.len(),
                        self.freqs_hz.len()
                    ),
                )
                .into());
            }
            if a.iter().any(|v| !v.is_finite()) {
                return Err(KeyError::new("amplitudes", "must be finite").into());
            }
        }
        Ok(())
    }

    /// End of the last segment \[s\].
    pub fn t_end(&self) -> f64 {
        self.t0 + self.segment_s * self.freqs_hz.len() as f64
    }

    /// Value and time derivative at `t`, `None` after the last segment (0 before `t0`).
    pub fn eval(&self, t: f64) -> Option<(f64, f64)> {
        if t < self.t0 {
            return Some((0.0, 0.0));
        }
        let i = ((t - self.t0) / self.segment_s).floor() as usize;
        let f = *self.freqs_hz.get(i)?;
        let a = self.amplitudes.as_ref().map_or(self.amplitude, |v| v[i]);
        let ti = self.t0 + i as f64 * self.segment_s;
        let (s, c) = (TAU * f * (t - ti)).sin_cos();
        Some((self.offset + a * s, a * TAU * f * c))
    }

    /// The value at `t`, `None` after the last segment (0 before `t0`).
    pub fn value(&self, t: f64) -> Option<f64> {
        self.eval(t).map(|(v, _)| v)
    }
}

/// A scalar signal of time. Amplitudes and offsets in the unit of the target (rad or V).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Signal {
    /// Constant `value`.
    Constant {
        /// The value.
        value: f64,
    },
    /// `offset` before `t0`, `offset + amplitude` from `t0` on.
    Step {
        /// Height of the step.
        amplitude: f64,
        /// Time of the step \[s\] (default 0).
        #[serde(default)]
        t0: f64,
        /// Value before the step (default 0).
        #[serde(default)]
        offset: f64,
    },
    /// `offset + amplitude` during `[t0, t0 + width_s)`, `offset` otherwise (a knock).
    Pulse {
        /// Height of the pulse.
        amplitude: f64,
        /// Start of the pulse \[s\].
        t0: f64,
        /// Width of the pulse \[s\].
        width_s: f64,
        /// Value outside the pulse (default 0).
        #[serde(default)]
        offset: f64,
    },
    /// `offset +- amplitude`, starting high, period `period_s`, from `t0` on (offset before).
    Square {
        /// Half the peak-to-peak swing.
        amplitude: f64,
        /// Period \[s\].
        period_s: f64,
        /// Start \[s\] (default 0).
        #[serde(default)]
        t0: f64,
        /// Centre value (default 0).
        #[serde(default)]
        offset: f64,
    },
    /// `offset + amplitude sin(2 pi f (t - t0))` from `t0` on (offset before).
    Sine {
        /// Amplitude.
        amplitude: f64,
        /// Frequency \[Hz\].
        freq_hz: f64,
        /// Start \[s\] (default 0).
        #[serde(default)]
        t0: f64,
        /// Centre value (default 0).
        #[serde(default)]
        offset: f64,
    },
    /// `offset + slope (t - t0)` from `t0` on, held at `offset + slope (t1 - t0)` after `t1`
    /// (the report's slow voltage ramp for the breakaway voltage, 2.3.1).
    Ramp {
        /// Slope [unit/s].
        slope: f64,
        /// Start of the ramp \[s\] (default 0).
        #[serde(default)]
        t0: f64,
        /// End of the ramp \[s\]; the value is held after it.
        t1: f64,
        /// Value before the ramp (default 0).
        #[serde(default)]
        offset: f64,
    },
    /// `offset + amplitude (2 frac((t - t0) / period_s) - 1)` from `t0` on (offset before):
    /// rises from `-amplitude` to `+amplitude` over each period, then drops (the slow
    /// sawtooth of the report's 2.3.6 excitation).
    Sawtooth {
        /// Amplitude.
        amplitude: f64,
        /// Period \[s\].
        period_s: f64,
        /// Start \[s\] (default 0).
        #[serde(default)]
        t0: f64,
        /// Centre value (default 0).
        #[serde(default)]
        offset: f64,
    },
    /// Linear sweep from `f0_hz` at `t0` to `f1_hz` at `t1`:
    /// `offset + amplitude sin(2 pi (f0 tau + (f1 - f0) tau^2 / (2 T)))`, `tau = t - t0`,
    /// `T = t1 - t0`; holds the final frequency after `t1`.
    Chirp {
        /// Amplitude.
        amplitude: f64,
        /// Frequency at `t0` \[Hz\].
        f0_hz: f64,
        /// Frequency at `t1` \[Hz\].
        f1_hz: f64,
        /// Start of the sweep \[s\] (default 0).
        #[serde(default)]
        t0: f64,
        /// End of the sweep \[s\].
        t1: f64,
        /// Centre value (default 0).
        #[serde(default)]
        offset: f64,
    },
}

impl Default for Signal {
    fn default() -> Self {
        Signal::Constant { value: 0.0 }
    }
}

impl Signal {
    /// Value and time derivative at `t`.
    pub fn eval(&self, t: f64) -> (f64, f64) {
        match *self {
            Signal::Constant { value } => (value, 0.0),
            Signal::Step {
                amplitude,
                t0,
                offset,
            } => (if t >= t0 { offset + amplitude } else { offset }, 0.0),
            Signal::Pulse {
                amplitude,
                t0,
                width_s,
                offset,
            } => (
                if t >= t0 && t < t0 + width_s {
                    offset + amplitude
                } else {
                    offset
                },
                0.0,
            ),
            Signal::Square {
                amplitude,
                period_s,
                t0,
                offset,
            } => {
                if t < t0 {
                    return (offset, 0.0);
                }
                let ph = ((t - t0) / period_s).fract();
                (
                    if ph < 0.5 {
                        offset + amplitude
                    } else {
                        offset - amplitude
                    },
                    0.0,
                )
            }
            Signal::Sine {
                amplitude,
                freq_hz,
                t0,
                offset,
            } => {
                if t < t0 {
                    return (offset, 0.0);
                }
                let w = TAU * freq_hz;
                let (s, c) = (w * (t - t0)).sin_cos();
                (offset + amplitude * s, amplitude * w * c)
            }
            Signal::Ramp {
                slope,
                t0,
                t1,
                offset,
            } => {
                if t < t0 {
                    (offset, 0.0)
                } else if t < t1 {
                    (offset + slope * (t - t0), slope)
                } else {
                    (offset + slope * (t1 - t0), 0.0)
                }
            }
            Signal::Sawtooth {
                amplitude,
                period_s,
                t0,
                offset,
            } => {
                if t < t0 {
                    return (offset, 0.0);
                }
                let ph = ((t - t0) / period_s).fract();
                (
                    offset + amplitude * (2.0 * ph - 1.0),
                    2.0 * amplitude / period_s,
                )
            }
            Signal::Chirp {
                amplitude,
                f0_hz,
                f1_hz,
                t0,
                t1,
                offset,
            } => {
                if t < t0 {
                    return (offset, 0.0);
                }
                let big_t = t1 - t0;
                let tau = t - t0;
                let (phase, f) = if tau <= big_t {
                    (
                        TAU * (f0_hz * tau + (f1_hz - f0_hz) * tau * tau / (2.0 * big_t)),
                        f0_hz + (f1_hz - f0_hz) * tau / big_t,
                    )
                } else {
                    let ph_end = TAU * (f0_hz * big_t + (f1_hz - f0_hz) * big_t / 2.0);
                    (ph_end + TAU * f1_hz * (tau - big_t), f1_hz)
                };
                let (s, c) = phase.sin_cos();
                (offset + amplitude * s, amplitude * TAU * f * c)
            }
        }
    }

    /// Value only.
    pub fn value(&self, t: f64) -> f64 {
        self.eval(t).0
    }

    /// Finite numbers, positive periods and frequencies, `t1 > t0`: each variant names its
    /// keys by kind, and the checks run in that order (finite, positive, non-negative, end).
    pub fn validate(&self) -> Result<(), KeyError> {
        use Signal::*;
        // Every signal's level and start are finite (the chirp's in its own order).
        let finite: Keys = match *self {
            Constant { value } => &[("value", value)],
            Ramp {
                slope, t0, offset, ..
            } => &[("slope", slope), ("t0", t0), ("offset", offset)],
            Chirp {
                amplitude,
                t0,
                offset,
                ..
            } => &[("amplitude", amplitude), ("offset", offset), ("t0", t0)],
            Step {
                amplitude,
                t0,
                offset,
            }
            | Pulse {
                amplitude,
                t0,
                offset,
                ..
            }
            | Square {
                amplitude,
                t0,
                offset,
                ..
            }
            | Sawtooth {
                amplitude,
                t0,
                offset,
                ..
            }
            | Sine {
                amplitude,
                t0,
                offset,
                ..
            } => &[("amplitude", amplitude), ("t0", t0), ("offset", offset)],
        };
        // Then its periods and frequencies, and the end of a ramp or sweep.
        let (positive, non_negative, end): (Keys, Keys, _) = match *self {
            Pulse { width_s, .. } => (&[("width_s", width_s)], &[], None),
            Square { period_s, .. } | Sawtooth { period_s, .. } => {
                (&[("period_s", period_s)], &[], None)
            }
            Sine { freq_hz, .. } => (&[("freq_hz", freq_hz)], &[], None),
            Ramp { t0, t1, .. } => (&[], &[], Some((t0, t1))),
            Chirp {
                f0_hz,
                f1_hz,
                t0,
                t1,
                ..
            } => (&[], &[("f0_hz", f0_hz), ("f1_hz", f1_hz)], Some((t0, t1))),
            Constant { .. } | Step { .. } => (&[], &[], None),
        };
        for &(k, v) in finite {
            settings::finite(k, v)?;
        }
        for &(k, v) in positive {
            settings::positive(k, v)?;
        }
        for &(k, v) in non_negative {
            settings::non_negative(k, v)?;
        }
        match end {
            Some((t0, t1)) if !(t1 > t0 && t1.is_finite()) => Err(KeyError::new(
                "t1",
                format!(
                    "must be finite and > t0, got {}",
                    qube_plant::limits::short(t1)
                ),
            )),
            _ => Ok(()),
        }
    }
}

/// Named values of a signal, checked alike.
type Keys<'a> = &'a [(&'static str, f64)];

/// Where a disturbance enters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisturbanceTarget {
    /// Added to the measured arm angle \[rad\] that the estimator and controllers see (the
    /// report's 9.5 robustness test: a 1 Hz, 0.3 rad sine from t = 10 s).
    Theta,
    /// Added to the applied motor voltage \[V\] (an input disturbance; the sum is clamped to
    /// Vsat again, as the amplifier would).
    Voltage,
}

/// An additive disturbance. (No `deny_unknown_fields` here: serde cannot combine it with
/// `flatten`; the flattened [`Signal`] rejects unknown keys itself.)
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Disturbance {
    /// What the disturbance is added to (TOML `target`: `theta` \[rad\] or `voltage` \[V\]).
    pub target: DisturbanceTarget,
    /// The signal (TOML `kind` and its keys, as in `[reference]`).
    #[serde(flatten)]
    pub signal: Signal,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sines_segments_amplitudes_and_derivative() {
        let s = Sines {
            amplitude: 0.0,
            amplitudes: Some(vec![0.2, 0.05]),
            freqs_hz: vec![0.5, 2.0],
            segment_s: 4.0,
            t0: 1.0,
            offset: 0.1,
        };
        s.validate().unwrap();
        assert_eq!(s.eval(0.5), Some((0.0, 0.0)));
        // Each segment restarts at phase 0 with its own amplitude.
        let (v, d) = s.eval(5.0 + 0.125).unwrap();
        assert!((v - (0.1 + 0.05)).abs() < 1e-12 && d.abs() < 1e-12);
        for t in [1.3, 3.7, 5.6, 8.2] {
            let h = 1e-6;
            let fd = (s.value(t + h).unwrap() - s.value(t - h).unwrap()) / (2.0 * h);
            assert!((s.eval(t).unwrap().1 - fd).abs() < 1e-6, "t {t}");
        }
        assert_eq!(s.eval(9.0), None);
        assert!((s.t_end() - 9.0).abs() < 1e-12);
        let both = Sines {
            amplitude: 0.1,
            ..s.clone()
        };
        assert!(both
            .validate()
            .unwrap_err()
            .to_string()
            .contains("amplitude"));
        let short = Sines {
            amplitudes: Some(vec![0.2]),
            ..s
        };
        assert!(short
            .validate()
            .unwrap_err()
            .to_string()
            .contains("amplitudes"));
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let sigs = [
            Signal::Sine {
                amplitude: 0.3,
                freq_hz: 1.0,
                t0: 10.0,
                offset: 0.1,
            },
            Signal::Chirp {
                amplitude: 0.5,
                f0_hz: 0.1,
                f1_hz: 2.0,
                t0: 1.0,
                t1: 31.0,
                offset: 0.0,
            },
        ];
        for s in sigs {
            for &t in &[11.0, 12.3, 20.0, 33.0] {
                let h = 1e-6;
                let fd = (s.value(t + h) - s.value(t - h)) / (2.0 * h);
                let (_, d) = s.eval(t);
                assert!(
                    (fd - d).abs() < 1e-5 * (1.0 + d.abs()),
                    "{s:?} at {t}: {fd} vs {d}"
                );
            }
        }
    }

    #[test]
    fn chirp_frequency_sweeps_linearly_and_is_continuous() {
        let s = Signal::Chirp {
            amplitude: 1.0,
            f0_hz: 0.0,
            f1_hz: 1.0,
            t0: 0.0,
            t1: 10.0,
            offset: 0.0,
        };
        // Instantaneous frequency at t = 5 is 0.5 Hz: derivative amplitude 2 pi 0.5.
        let (_, d) = s.eval(5.0);
        let (v, _) = s.eval(5.0);
        let amp = (d / (TAU * 0.5)).hypot(v);
        assert!((amp - 1.0).abs() < 1e-9);
        assert!((s.value(10.0 - 1e-9) - s.value(10.0 + 1e-9)).abs() < 1e-6);
    }

    #[test]
    fn ramp_and_sawtooth() {
        let r = Signal::Ramp {
            slope: 5e-3,
            t0: 1.0,
            t1: 41.0,
            offset: 0.0,
        };
        assert_eq!(r.value(0.5), 0.0);
        assert!((r.value(21.0) - 0.1).abs() < 1e-15);
        assert_eq!(r.eval(21.0).1, 5e-3);
        assert!((r.value(100.0) - 0.2).abs() < 1e-15);
        let s = Signal::Sawtooth {
            amplitude: 2.0,
            period_s: 10.0,
            t0: 0.0,
            offset: 0.5,
        };
        assert!((s.value(0.0) + 1.5).abs() < 1e-12);
        assert!((s.value(5.0) - 0.5).abs() < 1e-12);
        assert!((s.value(12.5) + 0.5).abs() < 1e-12);
        for &t in &[1.3, 7.7, 13.1] {
            let h = 1e-6;
            let fd = (s.value(t + h) - s.value(t - h)) / (2.0 * h);
            assert!((fd - s.eval(t).1).abs() < 1e-6);
        }
        assert!(Signal::Ramp {
            slope: 1.0,
            t0: 2.0,
            t1: 1.0,
            offset: 0.0
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("t1"));
    }

    #[test]
    fn square_and_step() {
        let s = Signal::Square {
            amplitude: 0.5,
            period_s: 4.0,
            t0: 1.0,
            offset: 0.0,
        };
        assert_eq!(s.value(0.5), 0.0);
        assert_eq!(s.value(1.5), 0.5);
        assert_eq!(s.value(3.5), -0.5);
        assert_eq!(s.value(5.5), 0.5);
        let s = Signal::Step {
            amplitude: 0.5,
            t0: 2.0,
            offset: 0.0,
        };
        assert_eq!((s.value(1.9), s.value(2.0)), (0.0, 0.5));
        assert!(Signal::Square {
            amplitude: 1.0,
            period_s: 0.0,
            t0: 0.0,
            offset: 0.0
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("period_s"));
    }
}
