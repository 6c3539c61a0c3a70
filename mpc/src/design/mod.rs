//! Every design of the report from one `Params` and one [`DesignSpec`]: all of them at once
//! in [`Designs`] (what `qube design` prints), and one at a time as a runtime builds its
//! controllers and estimators ([`StabiliserDesign`], [`PidDesign`], [`EstimatorDesign`]) and
//! as `qube freq closed` models the loop that ran ([`arm_loop`]). The defaults are
//! [`DesignSpec::default`]'s (the report's), for all of them.
//!
//! Gains are used as `u = -K (x - x_ref)`, `x_ref = [theta_ref, pi, 0, 0]`; the integral
//! designs as `u = -K5 [x - x_ref; z]`, `z = int(theta_ref - theta) dt`.

mod estimator;
mod stabiliser;

pub use estimator::{DesignedEstimator, EstimatorDesign};
pub use stabiliser::{
    FeedbackDesign, IntegralDesign, PidDesign, StabiliserDesign, StabiliserGains, StabiliserKind,
};

use crate::closed_loop::ArmLoop;
use crate::estimators::{
    DisturbanceObserver, Ekf, EkfSettings, EkfSettingsError, FilteredDerivative, LinearObserver,
};
use crate::kalman::{DiscreteObserverGain, DisturbanceObserverGain, ObserverGain};
use crate::lqr::{self, Gain};
use crate::pid::{PidAnalysis, PidError, PidGains};
use crate::spec::DesignSpec;
use nalgebra::Vector4;
use qube_plant::lti::LinearPlant;
use qube_plant::lti::{NumericError, C64};
use qube_plant::Params;
use serde::Serialize;

/// All designs.
#[derive(Debug, Clone)]
pub struct Designs {
    /// The model linearised upright (`x_eq = [0, pi, 0, 0]`), continuous and discretised at `Ts`.
    pub plant: LinearPlant,
    /// Continuous LQR gain with the design file's `[lqr]` weights (report section 8.1.2).
    pub lqr: Gain<4>,
    /// Discrete LQR gain at `Ts` with the same weights (what the runtime runs).
    pub dlqr: Gain<4>,
    /// Extended LQR with the integral state `z = int(theta_ref - theta)` (report section 9.2).
    pub lqr_integral: Gain<5>,
    /// Pole-placement gain for the `[place]` poles (report section 8.1.1).
    pub place: Gain<4>,
    /// Extended pole placement with the integral pole (report section 9.1).
    pub place_integral: Gain<5>,
    /// Continuous Luenberger observer gain for the `[luenberger]` poles (report section 8.2.2).
    pub luenberger: ObserverGain,
    /// Its discrete current-form counterpart at `Ts`.
    pub luenberger_discrete: DiscreteObserverGain,
    /// Continuous steady-state Kalman gain for the `[kalman]` covariances (report section 8.2.3).
    pub kalman: ObserverGain,
    /// Its discrete current-form counterpart at `Ts`.
    pub kalman_discrete: DiscreteObserverGain,
    /// The offset-free filter: the report's Kalman design with an input-disturbance state.
    pub kalman_offset_free: DisturbanceObserverGain,
    /// Analysis of the `[pid]` gains on the arm loop hanging down (report section 6).
    pub pid: PidAnalysis,
    /// The IFB gains that meet `spec.pid_spec` exactly.
    pub pid_design: PidGains,
    /// Analysis of `pid_design` (it meets the spec: crossover and phase margin).
    pub pid_design_analysis: PidAnalysis,
    /// The settings every design above was computed with.
    pub spec: DesignSpec,
    params: Params,
}

