//! Energy-based swing-up (report section 10) that actually swings the model up, with an
//! arm-centring term that keeps the arm inside its travel.
//!
//! # Why the report's law fails on this rig, and what we do instead
//! The report designs `u = K (E - E_D) sign(alpha_dot cos alpha)` for the *arm acceleration*
//! (`theta_dd = u`) and then applies it as a voltage. On the QUBE the arm is light against the
//! pendulum (coupling `h / sqrt(J_tot J_pp) ~ 0.67`), so a voltage is far from an arm
//! acceleration: the arm swings +-30 deg at the pendulum frequency, the pendulum-only energy
//! `E` is no longer conserved over a swing (it reads ~1.2 `E_r` at the bottom and ~0.6 `E_r`
//! at 90 deg in simulation), and a law in volts stalls at `E ~ 0.6 E_r` whatever its gain
//! (tested: 3-8 V, 200-2000 V/J). With `K = 30` V/J the command at the bottom is at most
//! `30 E_r ~ 0.9 V`, below what the static friction and back-EMF eat.
//!
//! So we make the report's assumption true: an inner inverse-dynamics step computes the voltage
//! that produces a commanded arm acceleration `a` on the design model (eliminating `alpha_dd`
//! from the two Euler-Lagrange rows):
//! `V = [ (M11 - M12^2/J_pp) a + M12 r2 / J_pp - r1 ] / k_v`,
//! `r1 = -b_1 theta_dot - K_s theta - 2 J_pp s c theta_dot alpha_dot + h s alpha_dot^2`,
//! `r2 = -B_p alpha_dot - m_p g l_p s + J_pp s c theta_dot^2`.
//! With `theta_dd = a` the pendulum obeys
//! `J_pp alpha_dd = -h cos(alpha) a - m_p g l_p sin(alpha) + ...` and
//! `dE/dt = -h cos(alpha) alpha_dot a` (plus the small `theta_dot^2` and `B_p` terms): the
//! pendulum energy is a Lyapunov function again.
//!
//! # The law (outer loop, in arm acceleration)
//! `a = sat_{a_max}( k_E (E - E_r) sign(alpha_dot cos alpha) ) - w_c^2 theta - 2 zeta w_c theta_dot`,
//! then `V = sat_{v_limit}(inverse_dynamics(a))`, with `E = 1/2 J_pp alpha_dot^2 + m_p g l_p (1 -
//! cos alpha)` (zero hanging, `J_pp = m_p l_p^2 + J_p`) and `E_r = 2 m_p g l_p`.
//!
//! # Sign, in our convention
//! `dE/dt = -h cos(alpha) alpha_dot a`. With `E < E_r`, `k_E (E - E_r) < 0` and the energy term
//! has the sign of `-alpha_dot cos alpha`, so `dE/dt = h k_E (E_r - E) |alpha_dot cos alpha| >=
//! 0`: energy is pumped in below `E_r` and taken out above it. A positive model voltage
//! accelerates the arm positively (`QUBE_HARDWARE.md` 3.2), which is what the inverse dynamics
//! assumes; 4.5 there gives the same sign for Quanser's law in this convention. `sign(0)` is
//! taken as +1, so a pendulum at rest a few counts off zero gets a first kick.
//!
//! # Gain choice
//! * `a_max = 0.5 g / L_r` (a pivot acceleration of half a g, ~58 rad/s^2): Astrom and Furuta's
//!   analysis of this law shows the swing-up takes a few swings when the pivot acceleration is
//!   a fraction of g, and a single swing above 4/3 g. Half a g needs about 3-5 V on the QUBE,
//!   leaving margin to the 10 V clamp for the centring term and the back-EMF compensation, and
//!   keeps the arm excursion of each pumping half-swing (`~ a_max / w_p^2`) small.
//! * `k_E = a_max / (beta E_r)`, `beta = 0.2`: bang-bang (fastest pumping) until `E` is within
//!   20 % of `E_r`, then proportional, so the pendulum approaches the top slowly instead of
//!   going over it (smaller `beta` overshoots the top, larger stalls below it against the
//!   losses). In volts this is about `k_E J_eff / k_v` ~ 10^3 V/J near the bottom.
//! * Target `energy_ratio = 1.10` (aim 10 % above `E_r`): friction, back-EMF and the part of
//!   the energy that sits in the arm make the loop settle a few percent *below* its target
//!   (with the target at exactly `E_r` the pendulum circles at ~0.96 `E_r`, 20 deg short of the
//!   top, in simulation). Over the +-10 % corners of `m_p`, `J_p`, `B_r`: 1.05 stalls short of
//!   the top with +10 % `m_p`; 1.15 reaches its target with a light pendulum (-10 % `m_p`,
//!   +10 % `J_p`) and then passes the top at ~9 rad/s, faster than the catch window admits;
//!   1.10 is caught in every corner.
//! * Centring: the arm loop `theta_dd = -w_c^2 theta - 2 zeta w_c theta_dot` must be slower
//!   than the pendulum (`w_p = sqrt(m_p g l_p / J_pp)`, ~11 rad/s) or it cancels the pumping,
//!   but strong enough to pull the drift back: `w_c = w_p / 3`, `zeta = 0.7`.
//!
//! # Adapting the target to the plant (the default, `law = "adaptive"`)
//! No fixed `energy_ratio` suits every plant of a +-10 % spread: the loop settles below its
//! target by an amount that depends on the true pendulum mass, the motor constant, the
//! resistance and the input delay (a heavy pendulum on a weak motor stalls ~25 deg short of
//! the top at 1.10, a light one passes the top faster than the catch window admits at 1.20).
//! So the target learns from what the pendulum does, in the units the law measures (design
//! energy, from the estimate):
//! * a **turning point** in the upper half (`alpha_dot` changes sign with `|alpha_up| < 90
//!   deg`, i.e. the pendulum fell short by `|alpha_up|`) has the energy
//!   `E_obs = m_p g l_p (1 + cos alpha_up)`;
//! * a **pass over the top** (`alpha_up` changes sign) at rate `w` has
//!   `E_obs = E_r + 1/2 J_pp w^2`.
//!
//! Either event moves the target by `adapt_gain (E_r - E_obs)`, clamped to `[0.9, 1.6] E_r`:
//! the pendulum is steered to arrive at the top at rest. The observation is mostly geometric
//! (the turning angle), so it is right whatever the true parameters; the events are the
//! swings that were not caught, so the target stops moving once a swing is. The learned target
//! is kept across engagements (a swing-up after a fall starts from what this plant needed).
//! The adaptive law also **gates the energy term by the arm angle**: full below
//! `arm_gate_deg[0]` (45 deg), fading linearly to zero at `arm_gate_deg[1]` (90 deg), so that
//! an arm dragged out by a pendulum circling over the top is pulled back by the centring term
//! alone before it reaches the 120 deg trip.
//!
//! `law = "fixed"` is the law as first shipped: the constant `energy_ratio`, no arm gate.
//!
//! [`EnergySwingUpConfig::design`] computes these from [`Params`]; the tests in
//! `tests/scenario/swingup.rs` prove the result swings up, is caught within 5 s, balances
//! for 10 s with `|V| <= 10 V` and `|theta| <= 120 deg`, also with +-10 % error in `m_p`, `J_p`
//! and `B_r` between the design model and the simulated plant.

