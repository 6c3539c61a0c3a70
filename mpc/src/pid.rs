//! PID position control of the arm angle theta (report section 6): Bode-criterion design and
//! the analysis of given gains, in the report's IFB (internal-feedback) form where the
//! derivative acts on the measurement:
//!
//! ```text
//! V = Kp (1 + 1/(s Ti)) (theta_ref - theta)  -  Kp s Td / (1 + s Td/N) theta
//! ```
//!
//! with `Ti = Kp/Ki`, `Td = Kd/Kp`. The plant is `G(s) = theta/V` of the model linearised
//! hanging down. The loop transfer function is the report's
//! `L = PI(s) G / (1 + D(s) G)` (`PI = Kp (1 + s Ti)/(s Ti)`, `D = Kp s Td/(1 + s Td/N)`), so
//! `L/(1+L)` is the closed loop from `theta_ref` to `theta`.
//!
//! **The report's gains cannot be recovered from its stated spec.** The spec is
//! `wc = 4 rad/s`, `phi_m = 75 deg`, `Ti = 4 Td`, `N = 20`; the printed gains
//! `Kp = 6.2, Ki = 6.3, Kd = 1.5` have `Ti/Td = 4.07`, and with the default parameters their
//! loop crosses at 4.05 rad/s with a 73.1 deg margin: close to the spec, yet solving the spec
//! exactly for the IFB loop gives `Kp = 8.75, Ki = 8.78, Kd = 2.18`, 40 % away (the ideal-PID
//! formulas of the report, applied to `R G`, give `Kp = 0.46`, another loop altogether). The
//! design is ill-conditioned there: at 4 rad/s the plant sits between its lightly damped pole
//! pair (`|p| = 2.83 rad/s`) and the anti-resonance (11.4 rad/s), its phase changes quickly
//! with frequency, and the gains that meet the spec move by tens of percent for a 5 % change
//! of `wc` (`Kp` = 7.20, 8.75, 10.39 for `wc` = 3.8, 4.0, 4.2 rad/s). The designs here meet the
//! spec exactly; the report's gains are what was tuned on the rig, and [`analyse`] reports
//! what they do: closed-loop dominant poles -1.258 +- 10.990i (the report rounds to
//! -1.24 +- 11i).

use qube_plant::lti::{
    poly_add, poly_mul, poly_roots, sort_by_real_part, LinearModel, NumericError, Output, Tf, C64,
};
use qube_plant::{Model, Params};

/// Errors of the PID design or analysis.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PidError {
    /// A gain or setting is not finite or not positive.
    #[error("invalid PID setting: {0}")]
    Invalid(String),
    /// The loop gain never crosses 0 dB in the scanned band.
    #[error("the loop never crosses 0 dB between {lo} and {hi} rad/s")]
    NoCrossover {
        /// Bottom of the scanned band [rad/s].
        lo: f64,
        /// Top of the scanned band [rad/s].
        hi: f64,
    },
    /// The equations of the Bode criterion have no solution for the spec.
    #[error("the Bode-criterion equations have no solution: {0}")]
    NoSolution(String),
}

/// `theta / V` of the model linearised hanging down, from its zeros, poles and high-frequency
/// gain ([`qube_plant::lti::Ss::tf`]), not from the difference of two characteristic polynomials (which cancels
/// in its leading coefficients).
pub fn theta_over_v_down(p: &Params) -> Result<Tf, NumericError> {
    LinearModel::down(&Model::new(p)).siso(Output::Theta).tf()
}

/// PID gains in the report's parallel notation, plus the derivative-filter factor `N`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PidGains {
    /// Proportional gain `Kp` [V/rad] (TOML `[pid] kp`, default 6.2).
    pub kp: f64,
    /// Integral gain `Ki` [V/(rad s)] (TOML `[pid] ki`, default 6.3).
    pub ki: f64,
    /// Derivative gain `Kd` [V s/rad] (TOML `[pid] kd`, default 1.5).
    pub kd: f64,
    /// Derivative filter: pole at `s = -N / Td`.
    pub n: f64,
}

impl PidGains {
    /// The gains of the report's experiments (section 6).
    pub const REPORT: PidGains = PidGains {
        kp: 6.2,
        ki: 6.3,
        kd: 1.5,
        n: 20.0,
    };

