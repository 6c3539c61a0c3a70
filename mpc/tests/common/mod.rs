//! Shared fixture of the LTV-MPC tests: a "true" plant (mismatched parameters, the report's
//! static friction, 2048-count encoders, 10 V amplifier), a filtered-derivative estimator, and
//! an FHOCP-like swing-up reference.
//!
//! The plant simulator of `qube_plant::sim` and the FHOCP trajectory of `qube_ocp::fhocp` had not
//! landed when these tests were written, so the fixture carries a small simulator of its own
//! and generates the reference with an energy swing-up plus LQR catch on the *design* model,
//! resimulated at 2 ms (the same kind of data as the FHOCP output: `t`, `x`, `u`).
#![allow(dead_code)]

use nalgebra::{RowVector4, Vector4};
use qube_mpc::ltv::{dare, BudgetedSolver, LtvMpc, TickOutcome};
use qube_plant::integrate::{step, steps_sens};
use qube_plant::{Method, Model, Params, State};
use std::f64::consts::{PI, TAU};

pub const TS: f64 = 2e-3;

/// Wrap to (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let w = a - TAU * ((a + PI) / TAU).floor();
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// Distance of alpha from the nearest upright.
pub fn upright_err(alpha: f64) -> f64 {
    wrap(alpha - PI)
}

/// The design parameters with mp, Jp, Br, Ks scaled by `1 + s_i` (s = +-0.1).
pub fn mismatched(s: [f64; 4]) -> Params {
    let mut p = Params::default();
    p.mp *= 1.0 + s[0];
    p.Jp *= 1.0 + s[1];
    p.Br *= 1.0 + s[2];
    p.Ks *= 1.0 + s[3];
    p
}

/// The "true" plant: nonlinear model, static (Coulomb) friction on theta smoothed over
/// 0.02 rad/s, 10 V amplifier, RK4 with 4 substeps per tick.
pub struct Plant {
    pub model: Model,
    pub tau_s: f64,
    pub x: State,
    pub vsat: f64,
}

impl Plant {
    pub fn new(p: &Params, x0: State) -> Self {
        Self {
            model: Model::new(p),
            tau_s: p.tau_s,
            x: x0,
            vsat: p.Vsat,
        }
    }

    pub fn step(&mut self, u: f64) {
        let u = u.clamp(-self.vsat, self.vsat);
        let h = TS / 4.0;
        for _ in 0..4 {
            let f = |x: &State| {
                self.model
                    .f_with_torque(x, u, -self.tau_s * (x[2] / 0.02).tanh())
            };
            let x = self.x;
            let k1 = f(&x);
            let k2 = f(&(x + k1 * (0.5 * h)));
            let k3 = f(&(x + k2 * (0.5 * h)));
            let k4 = f(&(x + k3 * h));
            self.x = x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
        }
    }

    /// Encoder readings: 2048 counts per revolution on each angle.
    pub fn encoders(&self) -> (f64, f64) {
        let q = TAU / 2048.0;
        ((self.x[0] / q).round() * q, (self.x[1] / q).round() * q)
    }
}

/// Filtered-derivative estimator (report 8.2.1): angles from the encoders, velocities from
/// their difference through a first-order low-pass at 100 Hz.
pub struct Estimator {
    prev: Option<(f64, f64)>,
    v: (f64, f64),
    a: f64,
}

impl Estimator {
    pub fn new() -> Self {
        let tau = 1.0 / (TAU * 100.0);
        Self {
            prev: None,
            v: (0.0, 0.0),
            a: TS / (tau + TS),
        }
    }

    pub fn update(&mut self, th: f64, al: f64) -> State {
        if let Some((pt, pa)) = self.prev {
            self.v.0 += self.a * ((th - pt) / TS - self.v.0);
            self.v.1 += self.a * ((al - pa) / TS - self.v.1);
        }
        self.prev = Some((th, al));
        Vector4::new(th, al, self.v.0, self.v.1)
    }
}