use super::{sat, ControlInput, Controller, Outcome};
use crate::settings::{KeyError, TableError};
use crate::types::alpha_up;
use qube_plant::{Model, Params, State};
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_PI_2;

/// Tuning of the energy swing-up. Build with [`EnergySwingUpConfig::design`] and adjust.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnergySwingUpConfig {
    /// Energy gain [rad/s^2 per J] (arm acceleration per joule of energy error).
    pub k_e: f64,
    /// Saturation of the energy term [rad/s^2].
    pub acc_max: f64,
    /// Arm-centring natural frequency [rad/s].
    pub w_c: f64,
    /// Arm-centring damping ratio.
    pub zeta_c: f64,
    /// Target energy as a multiple of the upright energy `E_r` (1.0 = exactly upright).
    pub energy_ratio: f64,
    /// Output saturation \[V\] (the safety layer clamps again at Vsat).
    pub v_limit: f64,
    /// How the energy target is chosen (see the module docs).
    #[serde(default)]
    pub law: EnergyLaw,
    /// Fraction of an observed energy miss corrected per event (`law = "adaptive"`).
    #[serde(default = "default_adapt_gain")]
    pub adapt_gain: f64,
    /// `|theta|` \[deg\] where the energy term starts to fade and where it is off
    /// (`law = "adaptive"`).
    #[serde(default = "default_arm_gate")]
    pub arm_gate_deg: [f64; 2],
}

