//! Experiments that adapt to the unit (issue 19): the shipped SEM excitations are placed on
//! the report's pendulum resonance (2.4877 Hz) and chirp band; a unit whose pendulum is 10 %
//! heavier rings elsewhere, and a sine off its resonance barely excites `Bp`. A first short
//! experiment (any SEM excitation, e.g. the shipped chirp) gives the unit's parameters by the
//! SEM; [`resonances`] reads its lightly damped modes off the linearisation hanging down, and
//! [`plan`] places the next experiment's sine on the unit's own pendulum resonance, the chirp
//! band around it, and scales the amplitudes so that the unit's linear response stays within
//! the limits the shipped experiments reach on the report's plant.

use qube_plant::lti::{LinearModel, Output};
use qube_plant::{Model, Params};
use serde::Serialize;
use std::f64::consts::PI;

/// A lightly damped mode: natural frequency and damping ratio.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mode {
    /// Natural frequency [rad/s].
    pub omega_n: f64,
    /// Damping ratio.
    pub xi: f64,
    /// Damped frequency `omega_n sqrt(1 - xi^2)` [rad/s].
    pub omega_d: f64,
}

/// The modes of the plant hanging down: the pendulum's and the arm's on the cable spring.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Resonances {
    /// The pendulum's mode.
    pub pendulum: Mode,
    /// `None` when the arm's mode is overdamped (no cable spring to speak of).
    pub arm: Option<Mode>,
}

/// The complex pole pairs of the down linearisation: the one with the higher frequency is the
/// pendulum's, the other the arm's. `None` when the poles cannot be computed (non-finite
/// parameters) or no pair is complex.
pub fn resonances(p: &Params) -> Option<Resonances> {
    let lin = LinearModel::down(&Model::new(p));
    let mut modes: Vec<Mode> = lin
        .poles()
        .ok()?
        .into_iter()
        .filter(|s| s.im > 0.0)
        .map(|s| {
            let wn = s.norm();
            Mode {
                omega_n: wn,
                xi: -s.re / wn,
                omega_d: s.im,
            }
        })
        .collect();
    modes.sort_by(|a, b| a.omega_n.total_cmp(&b.omega_n));
    let pendulum = *modes.last()?;
    let arm = (modes.len() > 1).then(|| modes[0]);
    Some(Resonances { pendulum, arm })
}

/// Limits of the planned excitation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlanLimits {
    /// Largest sine / chirp amplitude \[V\] (the shipped: 1 V sine, 0.8 V chirp).
    pub v_sine: f64,
    /// Largest chirp amplitude \[V\].
    pub v_chirp: f64,
    /// Largest steady-state alpha amplitude of the linear model at the sine \[rad\].
    pub alpha_max: f64,
    /// Largest steady-state theta amplitude of the linear model at the sine \[rad\].
    pub theta_max: f64,
}

impl PlanLimits {
    /// What the shipped sine (1 V at the report's resonance) reaches on the report's plant:
    /// a unit that rings harder gets a smaller amplitude, none gets a larger response.
    pub fn shipped() -> Self {
        let p = Params::default();
        let w = resonances(&p)
            .expect("the report's plant has a pendulum mode")
            .pendulum
            .omega_d;
        let lin = LinearModel::down(&Model::new(&p));
        Self {
            v_sine: 1.0,
            v_chirp: 0.8,
            alpha_max: lin.freq_response(Output::Alpha, w).norm(),
            theta_max: lin.freq_response(Output::Theta, w).norm(),
        }
    }

    /// Check the limits (finite, positive; the message names the key).
    pub fn validate(&self) -> Result<(), PlanError> {
        for (k, v) in [
            ("v_sine", self.v_sine),
            ("v_chirp", self.v_chirp),
            ("alpha_max", self.alpha_max),
            ("theta_max", self.theta_max),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(PlanError::Limit { key: k, value: v });
            }
        }
        Ok(())
    }
}

/// Why no experiment can be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// A limit is not a finite positive number.
    #[error("{key} must be > 0, got {value}")]
    Limit {
        /// The limit's key.
        key: &'static str,
        /// Its value.
        value: f64,
    },
    /// The parameters have no lightly damped pendulum mode to place the sine on.
    #[error("the parameters have no lightly damped pendulum mode")]
    NoPendulumMode,
}

/// The next experiment, placed on the unit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExperimentPlan {
    /// The modes the plan is placed on.
    pub resonances: Resonances,
    /// Sine at the pendulum's damped resonance \[Hz\], its amplitude \[V\] and the predicted
    /// steady-state amplitudes of alpha and theta \[rad\].
    pub sine_hz: f64,
    /// Amplitude of the sine \[V\].
    pub sine_amplitude: f64,
    /// Predicted steady-state alpha amplitude at the sine \[rad\].
    pub alpha_amplitude: f64,
    /// Predicted steady-state theta amplitude at the sine \[rad\].
    pub theta_amplitude: f64,
    /// Chirp band \[Hz\] (the shipped 0.7-4 Hz scaled by the unit's pendulum frequency) and
    /// amplitude \[V\].
    pub chirp_f0_hz: f64,
    /// Upper end of the chirp band \[Hz\].
    pub chirp_f1_hz: f64,
    /// Amplitude of the chirp \[V\].
    pub chirp_amplitude: f64,
}