    /// Integral time `Ti = Kp / Ki` \[s\].
    pub fn ti(&self) -> f64 {
        self.kp / self.ki
    }
    /// Derivative time `Td = Kd / Kp` \[s\].
    pub fn td(&self) -> f64 {
        self.kd / self.kp
    }

    /// Check every gain is finite and positive.
    pub fn validate(&self) -> Result<(), PidError> {
        for (k, v) in [
            ("Kp", self.kp),
            ("Ki", self.ki),
            ("Kd", self.kd),
            ("N", self.n),
        ] {
            if !v.is_finite() || v <= 0.0 {
                return Err(PidError::Invalid(format!(
                    "{k} must be finite and > 0, got {v}"
                )));
            }
        }
        Ok(())
    }

    /// The report's loop transfer function `L(s)` (IFB form) at `s`.
    pub fn loop_at(&self, g: &Tf, s: C64) -> C64 {
        let (kp, ti, td, n) = (self.kp, self.ti(), self.td(), self.n);
        let gs = g.eval(s);
        let pi = kp * (1.0 + s * ti) / (s * ti);
        let d = kp * s * td / (1.0 + s * td / n);
        pi * gs / (1.0 + d * gs)
    }

    /// Closed-loop characteristic polynomial: `d s Ti (1 + s Td/N) + n [Kp (1 + s Ti)(1 + s Td/N) + Kp Td Ti s^2]`.
    pub fn closed_loop_poly(&self, g: &Tf) -> Vec<f64> {
        let (kp, ti, td, n) = (self.kp, self.ti(), self.td(), self.n);
        let lhs = poly_mul(&g.den, &[ti * td / n, ti, 0.0]);
        let ctrl = poly_add(
            &poly_mul(&[kp * ti, kp], &[td / n, 1.0]),
            &[kp * td * ti, 0.0, 0.0],
        );
        poly_add(&lhs, &poly_mul(&g.num, &ctrl))
    }
}

/// What the analysis of given gains reports.
#[derive(Debug, Clone, PartialEq)]
pub struct PidAnalysis {
    /// The analysed gains.
    pub gains: PidGains,
    /// The first (lowest) 0 dB crossing of `|L(j w)|`.
    pub crossover_rad_s: f64,
    /// `180 deg + arg L(j wc)`, wrapped to `(-180, 180]`.
    pub phase_margin_deg: f64,
    /// Every 0 dB crossing found in the scanned band (the Bode criterion wants exactly one).
    pub crossings: Vec<f64>,
    /// All closed-loop poles, sorted.
    pub closed_loop_poles: Vec<C64>,
    /// The dominant closed-loop pair/pole: the rightmost complex pair if any, else the
    /// rightmost pole.
    pub dominant: Vec<C64>,
}

const SCAN_LO: f64 = 1e-2;
const SCAN_HI: f64 = 1e3;

