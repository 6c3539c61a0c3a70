//! Energy-based swing-up (report section 10) that actually swings the model up, with an
//! arm-centring term that keeps the arm inside its travel.
//!
//! # The law
//! `V = sat_Vmax( k_E (E - E_r) sign(alpha_dot cos alpha)  -  k_th theta  -  k_thd theta_dot )`
//! with the pendulum energy `E = 1/2 J_pp alpha_dot^2 + m_p g l_p (1 - cos alpha)` (zero
//! hanging, `J_pp = m_p l_p^2 + J_p`) and `E_r = 2 m_p g l_p` (upright at rest).
//!
//! # Sign, in our convention
//! From the pendulum equation `J_pp alpha_dd + h cos(alpha) theta_dd = -m_p g l_p sin(alpha) - B_p
//! alpha_dot` (`h = m_p l_p L_r`, the `theta_dot^2` term neglected as in the report),
//! `dE/dt = -h cos(alpha) alpha_dot theta_dd - B_p alpha_dot^2`. A positive model voltage
//! accelerates the arm positively (`theta_dd = b_th V`, `b_th > 0`), so
//! `dE/dt = -h b_th cos(alpha) alpha_dot V`. With `E < E_r`, `k_E (E - E_r) < 0` and
//! `V = k_E (E - E_r) sign(alpha_dot cos alpha)` has the sign of `-alpha_dot cos alpha`:
//! `dE/dt = h b_th k_E (E_r - E) |alpha_dot cos alpha| >= 0`. Energy is pumped in below
//! `E_r` and taken out above it; `QUBE_HARDWARE.md` 4.5 gives the same sign for Quanser's law
//! in this convention. `sign(0)` is taken as +1 so a pendulum at rest a few counts off zero
//! gets a first kick.
//!
//! # Why the report's K = 30 cannot work, and the gain choice
//! Read as volts per joule, `K = 30` commands at most `30 E_r ~ 0.9 V` at the bottom, and in
//! the proportional band the energy error decays at the rate `h b_th K |alpha_dot cos alpha|`,
//! which at `K = 30` is far below the losses (viscous `B_r`, back-EMF and the static friction
//! of about `tau_s / k_v ~ 0.2 V`) once the swing is large. Read as m/s^2 per joule (Quanser's
//! units), it is the ke of the workbook that "did not swing up" in the simulations of
//! `QUBE_HARDWARE.md` 4.5. So we choose the gains from the model instead:
//!
//! * `V_max` (default 6 V): the largest pumping voltage, leaving `Vsat - V_max` for the
//!   centring term before the 10 V clamp.
//! * `k_E = V_max / (beta E_r)` with `beta = 0.2`: the law is bang-bang (fastest pumping, the
//!   energy grows by roughly `h b_th V_max` times the average `|alpha_dot cos alpha|`) until
//!   `E` is within 20 % of `E_r`, then proportional so the pendulum arrives at the top slowly
//!   instead of overshooting it. Smaller `beta` overshoots the top, larger `beta` stalls
//!   below it against the losses.
//! * The centring PD. The pumping is an almost-square voltage at the pendulum frequency
//!   `w_p = sqrt(m_p g l_p / J_pp)`, so the centring loop must be slower than `w_p` (otherwise it
//!   cancels the pumping) but fast enough to pull back the drift the asymmetric pumping
//!   creates. The arm loop `J_eff s^2 + (b_1 + k_v k_thd) s + (K_s + k_v k_th)` is designed
//!   for a natural frequency `w_c = w_p / 3` and damping `zeta = 0.7`:
//!   `k_th = (J_eff w_c^2 - K_s) / k_v` (at least 0), `k_thd = (2 zeta w_c J_eff - b_1) / k_v`
//!   (at least 0), with `J_eff = J_tot - h^2 / J_pp` the arm inertia with the pendulum free.
//!
//! [`EnergySwingUpConfig::design`] computes these from [`Params`]; the tests in
//! `tests/scenario_swingup.rs` prove the result swings up, is caught within 5 s, balances
//! for 10 s with `|V| <= 10 V` and `|theta| <= 120 deg`, also with +-10 % error in `m_p`, `J_p`
//! and `B_r` between the design model and the simulated plant.

use super::{sat, ControlInput, Controller, Outcome};
use qube_plant::{Model, Params, State};
use serde::{Deserialize, Serialize};

/// Tuning of the energy swing-up. Build with [`EnergySwingUpConfig::design`] and adjust.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnergySwingUpConfig {
    /// Energy gain [V/J].
    pub k_e: f64,
    /// Saturation of the energy term [V].
    pub v_max: f64,
    /// Arm-centring proportional gain [V/rad].
    pub k_theta: f64,
    /// Arm-centring derivative gain [V s/rad].
    pub k_theta_dot: f64,
    /// Target energy as a multiple of the upright energy `E_r` (1.0 = exactly upright).
    pub energy_ratio: f64,
    /// Total output saturation [V] (the safety layer clamps again at Vsat).
    pub v_limit: f64,
}

/// Design constants of [`EnergySwingUpConfig::design`] (see the module docs).
pub const DEFAULT_V_MAX: f64 = 6.0;
/// Width of the proportional band as a fraction of `E_r`.
pub const DEFAULT_BETA: f64 = 0.2;
/// Centring loop natural frequency as a fraction of the pendulum frequency.
pub const CENTRING_FREQ_RATIO: f64 = 1.0 / 3.0;
/// Centring loop damping ratio.
pub const CENTRING_ZETA: f64 = 0.7;