fn default_arm_gate() -> [f64; 2] {
    DEFAULT_ARM_GATE_DEG
}

/// Which swing-up law.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnergyLaw {
    /// Start at `energy_ratio E_r` and learn the target from the pendulum's turning points
    /// and passes over the top; the energy term fades out as the arm nears its travel limit.
    #[default]
    Adaptive,
    /// The constant `energy_ratio E_r`, no arm gate (the law as first shipped).
    Fixed,
}

/// Arm angles \[deg\] between which the adaptive law fades its energy term out.
pub const DEFAULT_ARM_GATE_DEG: [f64; 2] = [45.0, 90.0];

fn default_adapt_gain() -> f64 {
    DEFAULT_ADAPT_GAIN
}

/// Fraction of an energy miss corrected per observed swing.
pub const DEFAULT_ADAPT_GAIN: f64 = 0.7;
/// Bounds of the adapted target as multiples of `E_r`.
pub const TARGET_RANGE: (f64, f64) = (0.9, 1.6);

/// Pivot acceleration of the energy term, as a fraction of g.
pub const DEFAULT_ACC_G: f64 = 0.5;
/// Width of the proportional band as a fraction of `E_r`.
pub const DEFAULT_BETA: f64 = 0.2;
/// Centring loop natural frequency as a fraction of the pendulum frequency.
pub const CENTRING_FREQ_RATIO: f64 = 1.0 / 3.0;
/// Centring loop damping ratio.
pub const CENTRING_ZETA: f64 = 0.7;
/// Target energy as a multiple of `E_r` (see the module docs).
pub const DEFAULT_ENERGY_RATIO: f64 = 1.10;

impl EnergySwingUpConfig {
    /// The gains derived in the module docs from the design parameters.
    pub fn design(p: &Params) -> Self {
        Self::design_with(
            p,
            DEFAULT_ACC_G,
            DEFAULT_BETA,
            CENTRING_FREQ_RATIO,
            CENTRING_ZETA,
        )
    }

    /// The same derivation with explicit design constants.
    pub fn design_with(p: &Params, acc_g: f64, beta: f64, freq_ratio: f64, zeta: f64) -> Self {
        let m = Model::new(p);
        let er = m.upright_energy();
        let wp = (m.gp / m.jpp).sqrt();
        let acc_max = acc_g * p.g / p.Lr;
        Self {
            k_e: acc_max / (beta * er),
            acc_max,
            w_c: freq_ratio * wp,
            zeta_c: zeta,
            energy_ratio: DEFAULT_ENERGY_RATIO,
            v_limit: p.Vsat,
            law: EnergyLaw::Adaptive,
            adapt_gain: DEFAULT_ADAPT_GAIN,
            arm_gate_deg: DEFAULT_ARM_GATE_DEG,
        }
    }

