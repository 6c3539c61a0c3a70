//! PID position control of the arm with the report's internal-feedback (IFB) anti-windup
//! (section 6), and its combination with a plain state-feedback stabiliser (section 9.6).
//!
//! The report's law is
//! `V = -Kp s Td / (1 + s Td/N) theta + Kp (1 + s Ti)/(s Ti) (theta_ref - theta)`:
//! derivative on the measurement (no derivative kick on reference steps) and a PI on the
//! error. The IFB realises the integral as a positive feedback of the *saturated* output
//! through a first-order lag: with `D` the filtered derivative term,
//! `v = Kp e + w - D`, `u = sat(v)`, `w = 1/(1 + s Ti) (u + D)`.
//! Unsaturated, `w (1 + s Ti) = Kp e + w + D - D` gives `w = Kp e / (s Ti)`, i.e. exactly the
//! report's PI; saturated, `w` converges to `u + D` instead of winding up, so the controller
//! leaves saturation as soon as the error changes sign.
//!
//! Discretisation at `Ts`: the lag exactly (`w+ = a w + (1 - a)(u + D)`, `a = exp(-Ts/Ti)`),
//! the derivative filter by backward Euler (always stable, no ringing at `N = 20`).

use super::{sat, ControlInput, Controller, Outcome, StateFeedback};
pub use qube_mpc::pid::PidGains;
use qube_plant::State;

/// The IFB PID on theta.
#[derive(Debug, Clone)]
pub struct Pid {
    g: PidGains,
    /// Lag pole `a = exp(-Ts/Ti)`.
    a: f64,
    /// Backward-Euler derivative filter coefficients: `d = cd d_prev + kd_eff (th - th_prev)`.
    cd: f64,
    kd_eff: f64,
    w: f64,
    d: f64,
    theta_prev: f64,
}

impl Pid {
    /// The report's IFB PID (section 6) with anti-windup, discretised at `ts` \[s\].
    pub fn new(g: PidGains, ts: f64) -> Self {
        let ti = g.kp / g.ki;
        let td = g.kd / g.kp;
        let tf = td / g.n;
        Self {
            g,
            a: (-ts / ti).exp(),
            cd: tf / (tf + ts),
            kd_eff: g.kp * td / (tf + ts),
            w: 0.0,
            d: 0.0,
            theta_prev: 0.0,
        }
    }

    /// Its gains.
    pub fn gains(&self) -> PidGains {
        self.g
    }

    /// Reset for a bumpless start at the measured `theta`.
    pub fn reset(&mut self, theta: f64) {
        self.w = 0.0;
        self.d = 0.0;
        self.theta_prev = theta;
    }

    /// One step: `other` is an additive command from another controller that shares the
    /// saturation (0 for the plain PID). Returns the saturated total `u`.
    #[inline]
    pub fn step(&mut self, e: f64, theta: f64, other: f64, vsat: f64) -> (f64, f64) {
        self.d = self.cd * self.d + self.kd_eff * (theta - self.theta_prev);
        self.theta_prev = theta;
        let v = self.g.kp * e + self.w - self.d + other;
        let u = sat(v, vsat);
        self.w = self.a * self.w + (1.0 - self.a) * (u - other + self.d);
        (u, v)
    }
}

impl Controller for Pid {
    fn name(&self) -> &'static str {
        "pid"
    }
    fn engage(&mut self, x: &State, _t: f64) {
        self.reset(x[0]);
    }
    fn update(&mut self, i: &ControlInput) -> Outcome {
        let (u, _) = self.step(i.theta_ref - i.theta_meas, i.theta_meas, 0.0, i.vsat);
        if u.is_finite() {
            Outcome::Command(u)
        } else {
            Outcome::Failed("non-finite PID output")
        }
    }
}

/// Section 9.6: a plain (non-extended) PP or LQR stabiliser plus a PID on the arm error,
/// sharing one saturation (the IFB sees the total applied voltage). The stabiliser regulates
/// `[theta - theta_ref, alpha_up, theta_dot - theta_ref_dot, alpha_dot]`; the PID adds
/// proportional, integral and derivative action on theta for fast references.
///
/// The PID is an *outer* loop around the stabilised upright plant, whose arm response to an
/// added voltage has the opposite sign of the hanging plant's (DC gain of
/// `theta / v = C (sI - A + BK)^-1 B` is negative; the integral-extended designs show the same:
/// `k_z > 0` on `z = int(theta_ref - theta)` enters as `-k_z z`). So the PID enters with
/// `sign = -1` and its gains must be designed on that loop (see
/// `qube_mpc::design::PidDesign::upright`): the section-6 gains (Kp = 6.2) added with either sign
/// make the linearised closed loop unstable (rightmost poles at +4.8 and +7.4 rad/s).
#[derive(Debug, Clone)]
pub struct PidPlusStateFeedback {
    sf: StateFeedback,
    pid: Pid,
    sign: f64,
}

