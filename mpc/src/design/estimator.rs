//! The estimators a runtime runs, designed from `Params` and a typed design (report sections
//! 8.2 and 11). A scenario's `[controller.estimator]` resolves to an [`EstimatorDesign`]; the
//! runtime builds the estimator from it ([`EstimatorDesign::build`]) and `qube freq closed`
//! the estimator of its loop model ([`EstimatorDesign::loop_estimator`]), so the two cannot
//! disagree on a default.

use super::DesignFailure;
use crate::closed_loop::LoopEstimator;
use crate::estimators::{
    DisturbanceObserver, Ekf, EstimatorKind, FilteredDerivative, LinearObserver,
};
use crate::kalman::{self, DiscreteObserverGain, DisturbanceObserverGain, ObserverGain};
use crate::spec::{DesignSpec, EkfSpec};
use nalgebra::Matrix4;
use qube_plant::lti::{LinearPlant, C64};
use qube_plant::Params;

/// An estimator's design, every value resolved.
#[derive(Debug, Clone, PartialEq)]
pub enum EstimatorDesign {
    /// Filtered derivative (report section 8.2.1).
    Fd {
        /// Cutoff \[Hz\].
        cutoff_hz: f64,
    },
    /// Luenberger observer around upright with these continuous-time poles (8.2.2).
    Luenberger {
        /// Four poles [1/s].
        poles: [C64; 4],
    },
    /// Steady-state Kalman filter around upright (8.2.3).
    Kalman {
        /// Process noise covariance.
        q: Matrix4<f64>,
        /// Measurement noise variances of theta and alpha [rad^2].
        r: [f64; 2],
    },
    /// The same with an input-disturbance state of process-noise density `q_d` [V^2/s].
    KalmanOffsetFree {
        /// Process noise covariance of the pendulum states.
        q: Matrix4<f64>,
        /// Measurement noise variances of theta and alpha [rad^2].
        r: [f64; 2],
        /// Process-noise density of the disturbance state [V^2/s].
        q_d: f64,
    },
    /// The continuous-discrete EKF on the nonlinear model (report section 11).
    Ekf(EkfSpec),
}

/// A built estimator, of the concrete type its design asks for (no dynamic dispatch: the
/// runtime boxes each as it needs; each names itself, `Estimator::name`). Built once at setup and moved out at once, so the size of
/// the EKF variant costs nothing.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
pub enum DesignedEstimator {
    /// Filtered derivative.
    Fd(FilteredDerivative),
    /// Discrete Luenberger observer (current form).
    Luenberger(LinearObserver),
    /// Discrete steady-state Kalman filter (current form).
    Kalman(LinearObserver),
    /// The offset-free Kalman filter with its input-disturbance estimate.
    KalmanOffsetFree(DisturbanceObserver),
    /// The EKF.
    Ekf(Ekf),
}

impl EstimatorDesign {
    /// The estimator of `kind` with the defaults of `spec` (the design file's: the report's
    /// cutoff, poles and covariances; the Kalman filter is the report's, without the
    /// disturbance state).
    pub fn of_kind(kind: EstimatorKind, spec: &DesignSpec) -> Self {
        match kind {
            EstimatorKind::Fd => Self::fd(spec),
            EstimatorKind::Luenberger => Self::luenberger(spec),
            EstimatorKind::Kalman => Self::kalman(spec),
            EstimatorKind::Ekf => EstimatorDesign::Ekf(spec.ekf),
        }
    }

    /// Which kind of estimator this is (the offset-free filter is a Kalman filter).
    pub fn kind(&self) -> EstimatorKind {
        match self {
            EstimatorDesign::Fd { .. } => EstimatorKind::Fd,
            EstimatorDesign::Luenberger { .. } => EstimatorKind::Luenberger,
            EstimatorDesign::Kalman { .. } | EstimatorDesign::KalmanOffsetFree { .. } => {
                EstimatorKind::Kalman
            }
            EstimatorDesign::Ekf(_) => EstimatorKind::Ekf,
        }
    }