/// Discrete LQR at the upright on the 2 ms grid with the report's weights
/// Q = diag(1/45, 0.5, 0.01, 1/3), R = 1 (used by the reference generator and as the catch
/// stabiliser). `u = -K (x - x_ref)`.
pub fn upright_lqr(model: &Model) -> RowVector4<f64> {
    let s = steps_sens(
        model,
        Method::Rk4,
        &Vector4::new(0.0, PI, 0.0, 0.0),
        0.0,
        TS,
        1,
    );
    let q = nalgebra::Matrix4::from_diagonal(&Vector4::new(1.0 / 45.0, 0.5, 0.01, 1.0 / 3.0)) * TS;
    dare(&s.a, &s.b, &q, TS).unwrap().k
}

/// LQR input toward the upright nearest `x` at `theta_ref`.
pub fn lqr_input(k: &RowVector4<f64>, x: &State, theta_ref: f64, vsat: f64) -> f64 {
    let e = Vector4::new(x[0] - theta_ref, upright_err(x[1]), x[2], x[3]);
    (-(k * e)[0]).clamp(-vsat, vsat)
}

/// An FHOCP-like swing-up reference on the design model: energy pumping
/// `V = -ke (E_up - E) sign(alpha_dot cos alpha)` (report section 10, in volts, with an arm
/// centring term), LQR once within 20 deg of upright, then balance. Samples every 2 ms.
pub struct SwingRef {
    pub t: Vec<f64>,
    pub x: Vec<State>,
    pub u: Vec<f64>,
    /// Time the LQR took over.
    pub t_catch: f64,
}

/// The default reference: pumping below 8 V (2 V left for the MPC's corrections), caught
/// after about 0.85 s with the arm within 50 deg.
pub fn swing_up_reference(duration: f64) -> SwingRef {
    swing_up_reference_with(duration, 8.0, 60.0, 80.0)
}

pub fn swing_up_reference_with(duration: f64, vmax: f64, ke: f64, kc: f64) -> SwingRef {
    let p = Params::default();
    let m = Model::new(&p);
    let k = upright_lqr(&m);
    let e_up = m.upright_energy();
    let n = (duration / TS).round() as usize;
    let mut x = Vector4::new(0.0, 0.0, 0.0, 0.0);
    let (mut t, mut xs, mut us) = (Vec::new(), Vec::new(), Vec::new());
    let mut caught: Option<f64> = None;
    for i in 0..=n {
        let ti = i as f64 * TS;
        if caught.is_none() && upright_err(x[1]).abs() < 20f64.to_radians() {
            caught = Some(ti);
        }
        let u = if caught.is_some() {
            lqr_input(&k, &x, 0.0, vmax)
        } else {
            // Report section 10: command the arm acceleration
            // a = ke (E_up - E)/E_up * (-sign(alpha_dot cos alpha)) (which raises the pendulum
            // energy, dE/dt = -h cos(alpha) alpha_dot a), plus arm centring, and realise it with
            // the voltage that gives that theta_ddot in the design model.
            let e = m.pendulum_energy(&x);
            let s = (x[3] * x[1].cos()).signum();
            let a = (-ke * 20.0 * (e_up - e) / e_up * s).clamp(-ke, ke)
                - kc * x[0]
                - 0.5 * kc.sqrt() * x[2];
            let f0 = m.f(&x, 0.0)[2];
            let g = m.f(&x, 1.0)[2] - f0;
            ((a - f0) / g).clamp(-vmax, vmax)
        };
        t.push(ti);
        xs.push(x);
        us.push(u);
        x = step(&m, Method::Rk4, &x, u, TS);
    }
    SwingRef {
        t,
        x: xs,
        u: us,
        t_catch: caught.unwrap_or(f64::INFINITY),
    }
}

/// What a closed-loop run measured.
#[derive(Debug, Clone, Default)]
pub struct RunStats {
    pub max_v: f64,
    pub max_theta: f64,
    /// Largest |alpha - upright| over the final `tail` seconds.
    pub tail_alpha_err: f64,
    pub solved: usize,
    pub fallbacks: usize,
    pub first_fallback: Option<(usize, String)>,
    /// The artefact of the first failed tick.
    pub first_artefact: Option<qube_mpc::ltv::QpArtefact>,
    pub final_x: State,
    pub inputs: Vec<f64>,
    pub alphas: Vec<f64>,
}