fn crossings(f: impl Fn(f64) -> f64) -> Vec<f64> {
    // |L| - 1 in log magnitude, on a log grid, refined by bisection.
    let n = 4000;
    let w = |i: usize| SCAN_LO * (SCAN_HI / SCAN_LO).powf(i as f64 / n as f64);
    let mut out = Vec::new();
    let mut prev = f(w(0));
    for i in 1..=n {
        let cur = f(w(i));
        if prev.signum() != cur.signum() && prev.is_finite() && cur.is_finite() {
            let (mut lo, mut hi) = (w(i - 1), w(i));
            let flo = prev;
            for _ in 0..100 {
                let mid = (lo * hi).sqrt();
                if f(mid).signum() == flo.signum() {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            out.push((lo * hi).sqrt());
        }
        prev = cur;
    }
    out
}

/// Phase margin in degrees: `180 + arg L(j w)` wrapped to `(-180, 180]`.
fn phase_margin(l: C64) -> f64 {
    let mut pm = 180.0 + l.arg().to_degrees();
    while pm > 180.0 {
        pm -= 360.0;
    }
    while pm <= -180.0 {
        pm += 360.0;
    }
    pm
}

/// Crossover, phase margin and closed-loop poles of the IFB loop with the given gains.
pub fn analyse(g: &Tf, gains: &PidGains) -> Result<PidAnalysis, PidError> {
    gains.validate()?;
    let lw = |w: f64| gains.loop_at(g, C64::new(0.0, w));
    let cross = crossings(|w| lw(w).norm().ln());
    let wc = *cross.first().ok_or(PidError::NoCrossover {
        lo: SCAN_LO,
        hi: SCAN_HI,
    })?;
    let mut poles = poly_roots(&gains.closed_loop_poly(g)).unwrap_or_default();
    sort_by_real_part(&mut poles);
    let rightmost = |v: &mut Vec<C64>| {
        v.sort_by(|a, b| b.re.partial_cmp(&a.re).unwrap_or(std::cmp::Ordering::Equal));
    };
    let mut complex: Vec<C64> = poles
        .iter()
        .copied()
        .filter(|p| p.im.abs() > 1e-9)
        .collect();
    rightmost(&mut complex);
    let dominant = if let Some(p) = complex.first() {
        vec![C64::new(p.re, p.im.abs()), C64::new(p.re, -p.im.abs())]
    } else {
        let mut all = poles.clone();
        rightmost(&mut all);
        all.into_iter().take(1).collect()
    };
    Ok(PidAnalysis {
        gains: *gains,
        crossover_rad_s: wc,
        phase_margin_deg: phase_margin(lw(wc)),
        crossings: cross,
        closed_loop_poles: poles,
        dominant,
    })
}

/// A Bode-criterion specification (report section 6).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PidSpec {
    /// Wanted crossover `wc`, rad/s.
    pub crossover_rad_s: f64,
    /// Wanted phase margin, degrees.
    pub phase_margin_deg: f64,
    /// `Ti / Td` (the report's rule of thumb: 4, real coincident PID zeros).
    pub ti_over_td: f64,
    /// Derivative filter factor.
    pub n: f64,
}

impl PidSpec {
    /// The report's spec: `wc = 4 rad/s`, `phi_m = 75 deg`, `Ti = 4 Td`, `N = 20`.
    pub const REPORT: PidSpec = PidSpec {
        crossover_rad_s: 4.0,
        phase_margin_deg: 75.0,
        ti_over_td: 4.0,
        n: 20.0,
    };

    /// The outer arm loop around the stabilised upright plant (report 9.6): crossover 2 rad/s
    /// (well below the stabiliser's dominant poles), 60 deg phase margin (75 deg has no or
    /// unstable solutions on this loop), `Ti = 4 Td`, `N = 20`.
    pub const UPRIGHT: PidSpec = PidSpec {
        crossover_rad_s: 2.0,
        phase_margin_deg: 60.0,
        ti_over_td: 4.0,
        n: 20.0,
    };

    /// Check the spec's values are finite and positive.
    pub fn validate(&self) -> Result<(), PidError> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(self.crossover_rad_s) || !ok(self.ti_over_td) || !ok(self.n) {
            return Err(PidError::Invalid(
                "crossover, Ti/Td and N must be finite and > 0".into(),
            ));
        }
        if !(self.phase_margin_deg > 0.0 && self.phase_margin_deg < 180.0) {
            return Err(PidError::Invalid(format!(
                "phase margin must be in (0, 180) deg, got {}",
                self.phase_margin_deg
            )));
        }
        Ok(())
    }
}

fn gains_from(kp: f64, td: f64, spec: &PidSpec) -> PidGains {
    let ti = spec.ti_over_td * td;
    PidGains {
        kp,
        ki: kp / ti,
        kd: kp * td,
        n: spec.n,
    }
}

/// The report's closed-form Bode design for the *ideal* PID `Kp (1 + 1/(s Ti) + s Td)`:
/// with `x = wc Td`, `r = Ti/Td`, the PID phase is `atan(x - 1/(r x))`, so
/// `x = (tan phi + sqrt(tan^2 phi + 4/r)) / 2` with `phi = phi_m - 180 deg - arg G(j wc)`, and
/// `Kp = 1 / (|G(j wc)| sqrt(1 + (x - 1/(r x))^2))`.
pub fn design_ideal(g: &Tf, spec: &PidSpec) -> Result<PidGains, PidError> {
    spec.validate()?;
    let wc = spec.crossover_rad_s;
    let gj = g.eval(C64::new(0.0, wc));
    let mut phi = spec.phase_margin_deg.to_radians() - std::f64::consts::PI - gj.arg();
    // Wrap into (-pi, pi].
    while phi > std::f64::consts::PI {
        phi -= 2.0 * std::f64::consts::PI;
    }
    while phi <= -std::f64::consts::PI {
        phi += 2.0 * std::f64::consts::PI;
    }
    if phi.abs() >= std::f64::consts::FRAC_PI_2 {
        return Err(PidError::NoSolution(format!(
            "a PID can add between -90 and +90 deg; {:.1} deg are needed at {wc} rad/s",
            phi.to_degrees()
        )));
    }
    let t = phi.tan();
    let r = spec.ti_over_td;
    let x = 0.5 * (t + (t * t + 4.0 / r).sqrt());
    let kp = 1.0 / (gj.norm() * (1.0 + (x - 1.0 / (r * x)).powi(2)).sqrt());
    Ok(gains_from(kp, x / wc, spec))
}