/// The shipped chirp band as fractions of the report's pendulum frequency (0.7 and 4 Hz
/// around 2.4877 Hz): from above the arm's resonance through the pendulum's.
const CHIRP_BAND: (f64, f64) = (0.7 / 2.487705, 4.0 / 2.487705);

/// Place the next experiment on the unit `p` (typically the SEM result of a first log).
pub fn plan(p: &Params, lim: &PlanLimits) -> Result<ExperimentPlan, PlanError> {
    lim.validate()?;
    let r = resonances(p).ok_or(PlanError::NoPendulumMode)?;
    let w = r.pendulum.omega_d;
    let lin = LinearModel::down(&Model::new(p));
    let (ga, gt) = (
        lin.freq_response(Output::Alpha, w).norm(),
        lin.freq_response(Output::Theta, w).norm(),
    );
    let a = lim.v_sine.min(lim.alpha_max / ga).min(lim.theta_max / gt);
    let f = w / (2.0 * PI);
    Ok(ExperimentPlan {
        resonances: r,
        sine_hz: f,
        sine_amplitude: a,
        alpha_amplitude: a * ga,
        theta_amplitude: a * gt,
        chirp_f0_hz: CHIRP_BAND.0 * f,
        chirp_f1_hz: CHIRP_BAND.1 * f,
        chirp_amplitude: lim.v_chirp * a / lim.v_sine,
    })
}

/// Which scenario to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanKind {
    /// The report's sine at the (unit's) resonance for 8 s, then a 0.5 V sawtooth, 20 s.
    SineSawtooth,
    /// A 20 s chirp over the unit's band.
    Chirp,
}

/// The scenario text of the planned experiment (the shipped files' structure, with the
/// unit's frequencies and amplitudes); `origin` is quoted in its header comment.
pub fn scenario_toml(plan: &ExperimentPlan, kind: PlanKind, origin: &str) -> String {
    let header = format!(
        "# Planned by `qube identify plan` from {origin}: the unit's pendulum resonance is\n\
         # {:.4} Hz (xi {:.4}); the linear model predicts alpha +-{:.3} rad, theta +-{:.3} rad at\n\
         # the sine. Run it, then `qube identify sem LOG`.\n",
        plan.sine_hz, plan.resonances.pendulum.xi, plan.alpha_amplitude, plan.theta_amplitude
    );
    let common = "duration_s = 20.0\n\n[plant.device]\nkind = \"sim\"\n\n[controller.estimator]\nkind = \"fd\"\n\n[supervisor]\nstart = \"track\"\nidle_s = 0.0\n";
    match kind {
        PlanKind::SineSawtooth => format!(
            "{header}name = \"ident_sine_sawtooth_planned\"\n\
             description = \"Open-loop sine at the unit's pendulum resonance, then a sawtooth (SEM, 2.3.6)\"\n\
             {common}\n[[controller.openloop.input]]\nkind = \"sine\"\namplitude = {:.4}\nfreq_hz = {:.7}\nuntil_s = 8.0\n\n\
             [[controller.openloop.input]]\nkind = \"sawtooth\"\namplitude = 0.5\nperiod_s = 4.0\nt0 = 8.0\n",
            plan.sine_amplitude, plan.sine_hz
        ),
        PlanKind::Chirp => format!(
            "{header}name = \"ident_chirp_planned\"\n\
             description = \"Open-loop chirp over the unit's band (SEM excitation, 2.3.6)\"\n\
             {common}\n[[controller.openloop.input]]\nkind = \"chirp\"\namplitude = {:.4}\nf0_hz = {:.4}\nf1_hz = {:.4}\nt0 = 0.0\nt1 = 20.0\n",
            plan.chirp_amplitude, plan.chirp_f0_hz, plan.chirp_f1_hz
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_report_plant_gets_the_shipped_experiment() {
        let p = plan(&Params::default(), &PlanLimits::shipped()).unwrap();
        // The shipped sine: 2.4877050 Hz at 1 V; the chirp 0.7-4 Hz at 0.8 V.
        assert!((p.sine_hz - 2.487705).abs() < 2e-3, "{p:?}");
        assert!((p.sine_amplitude - 1.0).abs() < 1e-9);
        assert!((p.chirp_f0_hz - 0.7).abs() < 1e-3 && (p.chirp_f1_hz - 4.0).abs() < 3e-3);
        assert!((p.chirp_amplitude - 0.8).abs() < 1e-9);
    }

    #[test]
    fn a_lighter_damped_unit_gets_its_own_resonance_and_a_smaller_sine() {
        let d = Params::default();
        let unit = Params {
            Jp: 1.2 * d.Jp,
            Bp: 0.8 * d.Bp,
            ..d
        };
        let p = plan(&unit, &PlanLimits::shipped()).unwrap();
        let r = resonances(&unit).unwrap();
        assert_eq!(p.sine_hz, r.pendulum.omega_d / (2.0 * PI));
        assert!(p.sine_hz < 2.45, "{p:?}");
        assert!(p.sine_amplitude < 1.0);
        let lim = PlanLimits::shipped();
        assert!(p.alpha_amplitude <= lim.alpha_max * (1.0 + 1e-12));
        let text = scenario_toml(&p, PlanKind::SineSawtooth, "test");
        assert!(
            text.contains(&format!("freq_hz = {:.7}", p.sine_hz)),
            "{text}"
        );
        assert!(PlanLimits { v_sine: 0.0, ..lim }.validate().is_err());
    }
}