/// Why a design failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignFailure {
    /// The linearisation or its transfer function could not be computed (bounded numerics).
    #[error(transparent)]
    Model(#[from] NumericError),
    /// A state-feedback or observer design failed (Riccati, placement, covariances).
    #[error(transparent)]
    Feedback(#[from] lqr::DesignError),
    /// A PID design failed, or its gains are not valid.
    #[error(transparent)]
    Pid(#[from] PidError),
    /// The EKF's settings are not usable.
    #[error(transparent)]
    Ekf(#[from] EkfSettingsError),
    /// A given gain has a NaN or infinite entry.
    #[error("explicit gain must be finite")]
    GainNotFinite,
    /// The outer PID of a stabiliser with a PID failed.
    #[error("pid: {0}")]
    OuterPid(#[source] Box<DesignFailure>),
    /// The estimator has no linear model in the arm loop ([`arm_loop`]); names it.
    #[error("the {0} has no linear closed-loop model")]
    NoLoopModel(&'static str),
    /// An observer gain was asked of an estimator design of another kind; names the kind
    /// that has it.
    #[error("only {0} has this observer gain")]
    NotAnObserver(&'static str),
}

/// What can go wrong computing the designs (the message names the design).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{design}: {source}")]
pub struct DesignsError {
    /// Which design failed (`lqr`, `place`, `kalman`, `pid`, ...).
    pub design: &'static str,
    /// Why.
    #[source]
    pub source: DesignFailure,
}

fn ctx<E: Into<DesignFailure>>(design: &'static str) -> impl FnOnce(E) -> DesignsError {
    move |e| DesignsError {
        design,
        source: e.into(),
    }
}

/// The controller of an arm loop and how it gets the state (a setup-time value: its size
/// does not matter).
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)]
pub enum LoopDesign {
    /// The section-6 PID on the measured arm angle, the pendulum hanging down.
    ArmPid(PidDesign),
    /// A stabiliser upright, with its estimator (`None`: the true state; also the model of
    /// any linear observer on the exact model, as the reference does not excite its error).
    Upright {
        /// The stabiliser.
        stabiliser: StabiliserDesign,
        /// Its estimator.
        estimator: Option<EstimatorDesign>,
    },
}

/// The arm loop `theta_ref -> theta` of `design` on the model of `p` (hanging down for the
/// PID, upright for a stabiliser), with the gains a runtime builds from the same design.
pub fn arm_loop(p: &Params, design: &LoopDesign) -> Result<ArmLoop, DesignFailure> {
    Ok(match design {
        LoopDesign::ArmPid(pid) => ArmLoop::new(
            LinearPlant::down(p)?,
            crate::closed_loop::LoopEstimator::Exact,
            crate::closed_loop::LoopController::Pid { gains: pid.arm(p)? },
        ),
        LoopDesign::Upright {
            stabiliser,
            estimator,
        } => {
            let controller = stabiliser.gains(p)?.loop_controller();
            let plant = LinearPlant::upright(p)?;
            let estimator = match estimator {
                None => crate::closed_loop::LoopEstimator::Exact,
                Some(e) => {
                    e.loop_estimator(&plant)?
                        .ok_or(DesignFailure::NoLoopModel(match e {
                            EstimatorDesign::Ekf(_) => "EKF",
                            _ => "offset-free Kalman filter",
                        }))?
                }
            };
            ArmLoop::new(plant, estimator, controller)
        }
    })
}

impl Designs {
    /// Compute every design.
    pub fn compute(p: &Params, spec: &DesignSpec) -> Result<Self, DesignsError> {
        let plant = LinearPlant::upright(p).map_err(ctx("plant"))?;
        let l = &spec.lqr;
        let luenberger = EstimatorDesign::luenberger(spec);
        let kalman = EstimatorDesign::kalman(spec);
        let pid_design_analysis = PidDesign::Bode(spec.pid_spec)
            .arm_analysis(p)
            .map_err(ctx("pid_design"))?;
        Ok(Self {
            lqr: FeedbackDesign::lqr(spec)
                .design(&plant)
                .map_err(ctx("lqr"))?,
            dlqr: lqr::dlqr(&plant, &l.q, l.r).map_err(ctx("dlqr"))?,
            lqr_integral: IntegralDesign::lqr(spec)
                .design(&plant)
                .map_err(ctx("lqr_integral"))?,
            place: FeedbackDesign::place(spec)
                .design(&plant)
                .map_err(ctx("place"))?,
            place_integral: IntegralDesign::place(spec)
                .design(&plant)
                .map_err(ctx("place_integral"))?,
            luenberger: luenberger
                .continuous_gain(&plant)
                .map_err(ctx("luenberger"))?,
            luenberger_discrete: luenberger
                .discrete_gain(&plant)
                .map_err(ctx("luenberger_discrete"))?,
            kalman: kalman.continuous_gain(&plant).map_err(ctx("kalman"))?,
            kalman_discrete: kalman
                .discrete_gain(&plant)
                .map_err(ctx("kalman_discrete"))?,
            kalman_offset_free: EstimatorDesign::kalman_offset_free(spec)
                .disturbance_gain(&plant)
                .map_err(ctx("kalman_offset_free"))?,
            pid: PidDesign::Given(spec.pid)
                .arm_analysis(p)
                .map_err(ctx("pid"))?,
            pid_design: pid_design_analysis.gains,
            pid_design_analysis,
            plant,
            spec: *spec,
            params: *p,
        })
    }

    /// The filtered-derivative estimator of the spec.
    pub fn filtered_derivative(&self) -> FilteredDerivative {
        FilteredDerivative::new(self.spec.filter.cutoff_hz, self.plant.ts)
    }

    /// The discrete Luenberger observer (current form).
    pub fn luenberger_observer(&self) -> LinearObserver {
        LinearObserver::new(&self.plant, &self.luenberger_discrete).named("luenberger")
    }

    /// The discrete steady-state Kalman filter (current form).
    pub fn kalman_observer(&self) -> LinearObserver {
        LinearObserver::new(&self.plant, &self.kalman_discrete).named("kalman")
    }

    /// The offset-free Kalman filter (current form, with its input-disturbance estimate).
    pub fn offset_free_kalman_observer(&self) -> DisturbanceObserver {
        DisturbanceObserver::new(&self.plant, &self.kalman_offset_free)
    }

    /// The EKF settings of the spec.
    pub fn ekf_settings(&self) -> EkfSettings {
        self.spec.ekf.settings(&self.params)
    }

    /// The EKF of the spec.
    pub fn ekf(&self) -> Result<Ekf, DesignsError> {
        Ekf::new(&self.params, self.ekf_settings()).map_err(ctx("ekf"))
    }

    /// The JSON report of `qube design --json`.
    pub fn report(&self) -> DesignReport {
        let gain = |k: &[f64], poles: &[C64]| GainReport {
            k: k.to_vec(),
            poles: pairs(poles),
        };
        let obs = |l: &nalgebra::Matrix4x2<f64>, poles: &[C64]| ObserverReport {
            l: (0..4).map(|i| vec![l[(i, 0)], l[(i, 1)]]).collect(),
            poles: pairs(poles),
        };
        let pid = |a: &PidAnalysis| PidReport {
            kp: a.gains.kp,
            ki: a.gains.ki,
            kd: a.gains.kd,
            n: a.gains.n,
            crossover_rad_s: a.crossover_rad_s,
            phase_margin_deg: a.phase_margin_deg,
            closed_loop_poles: pairs(&a.closed_loop_poles),
            dominant_poles: pairs(&a.dominant),
        };
        DesignReport {
            convention: "u = -K (x - x_ref), x = [theta, alpha, theta_dot, alpha_dot], x_ref = [theta_ref, pi, 0, 0]; \
                         integral designs: u = -K [x - x_ref; z], z = int(theta_ref - theta) dt; observers: \
                         xhat' = A xhat + B u + L (y - C xhat), y = [theta, alpha]",
            open_loop_poles_up: pairs(&self.plant.poles()),
            lqr: gain(self.lqr.k.as_slice(), &self.lqr.poles),
            lqr_integral: gain(self.lqr_integral.k.as_slice(), &self.lqr_integral.poles),
            place: gain(self.place.k.as_slice(), &self.place.poles),
            place_integral: gain(self.place_integral.k.as_slice(), &self.place_integral.poles),
            luenberger: obs(&self.luenberger.l, &self.luenberger.poles),
            kalman: obs(&self.kalman.l, &self.kalman.poles),
            discrete: DiscreteReport {
                ts: self.plant.ts,
                lqr: gain(self.dlqr.k.as_slice(), &self.dlqr.poles),
                luenberger: obs(&self.luenberger_discrete.l_current, &self.luenberger_discrete.poles),
                kalman: obs(&self.kalman_discrete.l_current, &self.kalman_discrete.poles),
                kalman_offset_free: ObserverReport {
                    l: (0..5)
                        .map(|i| {
                            let l = &self.kalman_offset_free.l_current;
                            vec![l[(i, 0)], l[(i, 1)]]
                        })
                        .collect(),
                    poles: pairs(&self.kalman_offset_free.poles),
                },
            },
            pid: pid(&self.pid),
            pid_design: pid(&self.pid_design_analysis),
        }
    }

    /// The upright equilibrium the gains are about.
    pub fn x_up(&self) -> Vector4<f64> {
        self.plant.x_eq
    }
}

fn pairs(p: &[C64]) -> Vec<[f64; 2]> {
    p.iter().map(|c| [c.re, c.im]).collect()
}

/// A state-feedback gain in the report.
#[derive(Debug, Clone, Serialize)]
pub struct GainReport {
    /// The gain `K` [V/rad, V/rad, V s/rad, V s/rad] (and [V/(rad s)] on `z`).
    #[serde(rename = "K")]
    pub k: Vec<f64>,
    /// Closed-loop poles `[re, im]` (continuous [1/s], or z-plane when discrete).
    pub poles: Vec<[f64; 2]>,
}

/// An observer gain in the report (`L` is 4x2, or 5x2 with a disturbance state, row per state).
#[derive(Debug, Clone, Serialize)]
pub struct ObserverReport {
    /// The gain `L`, one row per state, columns theta and alpha.
    #[serde(rename = "L")]
    pub l: Vec<Vec<f64>>,
    /// Observer poles `[re, im]` (eigenvalues of `A - L C`, or z-plane when discrete).
    pub poles: Vec<[f64; 2]>,
}

/// The PID analysis in the report.
#[derive(Debug, Clone, Serialize)]
pub struct PidReport {
    /// Proportional gain `Kp` [V/rad].
    #[serde(rename = "Kp")]
    pub kp: f64,
    /// Integral gain `Ki` [V/(rad s)].
    #[serde(rename = "Ki")]
    pub ki: f64,
    /// Derivative gain `Kd` [V s/rad].
    #[serde(rename = "Kd")]
    pub kd: f64,
    /// Derivative filter factor `N` (filter pole at `-N / Td`).
    #[serde(rename = "N")]
    pub n: f64,
    /// The first 0 dB crossing of the loop gain [rad/s].
    pub crossover_rad_s: f64,
    /// Phase margin at that crossing \[deg\].
    pub phase_margin_deg: f64,
    /// Every closed-loop pole `[re, im]` [1/s].
    pub closed_loop_poles: Vec<[f64; 2]>,
    /// The dominant closed-loop pair `[re, im]` [1/s].
    pub dominant_poles: Vec<[f64; 2]>,
}

/// The discrete (sampled) designs the runtime runs; poles in the z-plane, observer gains in
/// current form.
#[derive(Debug, Clone, Serialize)]
pub struct DiscreteReport {
    /// Sample time `Ts` \[s\] of the discretisation.
    pub ts: f64,
    /// Discrete LQR gain and its z-plane poles.
    pub lqr: GainReport,
    /// Discrete current-form Luenberger gain and its z-plane poles.
    pub luenberger: ObserverReport,
    /// Discrete current-form Kalman gain and its z-plane poles.
    pub kalman: ObserverReport,
    /// The offset-free filter, states `[theta, alpha, theta_dot, alpha_dot, d]`.
    pub kalman_offset_free: ObserverReport,
}

/// The whole JSON report.
#[derive(Debug, Clone, Serialize)]
pub struct DesignReport {
    /// The sign convention of every gain (`u = -K (x - x_ref)`).
    pub convention: &'static str,
    /// Poles of the model linearised upright `[re, im]` [1/s] (one unstable).
    pub open_loop_poles_up: Vec<[f64; 2]>,
    /// Continuous LQR (report section 8.1.2).
    pub lqr: GainReport,
    /// Extended LQR with integral action (report section 9.2).
    pub lqr_integral: GainReport,
    /// Pole placement (report section 8.1.1).
    pub place: GainReport,
    /// Extended pole placement (report section 9.1).
    pub place_integral: GainReport,
    /// Continuous Luenberger observer (report section 8.2.2).
    pub luenberger: ObserverReport,
    /// Continuous Kalman filter (report section 8.2.3).
    pub kalman: ObserverReport,
    /// The sampled designs the runtime runs.
    pub discrete: DiscreteReport,
    /// Analysis of the `[pid]` gains (report section 6).
    pub pid: PidReport,
    /// The PID designed for `[pid_spec]` by the Bode criterion, and its analysis.
    pub pid_design: PidReport,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_designs_compute_and_serialise() {
        let d = Designs::compute(&Params::default(), &DesignSpec::default()).unwrap();
        let v = serde_json::to_value(d.report()).unwrap();
        for key in ["lqr", "lqr_integral", "place", "place_integral"] {
            assert!(
                v[key]["K"].is_array() && v[key]["poles"].is_array(),
                "{key}"
            );
        }
        assert_eq!(v["lqr"]["K"].as_array().unwrap().len(), 4);
        assert_eq!(v["lqr_integral"]["K"].as_array().unwrap().len(), 5);
        assert_eq!(v["luenberger"]["L"].as_array().unwrap().len(), 4);
        assert_eq!(v["kalman"]["L"][0].as_array().unwrap().len(), 2);
        for key in [
            "Kp",
            "Ki",
            "Kd",
            "N",
            "crossover_rad_s",
            "phase_margin_deg",
            "closed_loop_poles",
        ] {
            assert!(!v["pid"][key].is_null(), "pid.{key}");
        }
        assert!((v["lqr"]["K"][1].as_f64().unwrap() - 18.5731).abs() < 1e-3);
        d.ekf().unwrap();
        assert_eq!(
            v["discrete"]["kalman_offset_free"]["L"]
                .as_array()
                .unwrap()
                .len(),
            5
        );
    }

    #[test]
    fn a_bad_design_names_itself() {
        let mut spec = DesignSpec::default();
        // Not a covariance (bypassing the file validation, which would catch it first).
        spec.kalman.q[0][0] = -1.0;
        let e = Designs::compute(&Params::default(), &spec).unwrap_err();
        assert_eq!(e.design, "kalman");
        assert!(e.to_string().starts_with("kalman: "), "{e}");
    }
}