    /// All gains finite and non-negative, saturations positive.
    pub fn validate(&self) -> Result<(), TableError> {
        for (k, v) in [
            ("k_e", self.k_e),
            ("acc_max", self.acc_max),
            ("w_c", self.w_c),
            ("zeta_c", self.zeta_c),
            ("energy_ratio", self.energy_ratio),
            ("v_limit", self.v_limit),
            ("adapt_gain", self.adapt_gain),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(KeyError::new(
                    k,
                    format!(
                        "must be finite and >= 0, got {}",
                        qube_plant::limits::short(v)
                    ),
                )
                .into());
            }
        }
        if self.acc_max <= 0.0 || self.v_limit <= 0.0 || self.k_e <= 0.0 {
            return Err(TableError::Keys {
                keys: &["k_e", "acc_max", "v_limit"],
                problem: "must be > 0",
            });
        }
        let [g0, g1] = self.arm_gate_deg;
        if !(g0.is_finite() && g1.is_finite() && 0.0 <= g0 && g0 < g1) {
            return Err(KeyError::new(
                "arm_gate_deg",
                format!("must be [start, end] with 0 <= start < end, got [{g0}, {g1}]"),
            )
            .into());
        }
        if self.adapt_gain > 1.0 {
            return Err(KeyError::new(
                "adapt_gain",
                format!(
                    "must be in [0, 1] (the fraction of a miss corrected), got {}",
                    qube_plant::limits::short(self.adapt_gain)
                ),
            )
            .into());
        }
        Ok(())
    }
}

/// The energy swing-up controller.
#[derive(Debug, Clone)]
pub struct EnergySwingUp {
    cfg: EnergySwingUpConfig,
    model: Model,
    /// The energy target of the law [J].
    er: f64,
    /// The upright energy `E_r` of the design model [J].
    e_up: f64,
    /// `alpha_up` and `alpha_dot` of the previous update (None right after engaging).
    prev: Option<(f64, f64)>,
}

impl EnergySwingUp {
    /// `p` is the *design* model (it may differ from the simulated plant).
    pub fn new(cfg: EnergySwingUpConfig, p: &Params) -> Self {
        let model = Model::new(p);
        let e_up = model.upright_energy();
        Self {
            er: cfg.energy_ratio * e_up,
            cfg,
            model,
            e_up,
            prev: None,
        }
    }

    /// The current energy target as a multiple of `E_r`.
    pub fn target_ratio(&self) -> f64 {
        self.er / self.e_up
    }

    /// Learn the target from a turning point in the upper half or a pass over the top
    /// (module docs). Called once per update with the estimate.
    #[inline]
    fn adapt(&mut self, x: &State) {
        let au = alpha_up(x[1]);
        let ad = x[3];
        if let Some((au0, ad0)) = self.prev {
            let upper = au.abs() < FRAC_PI_2 && au0.abs() < FRAC_PI_2;
            let observed = if upper && au0 * au < 0.0 {
                // Over the top at |alpha_dot|.
                Some(self.e_up + 0.5 * self.model.jpp * ad * ad)
            } else if upper && ad0 * ad < 0.0 {
                // Turned back |alpha_up| short of the top.
                Some(self.model.gp * (1.0 + au.cos()))
            } else {
                None
            };
            if let Some(e_obs) = observed {
                let (lo, hi) = TARGET_RANGE;
                self.er = (self.er + self.cfg.adapt_gain * (self.e_up - e_obs))
                    .clamp(lo * self.e_up, hi * self.e_up);
            }
        }
        self.prev = Some((au, ad));
    }

    /// The law's gains and targets.
    pub fn config(&self) -> &EnergySwingUpConfig {
        &self.cfg
    }

    /// The pendulum energy the law sees.
    pub fn energy(&self, x: &State) -> f64 {
        self.model.pendulum_energy(x)
    }

