//! A reference "true plant" that produces experiment records for tests and benches.
//!
//! It integrates the continuous nonlinear model (RK4 with `substeps` per sample, input held
//! over the sample, as the DAQ does) for one of the report's experimental rigs, with
//! optional static friction on theta, 2048-count encoder quantisation and Gaussian
//! measurement noise, seeded and deterministic. It is deliberately independent of the
//! identification code under test (different integrator, sub-sampled, with effects the
//! design model lacks), so a method that recovers the parameters from it is tested against
//! an independent derivation, not against itself.

use super::Record;
use qube_plant::{Model, Params, State};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;

/// Encoder resolution \[rad\]: 2048 counts per revolution.
pub const ENCODER_RES: f64 = 2.0 * PI / 2048.0;

/// Which mechanical configuration the experiment runs on (report 2.3.1-2.3.6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rig {
    /// The whole pendulum, free (2.3.1, 2.3.2, 2.3.6, validation).
    Full,
    /// The arm held at theta = 0, the pendulum swings freely (2.3.4).
    ArmHeld,
    /// The pendulum held to the arm (rubber band, alpha = 0): one rigid body of inertia
    /// `Jtot` with the cable spring (2.3.5).
    PendulumHeld,
    /// Motor and hub only, arm removed: inertia `jmh`, no cable spring (2.3.3).
    MotorOnly {
        /// Motor and hub inertia [kg m^2].
        jmh: f64,
    },
}

/// Settings of a synthetic experiment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthSettings {
    /// Which rig configuration.
    pub rig: Rig,
    /// Sample time \[s\].
    pub ts: f64,
    /// RK4 substeps per sample.
    pub substeps: usize,
    /// Number of samples.
    pub n: usize,
    /// Initial state `[theta, alpha, theta_dot, alpha_dot]`.
    pub x0: [f64; 4],
    /// Static friction `p.tau_s` on theta (stick when slower than 1e-3 rad/s and the other
    /// torques are below `tau_s`; Coulomb `tau_s` when sliding).
    pub static_friction: bool,
    /// Quantise theta and alpha to encoder counts.
    pub quantise: bool,
    /// Standard deviation of white measurement noise on theta and alpha, added before
    /// quantisation \[rad\].
    pub noise_std: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for SynthSettings {
    fn default() -> Self {
        Self {
            rig: Rig::Full,
            ts: 2e-3,
            substeps: 10,
            n: 10_000,
            x0: [0.0; 4],
            static_friction: false,
            quantise: true,
            noise_std: 0.0,
            seed: 1,
        }
    }
}

/// A synthetic record and the true (unquantised, noise-free) states at the sample times.
#[derive(Debug, Clone)]
pub struct Synth {
    /// The record (quantised and noisy as configured).
    pub record: Record,
    /// The true states at the sample times.
    pub truth: Vec<State>,
}

const STICK_V: f64 = 1e-3;

struct Plant {
    m: Model,
    rig: Rig,
    tau_s: f64,
}

impl Plant {
    /// Accelerations without friction and the theta-acceleration per unit friction torque.
    fn accel(&self, x: &State, v: f64, tau: f64) -> (f64, f64) {
        let m = &self.m;
        match self.rig {
            Rig::Full => {
                let a = m.accel_with_torque(x, v, tau);
                (a[0], a[1])
            }
            Rig::ArmHeld => (0.0, (-m.bp * x[3] - m.gp * x[1].sin()) / m.jpp),
            Rig::PendulumHeld => ((m.kv * v - m.b1 * x[2] - m.ks * x[0] + tau) / m.jtot, 0.0),
            Rig::MotorOnly { jmh } => ((m.kv * v - m.b1 * x[2] + tau) / jmh, 0.0),
        }
    }

    /// The friction torque and whether theta sticks.
    fn friction(&self, x: &State, v: f64) -> (f64, bool) {
        if self.tau_s <= 0.0 || matches!(self.rig, Rig::ArmHeld) {
            return (0.0, false);
        }
        if x[2].abs() > STICK_V {
            return (-self.tau_s * x[2].signum(), false);
        }
        let a0 = self.accel(x, v, 0.0).0;
        let per = self.accel(x, v, 1.0).0 - a0;
        let req = -a0 / per;
        if req.abs() <= self.tau_s {
            (req, true)
        } else {
            (self.tau_s * req.signum(), false)
        }
    }

