//! Open-loop voltage input `V(t)` for identification and open-loop validation experiments
//! (report 2.3.1-2.3.6 and 4): a sum of [`Signal`]s, optionally followed by a list of sines
//! of constant frequency, one per segment of `segment_s` seconds.
//!
//! The command still goes through the supervisor and the safety layer (saturation, theta
//! trip, watchdog) and is logged like any other, so an experiment's log is read by
//! `qube identify` / `qube freq` exactly like a closed-loop one. The controller ignores the
//! state; it ends (hands over to `Idle`, motor off) after the last sine segment, or never
//! when there are none.

use super::{ControlInput, Controller, Outcome};
use crate::settings::{self, KeyError, TableError};
use crate::signal::Signal;
pub use crate::signal::Sines;
use qube_plant::State;
use serde::{Deserialize, Serialize};

/// One term of the open-loop input: a [`Signal`] that contributes while `t < until_s` (always
/// when `until_s` is absent), so terms sum (`sine + constant`) or follow each other (a sine up
/// to 8 s, then a sawtooth from `t0 = 8`). (No `deny_unknown_fields`: serde cannot combine it
/// with `flatten`; the flattened signal rejects unknown keys itself.)
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputTerm {
    /// The voltage term \[V\] (TOML `kind` and its keys, as in `[reference]`).
    #[serde(flatten)]
    pub signal: Signal,
    /// Time from which the term is zero \[s\] (TOML `until_s`, default: never).
    #[serde(default)]
    pub until_s: Option<f64>,
}

impl InputTerm {
    /// The term's value at `t`.
    pub fn value(&self, t: f64) -> f64 {
        match self.until_s {
            Some(u) if t >= u => 0.0,
            _ => self.signal.value(t),
        }
    }
}

impl From<Signal> for InputTerm {
    fn from(signal: Signal) -> Self {
        Self {
            signal,
            until_s: None,
        }
    }
}

/// The `[controller.openloop]` table: `input` terms are summed; `sines` is added on top.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenLoopSpec {
    /// Terms summed into the voltage \[V\] (`[[controller.openloop.input]]` tables).
    #[serde(default)]
    pub input: Vec<InputTerm>,
    /// A sine sweep added to the input (TOML `[controller.openloop.sines]`, default none).
    #[serde(default)]
    pub sines: Option<Sines>,
}

impl OpenLoopSpec {
    /// Check that there is an input and that every term is valid.
    pub fn validate(&self) -> Result<(), OpenLoopError> {
        if self.input.is_empty() && self.sines.is_none() {
            return Err(OpenLoopError::NoInput);
        }
        for (i, s) in self.input.iter().enumerate() {
            let term = |source| OpenLoopError::Input {
                index: i + 1,
                source,
            };
            s.signal.validate().map_err(term)?;
            if let Some(u) = s.until_s {
                settings::finite("until_s", u).map_err(term)?;
            }
        }
        if let Some(s) = &self.sines {
            s.validate().map_err(OpenLoopError::Sines)?;
        }
        Ok(())
    }
}

/// Why an [`OpenLoopSpec`] is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OpenLoopError {
    /// Neither input signals nor sines.
    #[error("give `input` signals and/or `sines`")]
    NoInput,
    /// An input term's value (`index` counts from 1).
    #[error("input #{index}: {source}")]
    Input {
        /// The term, from 1.
        index: usize,
        /// Its refused key.
        source: KeyError,
    },
    /// The sine sweep's values.
    #[error("sines: {0}")]
    Sines(TableError),
}

/// The open-loop controller: `V(t)` from an [`OpenLoopSpec`], time measured from the start of
/// the run (so the log's time axis is the signal's).
#[derive(Debug, Clone)]
pub struct OpenLoop {
    spec: OpenLoopSpec,
}

impl OpenLoop {
    /// Validates the spec; the signals are stored once (nothing is allocated per tick).
    pub fn new(spec: OpenLoopSpec) -> Result<Self, OpenLoopError> {
        spec.validate()?;
        Ok(Self { spec })
    }

    /// The commanded voltage at `t`, `None` once the sine list is over.
    pub fn value(&self, t: f64) -> Option<f64> {
        let base: f64 = self.spec.input.iter().map(|s| s.value(t)).sum();
        match &self.spec.sines {
            Some(s) => s.value(t).map(|v| base + v),
            None => Some(base),
        }
    }
}

impl Controller for OpenLoop {
    fn name(&self) -> &'static str {
        "openloop"
    }
    fn engage(&mut self, _x: &State, _t: f64) {}
    fn update(&mut self, input: &ControlInput) -> Outcome {
        match self.value(input.t) {
            Some(v) => Outcome::Command(v),
            None => Outcome::Finished,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sum_and_sine_segments() {
        let ol = OpenLoop::new(OpenLoopSpec {
            input: vec![
                Signal::Constant { value: 0.25 }.into(),
                Signal::Ramp {
                    slope: 0.1,
                    t0: 0.0,
                    t1: 10.0,
                    offset: 0.0,
                }
                .into(),
                InputTerm {
                    signal: Signal::Constant { value: 100.0 },
                    until_s: Some(0.0),
                },
            ],
            sines: Some(Sines {
                amplitude: 2.0,
                amplitudes: None,
                freqs_hz: vec![0.5, 2.0],
                segment_s: 4.0,
                t0: 0.0,
                offset: 0.0,
            }),
        })
        .unwrap();
        // Segment 0 at 0.5 Hz: sin(2 pi 0.5 * 0.5) = 1.
        assert!((ol.value(0.5).unwrap() - (0.25 + 0.05 + 2.0)).abs() < 1e-12);
        // Segment 1 restarts its phase at t = 4: 2 Hz, t - 4 = 0.125 -> sin(pi/2) = 1.
        assert!((ol.value(4.125).unwrap() - (0.25 + 0.4125 + 2.0)).abs() < 1e-12);
        assert_eq!(ol.value(8.0), None);
        assert!(OpenLoopSpec::default().validate().is_err());
        let bad = OpenLoopSpec {
            input: vec![],
            sines: Some(Sines {
                amplitude: 1.0,
                amplitudes: None,
                freqs_hz: vec![1.0, -2.0],
                segment_s: 1.0,
                t0: 0.0,
                offset: 0.0,
            }),
        };
        assert!(bad.validate().unwrap_err().to_string().contains("freqs_hz"));
    }
}