/// Bode design for the implemented IFB loop (filtered derivative on the measurement): solve
/// `|L(j wc)| = 1`, `arg L(j wc) = phi_m - 180 deg` for `(Kp, Td)` by Newton's method on
/// `(ln Kp, ln Td)`, started from [`design_ideal`]. The result meets the spec exactly (checked
/// by [`analyse`]).
pub fn design_ifb(g: &Tf, spec: &PidSpec) -> Result<PidGains, PidError> {
    let start = design_ideal(g, spec)?;
    let wc = C64::new(0.0, spec.crossover_rad_s);
    let target = C64::new(0.0, (spec.phase_margin_deg - 180.0).to_radians());
    // Residual: ln L(j wc) - (0 + j (phi_m - pi)), with the phase difference wrapped.
    let res = |v: [f64; 2]| -> [f64; 2] {
        let gains = gains_from(v[0].exp(), v[1].exp(), spec);
        let l = gains.loop_at(g, wc).ln() - target;
        let mut ph = l.im;
        while ph > std::f64::consts::PI {
            ph -= 2.0 * std::f64::consts::PI;
        }
        while ph <= -std::f64::consts::PI {
            ph += 2.0 * std::f64::consts::PI;
        }
        [l.re, ph]
    };
    let mut v = [start.kp.ln(), start.td().ln()];
    for _ in 0..100 {
        let r0 = res(v);
        if r0[0].abs() < 1e-13 && r0[1].abs() < 1e-13 {
            return Ok(gains_from(v[0].exp(), v[1].exp(), spec));
        }
        let h = 1e-7;
        let mut j = [[0.0; 2]; 2];
        for c in 0..2 {
            let mut vp = v;
            let mut vm = v;
            vp[c] += h;
            vm[c] -= h;
            let (rp, rm) = (res(vp), res(vm));
            for r in 0..2 {
                j[r][c] = (rp[r] - rm[r]) / (2.0 * h);
            }
        }
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if det.abs() < 1e-300 || !det.is_finite() {
            break;
        }
        let dx = [
            (j[1][1] * r0[0] - j[0][1] * r0[1]) / det,
            (j[0][0] * r0[1] - j[1][0] * r0[0]) / det,
        ];
        // Damped step: never more than a factor e in either gain per iteration.
        let scale = 1.0_f64.min(1.0 / dx[0].abs().max(dx[1].abs()).max(1e-300));
        v = [v[0] - scale * dx[0], v[1] - scale * dx[1]];
    }
    Err(PidError::NoSolution(format!(
        "Newton on the IFB loop did not converge at {} rad/s",
        spec.crossover_rad_s
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_plant::lti::pole_mismatch;
    use qube_plant::lti::LinearPlant;

    fn g() -> Tf {
        theta_over_v_down(&Params::default()).unwrap()
    }

    #[test]
    fn transfer_function_matches_the_state_space_model() {
        let lin = LinearPlant::down(&Params::default()).unwrap();
        let tf = g();
        for w in [0.3, 4.0, 11.0, 50.0] {
            let s = C64::new(0.0, w);
            let m = nalgebra::Matrix4::<C64>::identity() * s - lin.a.map(|v| C64::new(v, 0.0));
            let x = m.lu().solve(&lin.b.map(|v| C64::new(v, 0.0))).unwrap();
            assert!((x[0] - tf.eval(s)).norm() < 1e-10 * x[0].norm());
        }
        // The report's complex zeros of theta/V (section 5).
        // Degree 2 over degree 4 (relative degree 2), with no round-off leading coefficients
        // standing in for the cancelled s^4 and s^3 terms of a polynomial difference.
        assert_eq!((tf.num.len(), tf.den.len()), (3, 5), "{tf:?}");
        let z = tf.zeros().unwrap();
        assert!(
            pole_mismatch(
                &z,
                &[C64::new(-0.0294, 11.4262), C64::new(-0.0294, -11.4262)]
            ) < 1e-4,
            "{z:?}"
        );
    }

    #[test]
    fn report_gains_analysis() {
        let a = analyse(&g(), &PidGains::REPORT).unwrap();
        // The report: dominant poles -1.24 +- 11i; the exact model gives -1.26 +- 10.99i.
        assert!(
            pole_mismatch(
                &a.dominant,
                &[C64::new(-1.26, 10.99), C64::new(-1.26, -10.99)]
            ) < 2e-3,
            "{:?}",
            a.dominant
        );
        assert!(a.closed_loop_poles.iter().all(|p| p.re < 0.0));
        // One crossing (Bode criterion applicable) near the spec's 4 rad/s, margin near 75.
        assert_eq!(a.crossings.len(), 1, "{:?}", a.crossings);
        // Close to the spec (4 rad/s, 75 deg) but not on it: 4.05 rad/s, 73.1 deg.
        assert!(
            (a.crossover_rad_s - 4.05).abs() < 0.01,
            "{}",
            a.crossover_rad_s
        );
        assert!(
            (a.phase_margin_deg - 73.1).abs() < 0.1,
            "{}",
            a.phase_margin_deg
        );
        // Consistency: |L(j wc)| = 1 and the poles are roots of 1 + L.
        let l = PidGains::REPORT.loop_at(&g(), C64::new(0.0, a.crossover_rad_s));
        assert!((l.norm() - 1.0).abs() < 1e-9);
        for p in &a.closed_loop_poles {
            let one_plus_l = C64::new(1.0, 0.0) + PidGains::REPORT.loop_at(&g(), *p);
            assert!(
                one_plus_l.norm() < 1e-6 * (1.0 + PidGains::REPORT.loop_at(&g(), *p).norm()),
                "{p}"
            );
        }
    }

    #[test]
    fn designs_meet_the_spec() {
        let spec = PidSpec::REPORT;
        let ifb = design_ifb(&g(), &spec).unwrap();
        let a = analyse(&g(), &ifb).unwrap();
        assert!(
            (a.crossover_rad_s - 4.0).abs() < 1e-6,
            "{}",
            a.crossover_rad_s
        );
        assert!(
            (a.phase_margin_deg - 75.0).abs() < 1e-6,
            "{}",
            a.phase_margin_deg
        );
        assert!((ifb.ti() / ifb.td() - 4.0).abs() < 1e-12);
        // The ideal design meets the spec for the ideal PID.
        let ideal = design_ideal(&g(), &spec).unwrap();
        let s = C64::new(0.0, 4.0);
        let r = ideal.kp * (1.0 + 1.0 / (s * ideal.ti()) + s * ideal.td());
        let l = r * g().eval(s);
        assert!((l.norm() - 1.0).abs() < 1e-12);
        assert!((phase_margin(l) - 75.0).abs() < 1e-9);
    }

    #[test]
    fn design_is_ill_conditioned_at_4_rad_s() {
        // Gains for wc = 3.8 and 4.2 differ far more than the 10 % change of wc, and neither
        // the ideal nor the IFB design reproduces the report's gains.
        let d = |wc: f64| {
            design_ifb(
                &g(),
                &PidSpec {
                    crossover_rad_s: wc,
                    ..PidSpec::REPORT
                },
            )
            .unwrap()
        };
        let (lo, mid, hi) = (d(3.8), d(4.0), d(4.2));
        let rel = (hi.kd - lo.kd).abs() / mid.kd;
        assert!(rel > 0.2, "Kd sensitivity only {rel}");
        let ideal = design_ideal(&g(), &PidSpec::REPORT).unwrap();
        for got in [mid, ideal] {
            let off = ((got.kp - 6.2) / 6.2)
                .abs()
                .max(((got.kd - 1.5) / 1.5).abs());
            assert!(
                off > 0.05,
                "{got:?} unexpectedly recovers the report's gains"
            );
        }
    }

    #[test]
    fn bad_specs_are_errors() {
        assert!(design_ifb(
            &g(),
            &PidSpec {
                phase_margin_deg: 200.0,
                ..PidSpec::REPORT
            }
        )
        .is_err());
        assert!(analyse(
            &g(),
            &PidGains {
                kp: -1.0,
                ..PidGains::REPORT
            }
        )
        .is_err());
    }
}