    /// The commanded arm acceleration (outer loop).
    #[inline]
    pub fn acceleration(&self, x: &State) -> f64 {
        let e = self.model.pendulum_energy(x);
        let s = (x[3] * x[1].cos()).signum();
        let mut a_e = sat(self.cfg.k_e * (e - self.er) * s, self.cfg.acc_max);
        if self.cfg.law == EnergyLaw::Adaptive {
            let [g0, g1] = self.cfg.arm_gate_deg;
            let th = x[0].abs().to_degrees();
            a_e *= ((g1 - th) / (g1 - g0)).clamp(0.0, 1.0);
        }
        let wc = self.cfg.w_c;
        a_e - wc * wc * x[0] - 2.0 * self.cfg.zeta_c * wc * x[2]
    }

    /// The voltage that gives arm acceleration `a` on the design model (inner loop).
    #[inline]
    pub fn inverse_dynamics(&self, x: &State, a: f64) -> f64 {
        let m = &self.model;
        let (s, c) = x[1].sin_cos();
        let (td, ad) = (x[2], x[3]);
        let m11 = m.jtot + m.jpp * s * s;
        let m12 = m.h * c;
        let r1 = -m.b1 * td - m.ks * x[0] - 2.0 * m.jpp * s * c * td * ad + m.h * s * ad * ad;
        let r2 = -m.bp * ad - m.gp * s + m.jpp * s * c * td * td;
        ((m11 - m12 * m12 / m.jpp) * a + m12 * r2 / m.jpp - r1) / m.kv
    }

    /// The swing-up law: outer energy/centring loop, inner inverse dynamics, saturation.
    #[inline]
    pub fn law(&self, x: &State) -> f64 {
        sat(
            self.inverse_dynamics(x, self.acceleration(x)),
            self.cfg.v_limit,
        )
    }
}

impl Controller for EnergySwingUp {
    fn name(&self) -> &'static str {
        "energy"
    }
    fn engage(&mut self, _x: &State, _t: f64) {
        // The learned target stays: it is what this plant needs.
        self.prev = None;
    }
    fn update(&mut self, i: &ControlInput) -> Outcome {
        if self.cfg.law == EnergyLaw::Adaptive && i.x.iter().all(|v| v.is_finite()) {
            self.adapt(&i.x);
        }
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

    /// The inverse dynamics is exact on the design model: the model's theta_dd under the
    /// computed voltage equals the commanded acceleration.
    #[test]
    fn inverse_dynamics_gives_the_commanded_acceleration() {
        let p = Params::default();
        let c = EnergySwingUp::new(EnergySwingUpConfig::design(&p), &p);
        let m = Model::new(&p);
        for &(th, a, td, ad, acc) in &[
            (0.3, 1.0, 2.0, -3.0, 20.0),
            (-1.0, 2.5, -4.0, 6.0, -35.0),
            (0.0, 4.0, 0.0, 0.0, 5.0),
        ] {
            let x = Vector4::new(th, a, td, ad);
            let v = c.inverse_dynamics(&x, acc);
            let f = m.f(&x, v);
            assert!(
                (f[2] - acc).abs() < 1e-9 * acc.abs().max(1.0),
                "{} vs {acc}",
                f[2]
            );
        }
    }

    /// The energy term's sign pumps energy in below E_r and out above it (dE/dt from the
    /// model's accelerations, centring off, theta_dot = 0 so the neglected term vanishes).
    #[test]
    fn sign_pumps_energy_towards_er() {
        let p = Params::default();
        let mut cfg = EnergySwingUpConfig::design(&p);
        cfg.w_c = 0.0;
        let mut q = p;
        q.Bp = 0.0;
        let c = EnergySwingUp::new(cfg, &q);
        let m = Model::new(&q);
        for &(a, ad) in &[
            (0.3, 2.0),
            (-0.5, 3.0),
            (2.0, -4.0),
            (-2.5, -1.0),
            (1.0, 0.5),
            (4.0, 6.0),
        ] {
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
        let wp = (m.gp / m.jpp).sqrt();
        assert!(c.w_c < 0.5 * wp, "{} vs {wp}", c.w_c);
        assert!((c.k_e * DEFAULT_BETA * m.upright_energy() - c.acc_max).abs() < 1e-9);
    }
}