    fn f(&self, x: &State, v: f64) -> State {
        let (tau, _) = self.friction(x, v);
        let (a0, a1) = self.accel(x, v, tau);
        State::new(x[2], x[3], a0, a1)
    }
}

/// Run the experiment with input `u(t)` (sampled at the sample times and held; saturated at
/// `p.Vsat`).
pub fn synthesize(p: &Params, u: impl Fn(f64) -> f64, s: &SynthSettings) -> Synth {
    let plant = Plant {
        m: Model::new(p),
        rig: s.rig,
        tau_s: if s.static_friction { p.tau_s } else { 0.0 },
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s.seed);
    let noise = Normal::new(0.0, s.noise_std.max(0.0)).expect("finite std");
    let h = s.ts / s.substeps as f64;
    let mut x = State::from(s.x0);
    let mut rec = Record {
        t: Vec::with_capacity(s.n),
        v: Vec::with_capacity(s.n),
        theta: Vec::with_capacity(s.n),
        alpha: Vec::with_capacity(s.n),
    };
    let mut truth = Vec::with_capacity(s.n);
    let meas = |a: f64, rng: &mut rand_chacha::ChaCha8Rng| {
        let y = if s.noise_std > 0.0 {
            a + noise.sample(rng)
        } else {
            a
        };
        if s.quantise {
            (y / ENCODER_RES).round() * ENCODER_RES
        } else {
            y
        }
    };
    for k in 0..s.n {
        let t = k as f64 * s.ts;
        let v = u(t).clamp(-p.Vsat, p.Vsat);
        rec.t.push(t);
        rec.v.push(v);
        rec.theta.push(meas(x[0], &mut rng));
        rec.alpha.push(meas(x[1], &mut rng));
        truth.push(x);
        for _ in 0..s.substeps {
            let k1 = plant.f(&x, v);
            let k2 = plant.f(&(x + k1 * (0.5 * h)), v);
            let k3 = plant.f(&(x + k2 * (0.5 * h)), v);
            let k4 = plant.f(&(x + k3 * h), v);
            x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
            if plant.friction(&x, v).1 {
                x[2] = 0.0;
            }
            if matches!(s.rig, Rig::ArmHeld) {
                x[0] = 0.0;
                x[2] = 0.0;
            }
            if matches!(s.rig, Rig::PendulumHeld | Rig::MotorOnly { .. }) {
                x[1] = 0.0;
                x[3] = 0.0;
            }
        }
    }
    Synth { record: rec, truth }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pendulum_held_step_matches_closed_form_second_order() {
        // Jtot th'' + b1 th' + Ks th = kv V: closed-form underdamped step response.
        let p = Params::default();
        let m = Model::new(&p);
        let s = SynthSettings {
            rig: Rig::PendulumHeld,
            n: 2000,
            quantise: false,
            ..Default::default()
        };
        let out = synthesize(&p, |_| 0.5, &s);
        let wn = (m.ks / m.jtot).sqrt();
        let xi = m.b1 / (2.0 * (m.ks * m.jtot).sqrt());
        let wd = wn * (1.0 - xi * xi).sqrt();
        let ss = m.kv * 0.5 / m.ks;
        for (k, x) in out.truth.iter().enumerate().step_by(97) {
            let t = k as f64 * s.ts;
            let y = ss
                * (1.0 - (-xi * wn * t).exp() * ((wd * t).cos() + xi * wn / wd * (wd * t).sin()));
            assert!((x[0] - y).abs() < 1e-9, "{t}: {} vs {y}", x[0]);
        }
    }

    #[test]
    fn static_friction_holds_below_breakaway() {
        let p = Params::default();
        let s = SynthSettings {
            static_friction: true,
            n: 1000,
            quantise: false,
            ..Default::default()
        };
        // 0.9 of the breakaway voltage: the arm must not move at all.
        let vb = p.tau_s * p.Rm / p.Km;
        let out = synthesize(&p, |_| 0.9 * vb, &s);
        assert!(out.truth.iter().all(|x| x[0].abs() < 1e-12));
        let out = synthesize(&p, |_| 1.2 * vb, &s);
        assert!(out.truth.last().unwrap()[0] > 1e-3);
    }
}