impl RunStats {
    /// Count a tick's outcome; the MPC's input when it solved, `None` on a fallback (the
    /// first one is recorded with the MPC's artefact).
    pub fn tally<S: BudgetedSolver>(
        &mut self,
        tick: usize,
        o: TickOutcome,
        mpc: &LtvMpc<S>,
    ) -> Option<f64> {
        match o {
            TickOutcome::Solved { u, .. } => {
                self.solved += 1;
                Some(u)
            }
            TickOutcome::Fallback { reason } => {
                self.fallbacks += 1;
                if self.first_fallback.is_none() {
                    self.first_fallback = Some((tick, format!("{reason:?}")));
                    self.first_artefact = Some(mpc.capture_artefact());
                }
                None
            }
        }
    }

    /// Apply `u` to `plant` for tick `i` and record it: the peaks, and alpha's error from
    /// `tail_from` seconds on.
    pub fn apply(&mut self, plant: &mut Plant, i: usize, u: f64, tail_from: f64) {
        self.max_v = self.max_v.max(u.abs());
        plant.step(u);
        self.max_theta = self.max_theta.max(plant.x[0].abs());
        if (i as f64) * TS >= tail_from {
            self.tail_alpha_err = self.tail_alpha_err.max(upright_err(plant.x[1]).abs());
        }
        self.inputs.push(u);
        self.alphas.push(plant.x[1]);
    }
}

/// Run the MPC in closed loop on `plant` for `duration` seconds. On a fallback tick the LQR is
/// applied when within 30 deg of upright, else 0 V (what the supervisor will do).
pub fn run_mpc<S: BudgetedSolver>(
    mpc: &mut LtvMpc<S>,
    plant: &mut Plant,
    duration: f64,
    tail: f64,
    mut hook: impl FnMut(usize, &mut State),
) -> RunStats {
    let k = upright_lqr(mpc.model());
    let mut est = Estimator::new();
    let n = (duration / TS).round() as usize;
    let mut st = RunStats::default();
    let (th, al) = plant.encoders();
    let x0 = est.update(th, al);
    mpc.reset(0.0, &x0).unwrap();
    for i in 0..n {
        let (th, al) = plant.encoders();
        let mut xh = est.update(th, al);
        hook(i, &mut xh);
        let o = mpc.feedback(&xh);
        let u = st.tally(i, o, mpc).unwrap_or_else(|| {
            if xh.iter().all(|v| v.is_finite()) && upright_err(xh[1]).abs() < 30f64.to_radians() {
                lqr_input(&k, &xh, 0.0, 10.0)
            } else {
                0.0
            }
        });
        st.apply(plant, i, u, duration - tail);
        mpc.prepare();
    }
    st.final_x = plant.x;
    st
}

/// Open-loop replay of the reference's inputs, with the LQR switched in once the pendulum is
/// within 10 deg of upright (the report's FHOCP + LQR-on-catch scheme).
pub fn run_replay(r: &SwingRef, plant: &mut Plant, duration: f64, tail: f64) -> RunStats {
    let k = upright_lqr(&Model::new(&Params::default()));
    let mut est = Estimator::new();
    let n = (duration / TS).round() as usize;
    let mut st = RunStats::default();
    let mut caught = false;
    for i in 0..n {
        let (th, al) = plant.encoders();
        let xh = est.update(th, al);
        if !caught && upright_err(xh[1]).abs() < 10f64.to_radians() {
            caught = true;
        }
        let u = if caught {
            lqr_input(&k, &xh, 0.0, 10.0)
        } else {
            r.u.get(i).copied().unwrap_or(0.0)
        };
        st.apply(plant, i, u, duration - tail);
    }
    st.final_x = plant.x;
    st
}
