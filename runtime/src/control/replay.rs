//! Open-loop replay of a saved input sequence (the FHOCP swing-up of report section 12).
//!
//! The trajectory file is JSON with at least `t` (interval start times, s) and `u` (volts);
//! `x` (the planned states) is kept for logging and for handing over. Input `u[k]` is held over
//! `[t[k], t[k+1])` (zero-order hold, as the optimiser assumed). `t` may have one more entry
//! than `u` (the end time); otherwise the last interval lasts as long as the one before. Time
//! runs from the moment the supervisor engages the replay. After the end the controller reports
//! [`Outcome::Finished`] and the supervisor hands over to the stabiliser.

use super::{ControlInput, Controller, Outcome};
use qube_plant::State;
use serde::Deserialize;
use std::path::Path;

/// Why a trajectory file cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    /// The file is not a trajectory JSON.
    #[error("{file}: {message}")]
    Parse {
        /// The trajectory file.
        file: String,
        /// The JSON error.
        message: String,
    },
    /// A key's value is inconsistent (lengths, grid, not finite).
    #[error("{file}: key `{key}`: {problem}")]
    Invalid {
        /// The trajectory file.
        file: String,
        /// The key (`t`, `u`, `x`).
        key: &'static str,
        /// What is wrong.
        problem: String,
    },
}

/// An input sequence with its time grid (and optionally the planned states).
#[derive(Debug, Clone, Deserialize)]
pub struct Trajectory {
    /// Node times \[s\], increasing from 0.
    pub t: Vec<f64>,
    /// Voltage \[V\] held over `[t[k], t[k+1])`.
    pub u: Vec<f64>,
    /// The planned states `[theta, alpha, theta_dot, alpha_dot]` at `t` (optional; drive the
    /// plan display and the catch check).
    #[serde(default)]
    pub x: Vec<[f64; 4]>,
}

impl Trajectory {
    /// Load and validate a trajectory JSON file.
    pub fn load(path: &Path) -> Result<Self, TrajectoryError> {
        let file = path.display().to_string();
        let text = qube_plant::files::read_text(path, qube_plant::files::JSON_LIMIT)?;
        let tr: Trajectory = serde_json::from_str(&text).map_err(|e| TrajectoryError::Parse {
            file: file.clone(),
            message: e.to_string(),
        })?;
        tr.validate(&file)?;
        Ok(tr)
    }

    /// `t` strictly increasing and finite, `u` finite, lengths consistent.
    pub fn validate(&self, file: &str) -> Result<(), TrajectoryError> {
        let bad = |key, problem: String| TrajectoryError::Invalid {
            file: file.to_string(),
            key,
            problem,
        };
        if self.u.is_empty() {
            return Err(bad("u", "is empty".into()));
        }
        if self.t.len() != self.u.len() && self.t.len() != self.u.len() + 1 {
            return Err(bad(
                "t",
                format!(
                    "has {} entries; expected {} or {} (len(u) or len(u)+1)",
                    self.t.len(),
                    self.u.len(),
                    self.u.len() + 1
                ),
            ));
        }
        if self.t.len() < 2 {
            return Err(bad("t", "needs at least two entries".into()));
        }
        if let Some(i) = self
            .t
            .windows(2)
            .position(|w| !(w[1] > w[0]) || !w[0].is_finite() || !w[1].is_finite())
        {
            return Err(bad(
                "t",
                format!("not strictly increasing and finite at index {i}"),
            ));
        }
        if let Some(i) = self.u.iter().position(|v| !v.is_finite()) {
            return Err(bad("u", format!("non-finite value at index {i}")));
        }
        Ok(())
    }

    /// End time of the last interval (relative to `t[0]`).
    pub fn duration(&self) -> f64 {
        let n = self.u.len();
        let end = if self.t.len() == n + 1 {
            self.t[n]
        } else {
            self.t[n - 1] + (self.t[n - 1] - self.t[n - 2])
        };
        end - self.t[0]
    }
}

/// Replays a [`Trajectory`] with a zero-order hold.
#[derive(Debug, Clone)]
pub struct Replay {
    tr: Trajectory,
    t_engage: f64,
    idx: usize,
    end: f64,
}

impl Replay {
    /// A replay of `tr`, started at the tick it is engaged.
    pub fn new(tr: Trajectory) -> Self {
        let end = tr.duration();
        Self {
            tr,
            t_engage: 0.0,
            idx: 0,
            end,
        }
    }

    /// The input held at time `tau` since engagement (None after the end).
    fn input_at(&mut self, tau: f64) -> Option<f64> {
        if !(0.0..self.end).contains(&tau) {
            return None;
        }
        let t0 = self.tr.t[0];
        // Monotone cursor: amortised O(1) per tick, no search.
        while self.idx + 1 < self.tr.u.len() && self.tr.t[self.idx + 1] - t0 <= tau {
            self.idx += 1;
        }
        while self.idx > 0 && self.tr.t[self.idx] - t0 > tau {
            self.idx -= 1;
        }
        Some(self.tr.u[self.idx])
    }
}

impl Controller for Replay {
    fn name(&self) -> &'static str {
        "replay"
    }
    fn engage(&mut self, _x: &State, t: f64) {
        self.t_engage = t;
        self.idx = 0;
    }
    fn update(&mut self, i: &ControlInput) -> Outcome {
        // A small tolerance so the tick that lands exactly on a grid point takes the new input.
        match self.input_at(i.t - self.t_engage + 1e-9) {
            Some(u) => Outcome::Command(u),
            None => Outcome::Finished,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;

    fn inp(t: f64) -> ControlInput {
        ControlInput {
            t,
            k: 0,
            x: Vector4::zeros(),
            theta_meas: 0.0,
            alpha_meas: 0.0,
            theta_ref: 0.0,
            theta_ref_dot: 0.0,
            u_prev: 0.0,
            vsat: 10.0,
            u_dist: 0.0,
        }
    }

    #[test]
    fn holds_each_input_over_its_interval() {
        let tr = Trajectory {
            t: vec![0.0, 0.01, 0.02, 0.03],
            u: vec![1.0, -2.0, 3.0],
            x: vec![],
        };
        tr.validate("x").unwrap();
        let mut r = Replay::new(tr);
        r.engage(&Vector4::zeros(), 1.0);
        let got: Vec<Outcome> = [1.0, 1.004, 1.008, 1.010, 1.018, 1.020, 1.029, 1.030]
            .iter()
            .map(|&t| r.update(&inp(t)))
            .collect();
        use Outcome::*;
        assert_eq!(
            got,
            vec![
                Command(1.0),
                Command(1.0),
                Command(1.0),
                Command(-2.0),
                Command(-2.0),
                Command(3.0),
                Command(3.0),
                Finished
            ]
        );
    }

    #[test]
    fn bad_files_are_rejected_with_key() {
        let cases = [
            (vec![0.0, 0.0], vec![1.0], "`t`"),
            (vec![0.0, 0.1, 0.2, 0.3, 0.4], vec![1.0], "`t`"),
            (vec![0.0, 0.1], vec![f64::NAN], "`u`"),
        ];
        for (t, u, key) in cases {
            let tr = Trajectory { t, u, x: vec![] };
            let e = tr.validate("f.json").unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        }
    }
}