impl PidPlusStateFeedback {
    /// `sign` is +1 or -1 (see the type docs: -1 around the upright stabilised loop).
    pub fn new(sf: StateFeedback, pid: Pid, sign: f64) -> Self {
        Self {
            sf,
            pid,
            sign: if sign < 0.0 { -1.0 } else { 1.0 },
        }
    }
}

impl Controller for PidPlusStateFeedback {
    fn name(&self) -> &'static str {
        "pid+sf"
    }
    fn engage(&mut self, x: &State, t: f64) {
        self.sf.engage(x, t);
        self.pid.reset(x[0]);
    }
    fn update(&mut self, i: &ControlInput) -> Outcome {
        let us = self.sf.law(i);
        // With sign = -1 the PID sees the negated error and measurement, so its output (and
        // its IFB state) is the negated PID of the arm error.
        let s = self.sign;
        let (u, _) = self
            .pid
            .step(s * (i.theta_ref - i.x[0]), s * i.x[0], us, i.vsat);
        if u.is_finite() {
            Outcome::Command(u)
        } else {
            Outcome::Failed("non-finite PID+SF output")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g() -> PidGains {
        PidGains {
            kp: 6.2,
            ki: 6.3,
            kd: 1.5,
            n: 20.0,
        }
    }

    /// Unsaturated, the IFB form is the ideal PI on the error: a constant error e ramps the
    /// output by Ki e per second (plus Kp e), independently of the lag realisation.
    #[test]
    fn ifb_is_a_pi_when_unsaturated() {
        let ts = 0.002;
        let mut p = Pid::new(g(), ts);
        p.reset(0.0);
        let e = 0.01;
        let n = 500;
        let mut u = 0.0;
        for _ in 0..n {
            u = p.step(e, 0.0, 0.0, 1e9).0;
        }
        // After n steps: u = Kp e + w, w = Kp e (1 - a^(n-1)) / (1-a) (1-a) ... which for the
        // exact lag equals Kp e * (1 - a)/(1 - a) * (n - 1) to first order. Compare with the
        // continuous integral Ki e t within the lag discretisation error.
        let t = (n - 1) as f64 * ts;
        let ideal = g().kp * e + g().ki * e * t;
        assert!((u - ideal).abs() < 2e-3 * ideal, "{u} vs {ideal}");
    }

    /// Saturated for a long time, the IFB state settles at u_sat + D: no wind-up. A plain
    /// integrator would have grown without bound and need as long to unwind.
    #[test]
    fn ifb_does_not_wind_up() {
        let ts = 0.002;
        let mut p = Pid::new(g(), ts);
        p.reset(0.0);
        for _ in 0..5000 {
            p.step(5.0, 0.0, 0.0, 10.0);
        }
        assert!(p.w <= 10.0 + 1e-9, "w = {}", p.w);
        // Error reverses: the output leaves saturation at once (v = Kp e + w < vsat).
        let (u, _) = p.step(-0.5, 0.0, 0.0, 10.0);
        assert!(u < 10.0 - 2.0, "u = {u}");
    }

    /// The derivative acts on the measurement: a reference step gives no kick beyond Kp e.
    #[test]
    fn no_derivative_kick_on_reference_step() {
        let mut p = Pid::new(g(), 0.002);
        p.reset(0.0);
        let (u, _) = p.step(0.5, 0.0, 0.0, 100.0);
        assert!((u - 6.2 * 0.5).abs() < 1e-12);
        // A measurement step does kick (filtered): D = Kp Td/(Tf + Ts) * dtheta.
        let mut p = Pid::new(g(), 0.002);
        p.reset(0.0);
        let (_, v) = p.step(0.0, 0.01, 0.0, 100.0);
        let td = 1.5 / 6.2;
        let tf = td / 20.0;
        assert!((v + 6.2 * td / (tf + 0.002) * 0.01).abs() < 1e-9);
    }
}
