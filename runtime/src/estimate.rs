//! State estimation as the loop sees it: one trait, so the filtered derivative, the
//! Luenberger observer, the Kalman filter and the EKF (the last three from `qube-mpc`) are
//! interchangeable.
//!
//! Every estimator returns the full state `[theta, alpha, theta_dot, alpha_dot]` with alpha
//! unwrapped (the linear observers of `qube-mpc` move their equilibrium to the branch of the
//! state they are reset to).

use qube_plant::State;

/// An estimator of the full state from the two encoder angles.
///
/// A tick is [`Estimator::predict`] (once per sample period since the last tick: more after
/// the device skipped samples) then [`Estimator::correct`] with the channels the measurement
/// validation accepted ([`crate::validate`]); a channel it rejected is predicted on the model.
pub trait Estimator: Send {
    /// The estimator's name for logs and the summary.
    fn name(&self) -> &'static str;
    /// Restart from a known state (e.g. at hand-over to the stabiliser).
    fn reset(&mut self, x0: &State);
    /// Time update by one sample period with `u_prev` held over it; returns the prediction.
    fn predict(&mut self, u_prev: f64) -> State;
    /// Measurement update with the angles marked `valid`; returns the estimate.
    fn correct(&mut self, theta: f64, alpha: f64, valid: [bool; 2]) -> State;
    /// One sample: the measured angles `y = (theta, alpha)` and the input applied over the
    /// previous period. Returns the estimate at this sample.
    fn update(&mut self, theta: f64, alpha: f64, u_prev: f64) -> State {
        self.predict(u_prev);
        self.correct(theta, alpha, [true, true])
    }
    /// The estimated input disturbance \[V\] after the last update (the offset-free Kalman
    /// filter's; 0 for estimators without a disturbance model). The state feedback cancels it.
    fn input_disturbance(&self) -> f64 {
        0.0
    }
}

/// Any `qube-mpc` estimator (filtered derivative, Luenberger, Kalman, EKF) as a loop
/// estimator. `qube_mpc::estimators::Estimator` takes the measurement as a vector and returns
/// a reference; this adapter only reshapes the call (no allocation).
pub struct MpcEstimator<E> {
    inner: E,
    name: &'static str,
}

impl<E: qube_mpc::estimators::Estimator + Send> MpcEstimator<E> {
    /// Wrap `inner` under `name`.
    pub fn new(name: &'static str, inner: E) -> Self {
        Self { inner, name }
    }

    /// The wrapped estimator.
    pub fn inner(&self) -> &E {
        &self.inner
    }
}

impl<E: qube_mpc::estimators::Estimator + Send> Estimator for MpcEstimator<E> {
    fn name(&self) -> &'static str {
        self.name
    }
    fn reset(&mut self, x0: &State) {
        self.inner.reset(x0);
    }
    #[inline]
    fn predict(&mut self, u_prev: f64) -> State {
        self.inner.predict(u_prev);
        *self.inner.state()
    }
    #[inline]
    fn correct(&mut self, theta: f64, alpha: f64, valid: [bool; 2]) -> State {
        *self
            .inner
            .correct(&nalgebra::Vector2::new(theta, alpha), valid)
    }
    #[inline]
    fn input_disturbance(&self) -> f64 {
        self.inner.input_disturbance()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_mpc::estimators::{Estimator as _, FilteredDerivative};

    /// On a ramp the adapted filtered derivative converges to the slope.
    #[test]
    fn adapter_passes_through() {
        let ts = 0.002;
        let mut fd = MpcEstimator::new("fd", FilteredDerivative::new(20.0, ts));
        let mut x = State::zeros();
        for k in 0..2000 {
            let t = k as f64 * ts;
            x = fd.update(0.5 * t, -2.0 * t + 1.0, 0.0);
        }
        assert!(
            (x[2] - 0.5).abs() < 1e-9 && (x[3] + 2.0).abs() < 1e-9,
            "{x}"
        );
        assert_eq!(fd.name(), "fd");
        fd.reset(&State::new(1.0, 2.0, 3.0, 4.0));
        assert_eq!(fd.inner().state()[2], 3.0);
    }
}
