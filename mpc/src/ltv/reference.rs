//! What the MPC tracks: a time-indexed trajectory (the FHOCP swing-up) or an upright set-point.
//!
//! Sampling is O(1) and allocation-free (uniform grid), so the preparation phase can query the
//! reference at every stage of every tick. Alpha stays unwrapped here; the controller moves the
//! reference to the 2 pi branch of the estimate (see `LtvMpc`).

use nalgebra::Vector4;
use qube_plant::{Model, State};
use std::f64::consts::PI;

/// Errors in building a reference.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    /// A trajectory needs at least two samples.
    #[error("a trajectory needs at least 2 samples, got {0}")]
    TooShort(usize),
    /// The arrays' lengths do not fit together.
    #[error("trajectory has {t} times, {x} states and {u} inputs (need t.len() == x.len() and u.len() >= x.len() - 1)")]
    Lengths {
        /// Times given.
        t: usize,
        /// States given.
        x: usize,
        /// Inputs given.
        u: usize,
    },
    /// Times are not uniformly spaced and increasing (the first sample that is off).
    #[error("trajectory times must be uniformly spaced and increasing (sample {0} is off)")]
    NotUniform(usize),
    /// A sample has a NaN or infinite value.
    #[error("trajectory sample {0} is not finite")]
    NotFinite(usize),
    /// The set-point arm angle is not finite.
    #[error("set-point theta must be finite, got {0}")]
    SetPoint(f64),
}

/// A trajectory on a uniform time grid: states at `t0 + i dt`, input `u[i]` held over
/// `[t_i, t_{i+1})`. Past the end, the reference is the end point: the upright equilibrium
/// nearest the last state (velocities zero, alpha on the nearest upright branch) with the input
/// that holds it against the cable spring.
#[derive(Debug, Clone, PartialEq)]
pub struct RefTrajectory {
    t0: f64,
    dt: f64,
    x: Vec<State>,
    u: Vec<f64>,
    end_x: State,
    end_u: f64,
}

/// Input that holds `theta` upright at rest: the motor torque balances the cable spring.
pub fn hold_input(model: &Model, theta: f64) -> f64 {
    model.ks * theta / model.kv
}

impl RefTrajectory {
    /// From samples `t`, `x` (same length) and `u` (one per interval; a last input for the final
    /// sample is accepted and ignored).
    pub fn new(model: &Model, t: &[f64], x: &[State], u: &[f64]) -> Result<Self, ReferenceError> {
        if x.len() < 2 {
            return Err(ReferenceError::TooShort(x.len()));
        }
        if t.len() != x.len() || u.len() + 1 < x.len() {
            return Err(ReferenceError::Lengths {
                t: t.len(),
                x: x.len(),
                u: u.len(),
            });
        }
        let dt = t[1] - t[0];
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ReferenceError::NotUniform(1));
        }
        for (i, ti) in t.iter().enumerate() {
            if !ti.is_finite() || (ti - (t[0] + i as f64 * dt)).abs() > 1e-6 * dt.max(1e-3) {
                return Err(ReferenceError::NotUniform(i));
            }
        }
        for (i, xi) in x.iter().enumerate() {
            if !xi.iter().all(|v| v.is_finite()) || (i + 1 < x.len() && !u[i].is_finite()) {
                return Err(ReferenceError::NotFinite(i));
            }
        }
        let last = x[x.len() - 1];
        let theta = last[0];
        // nearest upright branch pi + 2 pi n
        let alpha = PI + 2.0 * PI * ((last[1] - PI) / (2.0 * PI)).round();
        Ok(Self {
            t0: t[0],
            dt,
            x: x.to_vec(),
            u: u[..x.len() - 1].to_vec(),
            end_x: Vector4::new(theta, alpha, 0.0, 0.0),
            end_u: hold_input(model, theta),
        })
    }

    /// Time of the first sample \[s\].
    pub fn t0(&self) -> f64 {
        self.t0
    }
    /// Sample interval \[s\].
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// Time of the last sample.
    pub fn t_end(&self) -> f64 {
        self.t0 + (self.x.len() - 1) as f64 * self.dt
    }
    /// The reference states, one per sample.
    pub fn states(&self) -> &[State] {
        &self.x
    }
    /// The reference inputs \[V\], one per interval.
    pub fn inputs(&self) -> &[f64] {
        &self.u
    }

    /// State (linear interpolation) and input (held) at time `t`; before the start the first
    /// sample, after the end the end point.
    pub fn sample(&self, t: f64) -> (State, f64) {
        let s = (t - self.t0) / self.dt;
        if s <= 0.0 || s.is_nan() {
            return (self.x[0], self.u[0]);
        }
        let last = self.x.len() - 1;
        // a small tolerance so that a time that is a grid point up to rounding maps onto it
        let i = (s + 1e-9).floor();
        if i >= last as f64 {
            return (self.end_x, self.end_u);
        }
        let i = i as usize;
        let w = (s - i as f64).clamp(0.0, 1.0);
        (self.x[i] * (1.0 - w) + self.x[i + 1] * w, self.u[i])
    }

    /// The end point (upright equilibrium) and its input.
    pub fn end_point(&self) -> (State, f64) {
        (self.end_x, self.end_u)
    }
}

