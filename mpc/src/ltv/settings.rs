//! Settings of the LTV-MPC: grid, weights, constraints, time budget, catch set. Built once,
//! validated by [`LtvSettings::validate`] (called by the controller's constructor).

use qube_plant::limits::OutOfRange;
use qube_plant::Method;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// A setting outside its documented range: the key, the value in short form and the allowed
/// range ([`OutOfRange`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LtvSettingsError {
    /// A setting is out of its range.
    #[error(transparent)]
    Invalid(#[from] OutOfRange),
}

/// How the stage Jacobians `A_k`, `B_k` of the QP are brought up to date each tick (TOML key
/// `jacobian_refresh`).
///
/// The defects `c_k = Phi(xbar_k, ubar_k) - xbar_{k+1}` are always exact (one RK4 forward step
/// per stage): they carry the nonlinearity, and with them a converged nominal satisfies the
/// model whatever the Jacobians. The Jacobians only shape the QP's step. Their exact RK4
/// sensitivities cost about three times a forward step, 50 times a tick, and most of an MPC
/// tick, while along the real-time iteration the nominal of a stage moves little from one
/// tick to the next (the shift moves the stage grid by a whole stage when `stage_ticks = 1`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum JacobianRefresh {
    /// The exact RK4 sensitivities of every stage at every tick: the plain real-time
    /// iteration (TOML `jacobian_refresh = "every_tick"`).
    EveryTick,
    /// A multi-level real-time iteration (TOML `jacobian_refresh = { shifted = { tol = 0.002,
    /// fresh_stages = 2 } }`, either key optional): each stage keeps the sensitivities of the
    /// stage it shifted from, with the continuous model Jacobians `df/dx`, `df/du` of the
    /// point they were computed at, and recomputes them only where the Jacobians at its new
    /// nominal point differ from those by more than `tol` in `ts max |df/dx - df/dx_lin|`,
    /// `ts max |df/du - df/du_lin|` (to first order in `ts`, the change of the entries of
    /// `A_k - I` and `B_k` per tick; a stage of longer integrator steps, `stage_steps`, keeps
    /// the same per-tick tolerance: measured, a tolerance per step refreshed a third more
    /// stages for no change in the catch). The first `fresh_stages` stages, the stage new at
    /// the horizon's end and a first stage shorter than the one it kept are always
    /// recomputed.
    Shifted {
        /// Tolerance on the change of the stage's Jacobians (see above), `[0, 1]`; 0 recomputes
        /// every stage whose point moved at all.
        #[serde(default = "JacobianRefresh::default_tol")]
        tol: f64,
        /// Stages at the start of the horizon always recomputed, `[0, 2000]`.
        #[serde(default = "JacobianRefresh::default_fresh_stages")]
        fresh_stages: usize,
    },
}

impl JacobianRefresh {
    fn default_tol() -> f64 {
        2e-3
    }
    fn default_fresh_stages() -> usize {
        2
    }
    /// The shifted refresh with its default tolerance and fresh stages.
    pub fn shifted() -> Self {
        JacobianRefresh::Shifted {
            tol: Self::default_tol(),
            fresh_stages: Self::default_fresh_stages(),
        }
    }
}

impl Default for JacobianRefresh {
    fn default() -> Self {
        Self::shifted()
    }
}