    /// The filtered derivative of `spec` (`[filter]`).
    pub fn fd(spec: &DesignSpec) -> Self {
        EstimatorDesign::Fd {
            cutoff_hz: spec.filter.cutoff_hz,
        }
    }

    /// The Luenberger observer of `spec` (`[luenberger]`).
    pub fn luenberger(spec: &DesignSpec) -> Self {
        EstimatorDesign::Luenberger {
            poles: DesignSpec::poles(&spec.luenberger.poles),
        }
    }

    /// The plain Kalman filter of `spec` (`[kalman]`).
    pub fn kalman(spec: &DesignSpec) -> Self {
        EstimatorDesign::Kalman {
            q: kalman::mat4(&spec.kalman.q),
            r: spec.kalman.r,
        }
    }

    /// The offset-free Kalman filter of `spec` (`[kalman]` with its `q_disturbance`).
    pub fn kalman_offset_free(spec: &DesignSpec) -> Self {
        EstimatorDesign::KalmanOffsetFree {
            q: kalman::mat4(&spec.kalman.q),
            r: spec.kalman.r,
            q_d: spec.kalman.q_disturbance,
        }
    }

    /// Build the estimator on the model of `p` (the linear observers about upright).
    pub fn build(&self, p: &Params) -> Result<DesignedEstimator, DesignFailure> {
        let upright = || LinearPlant::upright(p);
        Ok(match self {
            EstimatorDesign::Fd { cutoff_hz } => {
                DesignedEstimator::Fd(FilteredDerivative::new(*cutoff_hz, p.Ts))
            }
            EstimatorDesign::Luenberger { .. } => {
                let plant = upright()?;
                let gain = self.discrete_gain(&plant)?;
                DesignedEstimator::Luenberger(
                    LinearObserver::new(&plant, &gain).named("luenberger"),
                )
            }
            EstimatorDesign::Kalman { .. } => {
                let plant = upright()?;
                let gain = self.discrete_gain(&plant)?;
                DesignedEstimator::Kalman(LinearObserver::new(&plant, &gain).named("kalman"))
            }
            EstimatorDesign::KalmanOffsetFree { .. } => {
                let plant = upright()?;
                let gain = self.disturbance_gain(&plant)?;
                DesignedEstimator::KalmanOffsetFree(DisturbanceObserver::new(&plant, &gain))
            }
            EstimatorDesign::Ekf(e) => DesignedEstimator::Ekf(Ekf::new(p, e.settings(p))?),
        })
    }

    /// The continuous-time gain `L` and error poles (eigenvalues of `A - L C`) of a linear
    /// observer (Luenberger, Kalman) on `plant`: the one design call behind the loop model
    /// and `qube design`'s report.
    pub fn continuous_gain(&self, plant: &LinearPlant) -> Result<ObserverGain, DesignFailure> {
        Ok(match self {
            EstimatorDesign::Luenberger { poles } => kalman::luenberger(plant, poles)?,
            EstimatorDesign::Kalman { q, r } => kalman::kalman_continuous(plant, q, r)?,
            _ => return Err(self.not_linear()),
        })
    }

    /// The discrete current-form gain and z-plane poles of a linear observer (Luenberger,
    /// Kalman) on `plant`, sampled at `plant.ts`: what the built observer runs, the loop
    /// model and the report use.
    pub fn discrete_gain(
        &self,
        plant: &LinearPlant,
    ) -> Result<DiscreteObserverGain, DesignFailure> {
        Ok(match self {
            EstimatorDesign::Luenberger { poles } => kalman::luenberger_discrete(plant, poles)?,
            EstimatorDesign::Kalman { q, r } => kalman::kalman_discrete(plant, q, r)?,
            _ => return Err(self.not_linear()),
        })
    }