/// The reference of the MPC.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// Balance upright (alpha = pi) with the arm at `theta` \[rad\].
    SetPoint {
        /// Arm angle of the set point \[rad\].
        theta: f64,
        /// The input that holds the pendulum there \[V\] (non-zero against the cable stiffness).
        u: f64,
    },
    /// Track a time-indexed trajectory.
    Trajectory(RefTrajectory),
}

impl Reference {
    /// An upright set-point with the arm at `theta`.
    pub fn set_point(model: &Model, theta: f64) -> Result<Self, ReferenceError> {
        if !theta.is_finite() {
            return Err(ReferenceError::SetPoint(theta));
        }
        Ok(Reference::SetPoint {
            theta,
            u: hold_input(model, theta),
        })
    }

    /// State and input of the reference at time `t` (alpha on the reference's own branch).
    pub fn sample(&self, t: f64) -> (State, f64) {
        match self {
            Reference::SetPoint { theta, u } => (Vector4::new(*theta, PI, 0.0, 0.0), *u),
            Reference::Trajectory(tr) => tr.sample(t),
        }
    }

    /// The end point the terminal cost is designed at.
    pub fn end_point(&self) -> (State, f64) {
        match self {
            Reference::SetPoint { theta, u } => (Vector4::new(*theta, PI, 0.0, 0.0), *u),
            Reference::Trajectory(tr) => tr.end_point(),
        }
    }

    /// True when at time `t` the reference is at its end point (a set-point always is).
    pub fn at_end(&self, t: f64) -> bool {
        match self {
            Reference::SetPoint { .. } => true,
            Reference::Trajectory(tr) => t >= tr.t_end(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_plant::Params;

    #[test]
    fn trajectory_interpolates_and_holds_the_end() {
        let m = Model::new(&Params::default());
        let t = [0.0, 0.01, 0.02];
        let x = [
            Vector4::new(0.0, 0.0, 0.0, 0.0),
            Vector4::new(0.1, 1.0, 1.0, 2.0),
            Vector4::new(0.2, 3.0, 0.0, 0.1),
        ];
        let r = RefTrajectory::new(&m, &t, &x, &[1.0, 2.0]).unwrap();
        let (xs, us) = r.sample(0.005);
        assert!((xs - Vector4::new(0.05, 0.5, 0.5, 1.0)).amax() < 1e-12);
        assert_eq!(us, 1.0);
        assert_eq!(r.sample(0.01).1, 2.0);
        let (xe, ue) = r.sample(0.5);
        assert_eq!(xe, Vector4::new(0.2, PI, 0.0, 0.0));
        assert!((ue - m.ks * 0.2 / m.kv).abs() < 1e-15);
        // alpha end point on the nearest upright branch
        let x2 = [x[0], Vector4::new(0.0, -3.0, 0.0, 0.0)];
        let r2 = RefTrajectory::new(&m, &t[..2], &x2, &[0.0]).unwrap();
        assert_eq!(r2.end_point().0[1], -PI);
    }

    #[test]
    fn bad_trajectories_are_rejected() {
        let m = Model::new(&Params::default());
        let x = [Vector4::zeros(); 3];
        assert!(matches!(
            RefTrajectory::new(&m, &[0.0, 0.01, 0.03], &x, &[0.0; 2]),
            Err(ReferenceError::NotUniform(2))
        ));
        assert!(matches!(
            RefTrajectory::new(&m, &[0.0, 0.01], &x, &[0.0; 2]),
            Err(ReferenceError::Lengths { .. })
        ));
        assert!(matches!(
            RefTrajectory::new(&m, &[0.0], &x[..1], &[]),
            Err(ReferenceError::TooShort(1))
        ));
        let mut xn = x;
        xn[1][2] = f64::NAN;
        assert!(matches!(
            RefTrajectory::new(&m, &[0.0, 0.01, 0.02], &xn, &[0.0; 2]),
            Err(ReferenceError::NotFinite(1))
        ));
        assert!(Reference::set_point(&m, f64::INFINITY).is_err());
    }
}