/// Settings of [`super::LtvMpc`].
///
/// Costs are written in continuous time (per second) and multiplied by the stage length, so the
/// same weights mean the same thing on the 2 ms and on a 10 ms grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LtvSettings {
    /// The loop's sample time (one tick) and the integrator step \[s\].
    pub ts: f64,
    /// Stage length in ticks: each stage lasts `stage_ticks * ts` with its input held. The
    /// stage grid stays fixed in time between its points: at a tick between two grid points
    /// the first stage is the rest of the current stage (fewer ticks), the others keep their
    /// times, so their nominal points, references and kept sensitivities carry over; the
    /// grid moves by a whole stage when the tick reaches its next point.
    pub stage_ticks: usize,
    /// Integrator steps over a full stage (a shorter first stage takes its share, rounded
    /// up). `None` (the default) takes one step per tick, the loop's own discretisation; with
    /// fewer, a step lasts `stage_ticks * ts / stage_steps`. The prediction's integration is
    /// the controller's choice: RK4 over 4 ms errs by far less than the +-10 % a real unit
    /// is off the model, and one step a stage halves the model evaluations of
    /// `stage_ticks = 2`.
    pub stage_steps: Option<usize>,
    /// Number of stages N.
    pub horizon: usize,
    /// Integrator of the prediction model (RK4 by default; its sensitivities are exact).
    pub integrator: Method,
    /// State weights on `[theta, alpha, theta_dot, alpha_dot]` error [1/s per unit^2].
    pub q: [f64; 4],
    /// Input weight on the deviation from the reference input [1/(s V^2)].
    pub r: f64,
    /// Scale on the DARE terminal cost (1 = the infinite-horizon LQR cost-to-go).
    pub terminal_scale: f64,
    /// Hard input bound |V| <= vsat \[V\].
    pub vsat: f64,
    /// Soft arm-angle bound |theta| <= theta_max \[rad\] (finite: the bound is the point).
    pub theta_max: f64,
    /// L1 weight of the theta-bound slack (per stage, per rad). It makes the penalty exact:
    /// larger than any multiplier of the bound, the soft solution equals the hard one whenever
    /// the hard problem is feasible, and the QP is feasible always.
    pub theta_l1: f64,
    /// Quadratic weight of the theta-bound slack. Zero by default: the L1 term alone is the
    /// exact penalty, and with both terms the native IPM was seen to stall (regression QP
    /// `mpc/tests/ltv_data/riccati_soft_l1_l2_stall.json`).
    pub theta_l2: f64,
    /// Share of the tick given to the QP solver, in (0, 1]. A solve that takes longer (or that
    /// the solver stops for its time limit) is reported as `Timeout`.
    pub budget_fraction: f64,
    /// Pass the previous solution (zero deviations, shifted multipliers) to the solver as its
    /// warm start. Off by default: interior-point methods gain little from it, and the native
    /// IPM was seen to stall on such a warm start during a swing-up catch (the captured QP is
    /// the regression test `mpc/tests/ltv_data/riccati_warm_stall.json`; cold it solves in 11
    /// iterations). The default chain's active set does not need it: its start (zero
    /// deviations, i.e. the nominal, which is the previous solution shifted) already carries
    /// the previous working set through the bounds `-vsat - ubar` that are exactly 0 where the
    /// nominal is saturated.
    pub warm_start: bool,
    /// Enforce the budget on the wall clock (and pass it to the solver as its time limit).
    /// `false` for simulations that do not run in real time (tests, campaigns), where the wall
    /// clock says nothing about the plant.
    pub realtime: bool,
    /// Catch set of the MPC: when the estimate's alpha is further than this from the reference
    /// (after branch alignment), the linearisation is not trusted and the tick falls back with
    /// `OutsideCatchSet` \[rad\]. `None` disables the check.
    pub max_alpha_error: Option<f64>,
    /// Same for theta \[rad\].
    pub max_theta_error: Option<f64>,
    /// Hysteresis of the reference-branch choice: the reference's alpha moves to another 2 pi
    /// branch only when the nominal is more than `pi + branch_hysteresis` away from it \[rad\].
    pub branch_hysteresis: f64,
    /// How the stage Jacobians are refreshed each tick ([`JacobianRefresh`]).
    pub jacobian_refresh: JacobianRefresh,
}

impl Default for LtvSettings {
    fn default() -> Self {
        Self {
            ts: 2e-3,
            stage_ticks: 1,
            stage_steps: None,
            horizon: 50,
            integrator: Method::Rk4,
            q: [10.0, 40.0, 0.05, 0.5],
            r: 0.1,
            terminal_scale: 1.0,
            vsat: 10.0,
            theta_max: 120f64.to_radians(),
            theta_l1: 100.0,
            theta_l2: 0.0,
            budget_fraction: 0.5,
            warm_start: false,
            realtime: true,
            max_alpha_error: Some(1.2),
            max_theta_error: None,
            branch_hysteresis: 0.3,
            jacobian_refresh: JacobianRefresh::default(),
        }
    }
}

impl LtvSettings {
    /// Stage length `stage_ticks * ts` \[s\].
    pub fn stage_len(&self) -> f64 {
        self.stage_ticks as f64 * self.ts
    }

    /// The integrator of a stage of `ticks` ticks: `(step length, steps)` (see
    /// [`Self::stage_steps`]).
    pub fn stage_integration(&self, ticks: usize) -> (f64, usize) {
        match self.stage_steps {
            None => (self.ts, ticks),
            Some(n) => {
                let steps = (ticks * n).div_ceil(self.stage_ticks).max(1);
                (ticks as f64 * self.ts / steps as f64, steps)
            }
        }
    }