    /// The offset-free filter's gain (states `[dx; d]`) on `plant`: what the built filter
    /// runs and the report shows.
    pub fn disturbance_gain(
        &self,
        plant: &LinearPlant,
    ) -> Result<DisturbanceObserverGain, DesignFailure> {
        match self {
            EstimatorDesign::KalmanOffsetFree { q, r, q_d } => {
                Ok(kalman::kalman_input_disturbance(plant, q, r, *q_d)?)
            }
            _ => Err(DesignFailure::NotAnObserver(
                "the offset-free Kalman filter",
            )),
        }
    }

    fn not_linear(&self) -> DesignFailure {
        DesignFailure::NotAnObserver("a linear observer (luenberger, kalman)")
    }

    /// The estimator of the linear arm-loop model about `plant`
    /// ([`crate::closed_loop::ArmLoop`]); `None` for the designs that have no linear loop
    /// model (the offset-free filter, the EKF).
    pub fn loop_estimator(
        &self,
        plant: &LinearPlant,
    ) -> Result<Option<LoopEstimator>, DesignFailure> {
        Ok(Some(match self {
            EstimatorDesign::Fd { cutoff_hz } => LoopEstimator::FilteredDerivative {
                cutoff_hz: *cutoff_hz,
            },
            EstimatorDesign::Luenberger { .. } | EstimatorDesign::Kalman { .. } => {
                LoopEstimator::Observer {
                    l_current: self.discrete_gain(plant)?.l_current,
                    l_continuous: self.continuous_gain(plant)?.l,
                }
            }
            EstimatorDesign::KalmanOffsetFree { .. } | EstimatorDesign::Ekf(_) => return Ok(None),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The designs of the default spec build the estimators `Designs` builds, bit for bit.
    #[test]
    fn default_designs_build_what_designs_builds() {
        let p = Params::default();
        let spec = DesignSpec::default();
        let d = super::super::Designs::compute(&p, &spec).unwrap();
        let DesignedEstimator::Kalman(k) = EstimatorDesign::kalman(&spec).build(&p).unwrap() else {
            panic!()
        };
        assert_eq!(k.gain(), d.kalman_observer().gain());
        let DesignedEstimator::Luenberger(l) =
            EstimatorDesign::luenberger(&spec).build(&p).unwrap()
        else {
            panic!()
        };
        assert_eq!(l.gain(), d.luenberger_observer().gain());
        let DesignedEstimator::KalmanOffsetFree(o) = EstimatorDesign::kalman_offset_free(&spec)
            .build(&p)
            .unwrap()
        else {
            panic!()
        };
        assert_eq!(o.gain(), d.offset_free_kalman_observer().gain());
        let DesignedEstimator::Ekf(e) = EstimatorDesign::Ekf(spec.ekf).build(&p).unwrap() else {
            panic!()
        };
        assert_eq!(e.settings(), d.ekf().unwrap().settings());
        let DesignedEstimator::Fd(f) = EstimatorDesign::fd(&spec).build(&p).unwrap() else {
            panic!()
        };
        assert_eq!(f.pole(), d.filtered_derivative().pole());
        assert!(EstimatorDesign::Ekf(spec.ekf)
            .loop_estimator(&d.plant)
            .unwrap()
            .is_none());
        for kind in [
            EstimatorKind::Fd,
            EstimatorKind::Luenberger,
            EstimatorKind::Kalman,
            EstimatorKind::Ekf,
        ] {
            assert_eq!(EstimatorDesign::of_kind(kind, &spec).kind(), kind);
        }
        assert_eq!(
            EstimatorDesign::kalman_offset_free(&spec).kind(),
            EstimatorKind::Kalman
        );
        // Only a linear observer has observer gains; the error names the kinds that do.
        let e = EstimatorDesign::fd(&spec)
            .discrete_gain(&d.plant)
            .unwrap_err();
        assert!(e.to_string().contains("luenberger, kalman"), "{e}");
    }
}
