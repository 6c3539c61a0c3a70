//! Discrete-time state estimators for the 500 Hz loop: filtered derivative, linear observers
//! (Luenberger and steady-state Kalman, current form) and the continuous-discrete EKF.
//!
//! Every estimator is built once (all gains computed at construction) and then steps with
//! fixed-size nalgebra types only: no allocation, no locking, no I/O per sample.
//!
//! **Timing convention.** `update(y_k, u_applied)` is called once per sample with the encoder
//! angles `y_k = [theta, alpha]` measured at `t_k` and the voltage `u_applied` that was held
//! over `[t_{k-1}, t_k)` (i.e. the previous output of the controller, after saturation). It
//! returns the estimate of `x(t_k)` that the controller uses to compute the next input.
//! Angles are unwrapped (alpha counts whole turns), as the device layer delivers them.

mod disturbance;
mod ekf;
mod fd;
mod observer;

pub use disturbance::DisturbanceObserver;
pub use ekf::{Ekf, EkfSettings, EkfSettingsError};
pub use fd::FilteredDerivative;
pub use observer::LinearObserver;

use nalgebra::Vector2;
use qube_plant::State;

/// The one job of an estimator: turn encoder angles and applied inputs into a state estimate.
///
/// A sample is a time update ([`Estimator::predict`]) followed by a measurement update
/// ([`Estimator::correct`]); [`Estimator::update`] does both with both angles. The split lets
/// the loop ride through a sample it rejected (a NaN, a stale or implausible reading, a frozen
/// count): it predicts on the model without that channel, and several predictions in a row
/// cover samples that were rejected or skipped (a device catching up after a stall).
///
/// The runtime's loop holds its estimators as `Box<dyn Estimator>` (hence `Send`: the loop
/// runs on its own thread) and calls them on every tick: no method allocates.
pub trait Estimator: Send {
    /// The estimator's name for logs and the summary (`fd`, `luenberger`, `kalman`, `ekf`).
    fn name(&self) -> &'static str;
    /// Restart from a known state (e.g. at the hand-over to a stabiliser).
    fn reset(&mut self, x0: &State);
    /// Time update only: advance the estimate by one sample period on the model with
    /// `u_applied` held over it. Afterwards [`Estimator::state`] is the prediction.
    fn predict(&mut self, u_applied: f64);
    /// Measurement update of the prediction with the channels of `y = [theta, alpha]` marked
    /// `valid` (none valid: the prediction stands). Call after one or more
    /// [`Estimator::predict`]s.
    fn correct(&mut self, y: &Vector2<f64>, valid: [bool; 2]) -> &State;
    /// One sample with both angles (see the module docs for the timing convention).
    fn update(&mut self, y: &Vector2<f64>, u_applied: f64) -> &State {
        self.predict(u_applied);
        self.correct(y, [true, true])
    }
    /// The current estimate.
    fn state(&self) -> &State;
    /// The estimated input disturbance \[V\] (what the plant adds to the applied voltage), for
    /// a controller that cancels it; 0 for estimators without a disturbance model.
    fn input_disturbance(&self) -> f64 {
        0.0
    }
}

/// Move the upright equilibrium's alpha by whole turns to the branch nearest `x0` (the linear
/// observers work in deviations about it, while the encoder angles are unwrapped).
pub(crate) fn nearest_branch(x_eq: &mut State, x0: &State) {
    let turns = ((x0[1] - x_eq[1]) / (2.0 * std::f64::consts::PI)).round();
    x_eq[1] += turns * 2.0 * std::f64::consts::PI;
}

/// Which estimator a runtime wants, for selection from settings or the CLI.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EstimatorKind {
    /// Filtered derivative of the measured angles (8.2.1).
    Fd,
    /// Luenberger observer around upright (8.2.2).
    Luenberger,
    /// Steady-state Kalman filter around upright (8.2.3).
    Kalman,
    /// Continuous-discrete extended Kalman filter on the nonlinear model (11).
    Ekf,
}

/// An estimator name that is none of [`EstimatorKind`]'s.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown estimator `{0}` (expected fd, luenberger, kalman, ekf)")]
pub struct UnknownEstimator(pub String);

impl std::str::FromStr for EstimatorKind {
    type Err = UnknownEstimator;
    fn from_str(s: &str) -> Result<Self, UnknownEstimator> {
        match s.to_ascii_lowercase().as_str() {
            "fd" => Ok(Self::Fd),
            "luenberger" => Ok(Self::Luenberger),
            "kalman" | "kf" => Ok(Self::Kalman),
            "ekf" => Ok(Self::Ekf),
            _ => Err(UnknownEstimator(s.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimator_names_parse_and_an_unknown_one_is_named() {
        assert_eq!("KF".parse::<EstimatorKind>(), Ok(EstimatorKind::Kalman));
        assert_eq!("ekf".parse::<EstimatorKind>(), Ok(EstimatorKind::Ekf));
        let e = "ukf".parse::<EstimatorKind>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown estimator `ukf` (expected fd, luenberger, kalman, ekf)"
        );
    }
}