    /// Prediction horizon in seconds (at a grid point; between two, the first stage is
    /// shorter).
    pub fn horizon_time(&self) -> f64 {
        self.horizon as f64 * self.stage_len()
    }

    /// The QP solver's time budget, `budget_fraction * ts`.
    pub fn budget(&self) -> Duration {
        Duration::from_secs_f64(self.budget_fraction * self.ts)
    }

    /// Check every key against its documented range ([`qube_plant::limits`]): voltages no
    /// higher than the driver applies, the arm bound within its travel, weights inside double
    /// precision's comfort, grid sizes that bound the QP's memory and work.
    pub fn validate(&self) -> Result<(), LtvSettingsError> {
        use qube_plant::limits::{common, plant, Limit};
        use std::f64::consts::PI;
        /// Stages of one QP: 2000 keep its matrices in the tens of MB.
        const HORIZON: Limit = Limit::closed(1.0, 2000.0).why("the QP would not fit a tick");
        const STAGE_TICKS: Limit = Limit::closed(1.0, 100.0).why("a stage longer than 100 ticks");
        const SCALE: Limit = Limit::closed(0.0, 1e6);
        const FRACTION: Limit = Limit::above(0.0, 1.0);
        const ALPHA_ERROR: Limit = Limit::above(0.0, 2.0 * PI).unit("rad");
        const HYSTERESIS: Limit = Limit::below(0.0, PI).unit("rad");
        plant::TS.check("ts", self.ts)?;
        STAGE_TICKS.check_int("stage_ticks", self.stage_ticks)?;
        HORIZON.check_int("horizon", self.horizon)?;
        if let Some(n) = self.stage_steps {
            const STEPS: Limit = Limit::closed(1.0, 100.0).why("more than 100 steps a stage");
            STEPS.check_int("stage_steps", n)?;
        }
        common::WEIGHT.check_each("q", &self.q)?;
        common::WEIGHT_POS.check("r", self.r)?;
        SCALE.check("terminal_scale", self.terminal_scale)?;
        common::VOLTAGE.check("vsat", self.vsat)?;
        common::THETA_RAD.check("theta_max", self.theta_max)?;
        common::WEIGHT.check("theta_l1", self.theta_l1)?;
        common::WEIGHT.check("theta_l2", self.theta_l2)?;
        if self.theta_l1 == 0.0 && self.theta_l2 == 0.0 {
            return Err(OutOfRange::new(
                "theta_l1",
                "0",
                "the theta bound needs a positive slack weight",
                "theta_l1 > 0 or theta_l2 > 0",
            )
            .into());
        }
        FRACTION.check("budget_fraction", self.budget_fraction)?;
        ALPHA_ERROR.check_opt("max_alpha_error", self.max_alpha_error)?;
        common::THETA_RAD.check_opt("max_theta_error", self.max_theta_error)?;
        HYSTERESIS.check("branch_hysteresis", self.branch_hysteresis)?;
        if let JacobianRefresh::Shifted { tol, fresh_stages } = self.jacobian_refresh {
            const TOL: Limit = Limit::closed(0.0, 1.0);
            const FRESH: Limit = Limit::closed(0.0, 2000.0).why("more stages than a horizon has");
            TOL.check("jacobian_refresh.shifted.tol", tol)?;
            FRESH.check_int("jacobian_refresh.shifted.fresh_stages", fresh_stages)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_budget_is_a_fraction_of_the_tick() {
        let s = LtvSettings::default();
        s.validate().unwrap();
        assert_eq!(s.budget(), Duration::from_micros(1000));
        assert!((s.horizon_time() - 0.1).abs() < 1e-12);
    }

    #[test]
    fn invalid_fields_are_named() {
        let s = LtvSettings {
            budget_fraction: 1.5,
            ..Default::default()
        };
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("budget_fraction"), "{e}");
        let s = LtvSettings {
            r: f64::NAN,
            ..Default::default()
        };
        assert!(s.validate().unwrap_err().to_string().starts_with("r = NaN"));
        let s = LtvSettings {
            stage_ticks: 0,
            ..Default::default()
        };
        assert!(s
            .validate()
            .unwrap_err()
            .to_string()
            .contains("stage_ticks"));
    }

    /// Issue 15: a voltage the driver cannot apply, an arm bound beyond its travel and an
    /// overflowing weight are refused, each with its key, short value and range.
    #[test]
    fn out_of_hardware_range_settings_are_refused() {
        for (s, want) in [
            (
                LtvSettings {
                    vsat: 1e9,
                    ..Default::default()
                },
                "vsat = 1e9: above the QUBE-Servo 2 driver's 15 V (allowed (0, 15] V)",
            ),
            (
                LtvSettings {
                    theta_max: 100.0,
                    ..Default::default()
                },
                "theta_max = 100: beyond the arm's half-turn travel (allowed (0, 3.141592653589793] rad)",
            ),
            (
                LtvSettings {
                    q: [1e308, 40.0, 0.05, 0.5],
                    ..Default::default()
                },
                "q[0] = 1e308: too large (allowed [0, 1e8])",
            ),
            (
                LtvSettings {
                    ts: 1e-300,
                    ..Default::default()
                },
                "ts = 1e-300: too small (allowed [0.0001, 0.1] s)",
            ),
        ] {
            assert_eq!(s.validate().unwrap_err().to_string(), want);
        }
    }

    /// One integrator step a tick unless `stage_steps` says otherwise; a shorter first stage
    /// takes its share of the steps, rounded up; the key is validated with its name.
    #[test]
    fn stage_integration_follows_stage_steps() {
        let s = LtvSettings {
            stage_ticks: 2,
            ..Default::default()
        };
        assert_eq!(s.stage_integration(2), (2e-3, 2));
        assert_eq!(s.stage_integration(1), (2e-3, 1));
        let one = LtvSettings {
            stage_steps: Some(1),
            ..s
        };
        assert_eq!(one.stage_integration(2), (4e-3, 1));
        assert_eq!(one.stage_integration(1), (2e-3, 1));
        let three = LtvSettings {
            stage_ticks: 5,
            stage_steps: Some(3),
            ..s
        };
        assert_eq!(three.stage_integration(5).1, 3);
        assert_eq!(three.stage_integration(2).1, 2);
        let bad = LtvSettings {
            stage_steps: Some(0),
            ..s
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.starts_with("stage_steps = 0"), "{e}");
    }

    /// The shifted refresh's keys are validated with their names.
    #[test]
    fn shifted_refresh_settings_are_validated() {
        let s = LtvSettings {
            jacobian_refresh: JacobianRefresh::Shifted {
                tol: -1.0,
                fresh_stages: 2,
            },
            ..LtvSettings::default()
        };
        let e = s.validate().unwrap_err().to_string();
        assert!(e.starts_with("jacobian_refresh.shifted.tol = -1"), "{e}");
        let s = LtvSettings {
            jacobian_refresh: JacobianRefresh::Shifted {
                tol: 1e-3,
                fresh_stages: 5000,
            },
            ..LtvSettings::default()
        };
        let e = s.validate().unwrap_err().to_string();
        assert!(
            e.starts_with("jacobian_refresh.shifted.fresh_stages = 5000"),
            "{e}"
        );
    }

    /// The TOML forms of the key: the exact linearisation by name, the shifted refresh with
    /// its defaults or its keys; an unknown form names the allowed ones.
    #[test]
    fn jacobian_refresh_reads_from_toml() {
        let read = |t: &str| toml::from_str::<LtvSettings>(t).map(|s| s.jacobian_refresh);
        assert_eq!(read("").unwrap(), JacobianRefresh::shifted());
        assert_eq!(
            read("jacobian_refresh = \"every_tick\"").unwrap(),
            JacobianRefresh::EveryTick
        );
        assert_eq!(
            read("jacobian_refresh = { shifted = {} }").unwrap(),
            JacobianRefresh::shifted()
        );
        assert_eq!(
            read("jacobian_refresh = { shifted = { tol = 0.01, fresh_stages = 4 } }").unwrap(),
            JacobianRefresh::Shifted {
                tol: 0.01,
                fresh_stages: 4
            }
        );
        let e = read("jacobian_refresh = \"sometimes\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("every_tick") && e.contains("shifted"), "{e}");
        let e = read("jacobian_refresh = { shifted = { tole = 1 } }")
            .unwrap_err()
            .to_string();
        assert!(e.contains("tole"), "{e}");
    }

    #[test]
    fn roundtrips_through_json() {
        let s = LtvSettings {
            horizon: 40,
            stage_ticks: 5,
            ..Default::default()
        };
        let j = serde_json::to_string(&s).unwrap();
        let back: LtvSettings = serde_json::from_str(&j).unwrap();
        assert_eq!(s, back);
    }
}