impl EnergySwingUpConfig {
    /// The gains derived in the module docs from the design parameters.
    pub fn design(p: &Params) -> Self {
        Self::design_with(
            p,
            DEFAULT_V_MAX,
            DEFAULT_BETA,
            CENTRING_FREQ_RATIO,
            CENTRING_ZETA,
        )
    }

    /// The same derivation with explicit design constants.
    pub fn design_with(p: &Params, v_max: f64, beta: f64, freq_ratio: f64, zeta: f64) -> Self {
        let m = Model::new(p);
        let er = m.upright_energy();
        let wp = (m.gp / m.jpp).sqrt();
        let wc = freq_ratio * wp;
        let j_eff = m.jtot - m.h * m.h / m.jpp;
        let k_theta = ((j_eff * wc * wc - m.ks) / m.kv).max(0.0);
        let k_theta_dot = ((2.0 * zeta * wc * j_eff - m.b1) / m.kv).max(0.0);
        Self {
            k_e: v_max / (beta * er),
            v_max,
            k_theta,
            k_theta_dot,
            energy_ratio: 1.0,
            v_limit: p.Vsat,
        }
    }

    /// All gains finite and non-negative, saturations positive.
    pub fn validate(&self) -> Result<(), String> {
        for (k, v) in [
            ("k_e", self.k_e),
            ("v_max", self.v_max),
            ("k_theta", self.k_theta),
            ("k_theta_dot", self.k_theta_dot),
            ("energy_ratio", self.energy_ratio),
            ("v_limit", self.v_limit),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("key `{k}`: must be finite and >= 0, got {v}"));
            }
        }
        if self.v_max <= 0.0 || self.v_limit <= 0.0 || self.k_e <= 0.0 {
            return Err("keys `k_e`, `v_max`, `v_limit`: must be > 0".into());
        }
        Ok(())
    }
}

/// The energy swing-up controller.
#[derive(Debug, Clone)]
pub struct EnergySwingUp {
    cfg: EnergySwingUpConfig,
    model: Model,
    er: f64,
}

impl EnergySwingUp {
    /// `p` is the *design* model (it may differ from the simulated plant).
    pub fn new(cfg: EnergySwingUpConfig, p: &Params) -> Self {
        let model = Model::new(p);
        let er = cfg.energy_ratio * model.upright_energy();
        Self { cfg, model, er }
    }

    pub fn config(&self) -> &EnergySwingUpConfig {
        &self.cfg
    }

    /// The pendulum energy the law sees.
    pub fn energy(&self, x: &State) -> f64 {
        self.model.pendulum_energy(x)
    }

    /// The swing-up law.
    #[inline]
    pub fn law(&self, x: &State) -> f64 {
        let e = self.model.pendulum_energy(x);
        let s = (x[3] * x[1].cos()).signum();
        let v_e = sat(self.cfg.k_e * (e - self.er) * s, self.cfg.v_max);
        sat(
            v_e - self.cfg.k_theta * x[0] - self.cfg.k_theta_dot * x[2],
            self.cfg.v_limit,
        )
    }
}

impl Controller for EnergySwingUp {
    fn name(&self) -> &'static str {
        "energy"
    }
    fn engage(&mut self, _x: &State, _t: f64) {}
    fn update(&mut self, i: &ControlInput) -> Outcome {
        let u = self.law(&i.x);
        if u.is_finite() {
            Outcome::Command(u)
        } else {
            Outcome::Failed("non-finite swing-up output")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;

    /// The law's sign pumps energy in below E_r and out above it, on the model itself:
    /// dE/dt from the model's accelerations has the predicted sign at arbitrary states.
    #[test]
    fn sign_pumps_energy_towards_er() {
        let p = Params::default();
        let mut cfg = EnergySwingUpConfig::design(&p);
        cfg.k_theta = 0.0;
        cfg.k_theta_dot = 0.0;
        let c = EnergySwingUp::new(cfg, &p);
        let mut q = p;
        q.Bp = 0.0;
        let m = Model::new(&q);
        for &(a, ad) in &[
            (0.3, 2.0),
            (-0.5, 3.0),
            (2.0, -4.0),
            (-2.5, -1.0),
            (1.0, 0.5),
            (4.0, 6.0),
        ] {
            // theta_dot = 0 so the neglected theta_dot^2 term vanishes.
            let x = Vector4::new(0.0, a, 0.0, ad);
            let u = c.law(&x);
            let fx = m.f(&x, u);
            let de = m.jpp * ad * fx[3] + m.gp * a.sin() * ad;
            let below = m.pendulum_energy(&x) < m.upright_energy();
            assert!(
                if below { de > 0.0 } else { de < 0.0 },
                "a={a} ad={ad} u={u} dE={de}"
            );
        }
    }

    #[test]
    fn design_is_finite_and_centring_is_slower_than_the_pendulum() {
        let p = Params::default();
        let c = EnergySwingUpConfig::design(&p);
        c.validate().unwrap();
        let m = Model::new(&p);
        let j_eff = m.jtot - m.h * m.h / m.jpp;
        let wn = ((m.ks + m.kv * c.k_theta) / j_eff).sqrt();
        let wp = (m.gp / m.jpp).sqrt();
        assert!(wn < 0.5 * wp, "{wn} vs {wp}");
        assert!((c.k_e * DEFAULT_BETA * m.upright_energy() - c.v_max).abs() < 1e-12);
    }
}
