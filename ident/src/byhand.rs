//! The report's by-hand identification (section 2.3.1-2.3.5), one function per experiment.
//!
//! Each takes the experiment's [`Record`] and the known constants (`Km`, `Rm`, `mp`, `lp`,
//! `g` from a [`Params`]) and applies the report's formulas. What each method assumes, and
//! so how close it can get, is documented on the function; the tests in
//! `ident/tests/ident/byhand.rs` check each against a synthetic true plant within exactly
//! those limits.

use super::{line_fit, mean, IdentError, Record};
use qube_plant::Params;
use serde::Serialize;
use std::f64::consts::PI;

/// Encoder resolution \[rad\] (2048 counts per revolution).
pub const RES: f64 = 2.0 * PI / 2048.0;

/// Static friction estimate from a slow voltage ramp (2.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrictionEstimate {
    /// Time at which theta first left its initial value by more than the threshold \[s\].
    pub t_motion: f64,
    /// |V| at that time \[V\].
    pub v_first_motion: f64,
    /// Breakaway voltage from extrapolating the quasi-static creep `theta(V)` back to the
    /// initial angle \[V\] (`None` when the creep is not linear enough to extrapolate).
    pub v_extrapolated: Option<f64>,
    /// `tau_s = Km/Rm V_breakaway` with the first-motion voltage (the report's) [N m].
    pub tau_s: f64,
    /// The same with the extrapolated voltage [N m].
    pub tau_s_extrapolated: Option<f64>,
}

/// Static friction `tau_s` from a slow ramp started at rest (2.3.1): at the breakaway voltage
/// the motor torque `Km/Rm V` equals the static friction.
///
/// Motion is detected when `|theta - theta(0)|` exceeds `threshold` (default in the CLI: two
/// encoder counts), on a centred 50 ms moving mean of theta so that noise does not trigger it.
/// Assumptions and accuracy:
/// - the ramp is slow enough to be quasi-static (report: 5e-3 V/s), the arm starts at rest at
///   the cable's zero (otherwise the spring adds `Ks theta0`);
/// - the first-motion voltage is *late* by the voltage that moves the arm by the threshold
///   plus up to one count against the cable spring, `(threshold + res) Ks Rm / Km`, plus the
///   viscous lag of the creep, `(Br + Km^2/Rm) slope / Ks` (together about 0.01 V, 4 % of the
///   0.19 V breakaway, at two counts and 5e-3 V/s, on a rig whose sliding friction equals its
///   static friction; on the real rig, where the arm jumps at breakaway, less);
/// - the extrapolated voltage removes that lag by fitting the creep `theta = (Km/Rm V -
///   tau_s) / Ks` over the next `creep_span` of angle and intersecting it with `theta(0)`:
///   it keeps only the viscous lag (about 1 % at 5e-3 V/s).
pub fn static_friction(
    rec: &Record,
    p: &Params,
    threshold: f64,
    creep_span: f64,
) -> Result<FrictionEstimate, IdentError> {
    rec.validate(10)?;
    if !(threshold > 0.0 && creep_span > threshold) {
        return Err(IdentError::Settings(format!(
            "threshold ({threshold}) must be > 0 and below the creep span ({creep_span})"
        )));
    }
    // Motion is detected on a centred 25-sample (50 ms) moving mean: encoder noise (and
    // single-count flicker at a count boundary) then cannot cross the threshold early, and a
    // centred mean adds no lag.
    let smooth = moving_mean(&rec.theta, 12);
    let th0 = smooth[0];
    let i = smooth
        .iter()
        .position(|&th| (th - th0).abs() > threshold)
        .ok_or_else(|| {
            IdentError::NotFound(
                "theta never moved past the threshold: ramp too short or too slow".into(),
            )
        })?;
    let kv = p.Km / p.Rm;
    let v_first = rec.v[i].abs();
    // Creep: samples from first motion until |theta - theta0| exceeds creep_span.
    let sgn = (smooth[i] - th0).signum();
    let j = smooth[i..]
        .iter()
        .position(|&th| (th - th0).abs() > creep_span)
        .map(|j| i + j)
        .unwrap_or(rec.len());
    let v_ex = if j > i + 5 {
        let vs: Vec<f64> = rec.v[i..j].iter().map(|v| v.abs()).collect();
        let ths: Vec<f64> = rec.theta[i..j].iter().map(|th| sgn * (th - th0)).collect();
        let (a, b) = line_fit(&vs, &ths);
        // theta = a + b V  =>  theta = 0 at V = -a / b.
        let v0 = -a / b;
        (b > 0.0 && v0 > 0.0 && v0 <= v_first * 1.0001).then_some(v0)
    } else {
        None
    };
    Ok(FrictionEstimate {
        t_motion: rec.t[i],
        v_first_motion: v_first,
        v_extrapolated: v_ex,
        tau_s: kv * v_first,
        tau_s_extrapolated: v_ex.map(|v| kv * v),
    })
}

/// Cable stiffness estimate from a step equilibrium (2.3.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StiffnessEstimate {
    /// Equilibrium angle relative to the angle before the step \[rad\].
    pub theta_eq: f64,
    /// Mean voltage over the equilibrium window \[V\].
    pub v: f64,
    /// The point estimate [N m/rad]: [`Self::ks_both_sides`] when the response overshot,
    /// otherwise [`Self::ks_settled_side`].
    pub ks: f64,
    /// `Ks = (Km/Rm V - s tau_s) / theta_eq` with `s` the direction of the last motion into
    /// the rest point (friction opposing it): exact for a creeping approach.
    pub ks_settled_side: f64,
    /// Direction of the last motion before the arm came to rest, relative to the voltage's
    /// sign: `+1` from below (still approaching), `-1` from above (after an overshoot).
    pub settled_from: i8,
    /// `Ks = Km/Rm V / theta_c` from the centre `theta_c` of the arm's oscillation, fitted to
    /// the turning points from both sides (`None` without an overshoot).
    pub ks_both_sides: Option<f64>,
    /// The static friction implied by the same fit, `Ks f` with `f` the half-width of the
    /// centres of the up- and down-going half-cycles [N m].
    pub tau_s_both_sides: Option<f64>,
    /// Turning points used (step start and final rest included).
    pub turning_points: usize,
    /// The interval of `Ks` consistent with any resting point in the static-friction band,
    /// `(Km/Rm V -+ tau_s) / theta_eq`.
    pub ks_band: (f64, f64),
}

/// Cable stiffness from the equilibrium after a voltage step (2.3.2):
/// `Ks theta_eq + tau_s = Km/Rm V`.
///
/// `theta_eq` is the mean over the last `window` seconds relative to the mean before the
/// step (or the first sample). Assumptions and accuracy:
/// - the arm starts at rest at the cable's zero and the response has settled by the last
///   window (the arm's slow mode decays with a time constant of about 1.7 s: record at least
///   10 s);
/// - static friction makes the rest point anywhere in the band where `|Km/Rm V - Ks theta|
///   <= tau_s`, so one rest point only places `Ks` in `ks_band`, +-`tau_s / (Km/Rm V)`
///   (about +-19 % at 1 V). The report's formula assumes the arm came to rest at the band's
///   edge while still approaching; `ks_settled_side` takes the friction sign of the side the
///   arm actually settled from, which is right for a creeping approach but not after an
///   oscillation;
/// - after an oscillation, each half-cycle between two turning points `P_i -> P_{i+1}` of a
///   second-order arm with Coulomb friction is a free response about the centre
///   `theta_c -+ f` (`f = tau_s / Ks`, sign by the direction of motion): `P_{i+1} = (1 + r)
///   (theta_c -+ f) - r P_i`, `r` the half-cycle decay. The least-squares fit of `(theta_c,
///   f, r)` to three or more half-cycles (or of `(theta_c, r)` with the given `tau_s` to the
///   two of a single overshoot, the usual case) gives the centre where the cable balances the
///   motor, so `ks_both_sides` would not depend on where in the band the arm stopped. But
///   the free pendulum, set swinging by the step, shakes the arm within the band: measured on
///   12 unseen units (`tests/scenario/unseen_plants.rs`) the centre estimate was -9 .. +14 %
///   off and the settling side -25 .. +15 %, while the band always held the truth. For `Ks`
///   to 1 % use [`cable_stiffness_both_sides`]. Without friction (`tau_s = 0`) every estimate
///   is exact up to quantisation (one count in 1.9 rad: 0.2 %).
pub fn cable_stiffness(
    rec: &Record,
    p: &Params,
    tau_s: f64,
    window: f64,
) -> Result<StiffnessEstimate, IdentError> {
    rec.validate(10)?;
    let (ks_step, _) = find_step(&rec.v)?;
    let th0 = mean(&rec.theta[..ks_step.max(1)]);
    let t_end = rec.t[rec.len() - 1];
    let i0 = rec.t.partition_point(|&t| t < t_end - window);
    if i0 <= ks_step || rec.len() - i0 < 5 {
        return Err(IdentError::NotFound(format!(
            "the equilibrium window ({window} s) must lie after the step and hold at least 5 samples"
        )));
    }
    let theta_eq = mean(&rec.theta[i0..]) - th0;
    let v = mean(&rec.v[i0..]);
    if theta_eq.abs() < 10.0 * RES {
        return Err(IdentError::NotFound(
            "the arm barely moved: step too small against static friction".into(),
        ));
    }
    let kv = p.Km / p.Rm;
    let s = v.signum();
    // Turning points of s * (theta - th0): reversals by more than a few counts.
    let y: Vec<f64> = rec.theta[ks_step..i0]
        .iter()
        .map(|th| s * (th - th0))
        .collect();
    let tp = turning_points(&y, 4.0 * RES);
    let mut pts = vec![0.0];
    pts.extend(tp.iter().copied());
    let rest = s * theta_eq;
    // The last motion into the rest: from below when the previous turning point is below it.
    let last = *pts.last().unwrap_or(&0.0);
    let settled_from: i8 = if (rest - last).abs() < 2.0 * RES && pts.len() >= 2 {
        if pts[pts.len() - 2] < rest {
            1
        } else {
            -1
        }
    } else if last < rest {
        1
    } else {
        -1
    };
    if (rest - last).abs() >= 2.0 * RES {
        pts.push(rest);
    }
    let ks_settled_side = (kv * v - s * f64::from(settled_from) * tau_s) / theta_eq;
    let both = centre_fit(&pts, tau_s / (kv * v.abs()));
    let ks_both_sides = both.map(|(c, _)| kv * v.abs() / c);
    let tau_s_both_sides = both.map(|(c, f)| f * kv * v.abs() / c);
    let a = (kv * v - s * tau_s) / theta_eq;
    let b = (kv * v + s * tau_s) / theta_eq;
    Ok(StiffnessEstimate {
        theta_eq,
        v,
        ks: ks_both_sides.unwrap_or(ks_settled_side),
        ks_settled_side,
        settled_from,
        ks_both_sides,
        tau_s_both_sides,
        turning_points: pts.len(),
        ks_band: (a.min(b), a.max(b)),
    })
}

/// Values of `y` at its reversals by more than `h` (the first motion is upwards).
fn turning_points(y: &[f64], h: f64) -> Vec<f64> {
    let mut out = vec![];
    let mut dir = 1.0;
    let mut ext = f64::NEG_INFINITY;
    for &v in y {
        if dir * v > dir * ext || ext == f64::NEG_INFINITY {
            ext = v;
        } else if dir * (ext - v) > h {
            out.push(ext);
            dir = -dir;
            ext = v;
        }
    }
    out
}

/// Least-squares centre `theta_c` and friction offset `f` of a Coulomb-damped second-order
/// oscillation from its turning points `P_0..P_m` (`P_0` the start, moving up first):
/// `P_{i+1} = A - d_i B - r P_i` with `A = (1 + r) theta_c`, `B = (1 + r) f`, `d_i = +-1`.
/// With three or more half-cycles all of `(theta_c, f, r)` are fitted; with two, `f =
/// phi theta_c` from the known friction ratio `phi = tau_s / (Km/Rm V)` closes the system.
/// `None` with fewer half-cycles or a fit outside `0 < r < 1`, `theta_c > 0`.
fn centre_fit(pts: &[f64], phi: f64) -> Option<(f64, f64)> {
    let m = pts.len().checked_sub(1)?;
    let (c, f, r) = match m {
        0 | 1 => return None,
        2 => {
            // P1 = (1 + r) theta_c (1 - phi), P2 = (1 + r) theta_c (1 + phi) - r P1.
            let (p1, p2) = (pts[1], pts[2]);
            if !((0.0..1.0).contains(&phi) && p1 > 0.0) {
                return None;
            }
            let r = (1.0 + phi) / (1.0 - phi) - p2 / p1;
            let c = p1 / ((1.0 - phi) * (1.0 + r));
            (c, phi * c, r)
        }
        _ => {
            let mut ata = nalgebra::Matrix3::<f64>::zeros();
            let mut aty = nalgebra::Vector3::<f64>::zeros();
            for i in 0..m {
                let d = if i % 2 == 0 { 1.0 } else { -1.0 };
                let row = nalgebra::Vector3::new(1.0, -d, -pts[i]);
                ata += row * row.transpose();
                aty += row * pts[i + 1];
            }
            let x = ata.lu().solve(&aty)?;
            (x[0] / (1.0 + x[2]), x[1] / (1.0 + x[2]), x[2])
        }
    };
    (r > 0.0 && r < 1.0 && c > 0.0).then_some((c, f))
}

/// Cable stiffness from rests approached from both sides (2.3.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BothSidesStiffness {
    /// The voltage of the two holds \[V\].
    pub v: f64,
    /// Rest angles (relative to the start) reached from below and from above \[rad\].
    pub theta_below: f64,
    /// Rest angle reached from above, relative to the start \[rad\].
    pub theta_above: f64,
    /// `Ks = Km/Rm V / ((theta_below + theta_above) / 2)` [N m/rad].
    pub ks: f64,
    /// `tau_s = Ks (theta_above - theta_below) / 2` [N m].
    pub tau_s: f64,
}

/// Cable stiffness from two holds at the same voltage, one reached by a slow rise and one by
/// a slow fall (`scenarios/ident_stiffness_both_sides.toml`). A creeping arm stops at the
/// edge of the static-friction band on the side it comes from, `Ks theta = Km/Rm V -+
/// tau_s`, so the mean of the two rests is the cable's balance: `Ks` does not depend on
/// `tau_s`, and the half-difference gives `tau_s` too.
///
/// Holds are runs of constant voltage at least `window` long; the last `window` seconds of
/// the last rising-approach and the last falling-approach hold at the same voltage (within 1
/// %) are used. Assumptions and accuracy: the ramps are slow enough to be quasi-static (the
/// shipped 0.025 V/s lags the rest by about `b1 rate / Ks`, 0.2 % of the angle), the arm starts
/// at rest at the cable's zero; measured on unseen plants in `tests/scenario/unseen_plants.rs`.
pub fn cable_stiffness_both_sides(
    rec: &Record,
    p: &Params,
    window: f64,
) -> Result<BothSidesStiffness, IdentError> {
    rec.validate(10)?;
    let ts = rec.ts();
    let need = (window / ts).round().max(5.0) as usize;
    // Runs of constant voltage: (start, end exclusive).
    let mut runs = vec![];
    let mut a = 0;
    for k in 1..=rec.len() {
        if k == rec.len() || (rec.v[k] - rec.v[k - 1]).abs() > 1e-9 {
            if k - a >= need && a > 0 {
                runs.push((a, k));
            }
            a = k;
        }
    }
    let th0 = rec.theta[0];
    let hold = |&(a, b): &(usize, usize)| {
        let v = rec.v[a];
        let from_below = rec.v[a - 1] < v;
        let theta = mean(&rec.theta[b - need..b]) - th0;
        (v, from_below, theta)
    };
    let holds: Vec<(f64, bool, f64)> = runs.iter().map(hold).collect();
    let above = holds.iter().rev().find(|h| !h.1);
    let below = above.and_then(|ab| {
        holds
            .iter()
            .rev()
            .find(|h| h.1 && (h.0 - ab.0).abs() <= 0.01 * ab.0.abs())
    });
    let (Some(&(v, _, th_a)), Some(&(_, _, th_b))) = (above, below) else {
        return Err(IdentError::NotFound(format!(
            "need two holds of at least {window} s at the same voltage, one reached rising and one falling (scenarios/ident_stiffness_both_sides.toml)"
        )));
    };
    let centre = 0.5 * (th_a + th_b);
    if !(centre.abs() > 10.0 * RES) || centre.signum() != v.signum() {
        return Err(IdentError::NotFound(
            "the arm did not move with the holds' voltage: not a stiffness experiment".into(),
        ));
    }
    let kv = p.Km / p.Rm;
    let ks = kv * v / centre;
    Ok(BothSidesStiffness {
        v,
        theta_below: th_b,
        theta_above: th_a,
        ks,
        tau_s: ks * (th_a - th_b).abs() / 2.0,
    })
}

/// First-order motor estimate (2.3.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotorEstimate {
    /// Time of the voltage step \[s\].
    pub t_step: f64,
    /// Voltage step \[V\].
    pub dv: f64,
    /// Steady-state speed [rad/s] (slope of a line through theta over the last 40 %).
    pub omega_ss: f64,
    /// Gain `K = omega_ss / dV` [rad/s/V].
    pub k: f64,
    /// Time constant from the 63.2 % crossing of the speed \[s\] (the report's).
    pub tau: f64,
    /// Time constant from the lag of the steady-state ramp `theta = omega_ss (t - t_step -
    /// tau)` \[s\]: insensitive to the derivative's noise.
    pub tau_lag: f64,
    /// `Br = (Km/Rm dV - tau_s) / omega_ss - Km^2/Rm` [N m s/rad].
    pub br: f64,
    /// `Jm + Jh = tau_lag (Br + Km^2/Rm)` [kg m^2] (the lag estimate of the time constant:
    /// the 63.2 % crossing reads a differentiated, quantised speed).
    pub jmh: f64,
    /// `Jm + Jh = tau (Br + Km^2/Rm)` with the 63.2 % crossing (the report's) [kg m^2].
    pub jmh_63: f64,
}

/// The motor-only step (arm removed, 2.3.3): `theta_dot / V = K / (1 + s tau)` with
/// `K = (Km/Rm) / (Br + Km^2/Rm)` and `tau = Jmh / (Br + Km^2/Rm)`.
///
/// The speed is the local least-squares slope of theta over `2 half_window + 1` samples.
/// Assumptions and accuracy:
/// - inductance negligible (`5 Lm/Rm` = 0.7 ms < Ts) and a constant friction torque while
///   spinning: `tau_s` (pass 0 to ignore) is subtracted from the drive torque; ignoring a real
///   0.96 mN m at 1.5 V biases `K` by 13 % and `Br` by tens of percent;
/// - `Br` is the small difference `(Km/Rm)/K - Km^2/Rm` (Br is about 5 % of `Km^2/Rm` on the
///   motor alone: in general `dBr/Br = -(Br + Km^2/Rm)/Br dK/K`), so a 1 % error in `K` is
///   about a 20 % error in `Br` on the bare motor: this experiment gives
///   `Jm + Jh` well (a few percent) and `Br` only roughly; the arm experiment or the SEM gives
///   a better `Br`. `tau` from the 63.2 % crossing is good to a few percent at 2 ms sampling
///   (tau is about 33 ms, and a few samples of a quantised derivative decide the crossing);
///   `tau_lag`, from the whole steady-state ramp, is better, so `jmh` uses it.
pub fn motor_step(
    rec: &Record,
    p: &Params,
    tau_s: f64,
    half_window: usize,
) -> Result<MotorEstimate, IdentError> {
    rec.validate(50)?;
    let (k0, dv) = find_step(&rec.v)?;
    let n = rec.len();
    let ts = rec.ts();
    let t_step = rec.t[k0];
    let i_ss = k0 + (n - k0) * 3 / 5;
    if n - i_ss < 10 {
        return Err(IdentError::TooShort(n, k0 + 30));
    }
    let (a, omega_ss) = line_fit(&rec.t[i_ss..], &rec.theta[i_ss..]);
    if omega_ss.abs() < 1e-6 || omega_ss.signum() != dv.signum() {
        return Err(IdentError::NotFound(
            "the motor did not spin with the step".into(),
        ));
    }
    // theta = a + omega t crosses theta(before step) at t_step + tau_lag.
    let th0 = mean(&rec.theta[k0.saturating_sub(20)..=k0]);
    let tau_lag = (th0 - a) / omega_ss - t_step;
    let speed = local_slope(&rec.theta, ts, half_window);
    let target = 0.632 * omega_ss;
    let s = omega_ss.signum();
    let j = (k0..n)
        .find(|&j| s * speed[j] >= s * target)
        .ok_or_else(|| IdentError::NotFound("speed never reached 63.2 % of steady state".into()))?;
    let tj = if j > k0 {
        let (w0, w1) = (speed[j - 1], speed[j]);
        rec.t[j - 1] + (target - w0) / (w1 - w0) * ts
    } else {
        rec.t[j]
    };
    let tau = tj - t_step;
    let kv = p.Km / p.Rm;
    let b1 = (kv * dv - dv.signum() * tau_s) / omega_ss;
    Ok(MotorEstimate {
        t_step,
        dv,
        omega_ss,
        k: omega_ss / dv,
        tau,
        tau_lag,
        br: b1 - p.Km * p.Km / p.Rm,
        jmh: tau_lag * b1,
        jmh_63: tau * b1,
    })
}

/// Pendulum free-response estimate (2.3.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PendulumEstimate {
    /// Damped angular frequency [rad/s].
    pub omega_d: f64,
    /// Damping ratio (from the logarithmic decrement).
    pub xi: f64,
    /// Natural frequency `omega_d / sqrt(1 - xi^2)` [rad/s].
    pub omega_n: f64,
    /// `mp lp^2 + Jp = mp lp g / omega_n^2` [kg m^2].
    pub jp_pivot: f64,
    /// `Jp = jp_pivot - mp lp^2` [kg m^2].
    pub jp: f64,
    /// `Bp = 2 xi omega_n (mp lp^2 + Jp)` [N m s/rad].
    pub bp: f64,
    /// Number of zero crossings and of extrema used.
    pub crossings: usize,
    /// Number of extrema used.
    pub extrema: usize,
}

/// The pendulum's free response with the arm held (2.3.4): `alpha(t) = A e^{-xi wn t}
/// cos(wd t - phi)`.
///
/// `T_osc` is the least-squares slope of the zero-crossing times (every half period), the
/// decrement the least-squares slope of `ln |extremum|` over time (`sigma = xi wn`), both over
/// the half-cycles whose extremum exceeds `min_amplitude` (so quantisation and noise near
/// rest do not create false crossings). `wn = sqrt(wd^2 + sigma^2)`, the exact form of the
/// report's `xi = ln(a_i / a_{i+n}) / (2 pi n)`.
///
/// Assumptions and accuracy:
/// - the arm is truly held (`theta = 0`); the angle's zero is taken as the mean over the last
///   quarter of the record (the hanging rest);
/// - small angles: the frequency of the real (`sin alpha`) pendulum falls with the amplitude
///   `A` as `wn (1 - A^2/16)`, so `mp lp^2 + Jp` comes out high by about `A^2/8` of the mean
///   amplitude used (0.4 % from 10 deg, 3 % from 30 deg);
/// - viscous damping only; `Jp` is the small difference `jp_pivot - mp lp^2` (Jp is about 15 %
///   of the pivot inertia), so its relative error is about 6.5 times that of `jp_pivot`; `Bp` is good
///   to a few percent when many cycles are above the quantisation floor.
pub fn pendulum_free_response(
    rec: &Record,
    p: &Params,
    min_amplitude: f64,
) -> Result<PendulumEstimate, IdentError> {
    rec.validate(50)?;
    let n = rec.len();
    let offset = mean(&rec.alpha[n * 3 / 4..]);
    let y: Vec<f64> = rec.alpha.iter().map(|a| a - offset).collect();
    // Half-cycles: maximal runs where |y| > h with one sign, h a hysteresis band.
    let h = (min_amplitude * 0.25).max(0.5 * RES);
    let mut extrema: Vec<(f64, f64)> = vec![]; // (t, |peak|)
    let mut crossings: Vec<f64> = vec![];
    let mut sign = 0.0;
    let mut best = (0.0, 0.0);
    let mut last_inside: usize = 0;
    for k in 0..n {
        let v = y[k];
        if v.abs() <= h {
            continue;
        }
        let s = v.signum();
        if s != sign {
            if sign != 0.0 {
                extrema.push(best);
                // Crossing: last sign change between the previous half-cycle and this one.
                let mut c = k;
                while c > last_inside && y[c - 1].signum() == s {
                    c -= 1;
                }
                let (t0, t1) = (rec.t[c - 1], rec.t[c]);
                let (y0, y1) = (y[c - 1], y[c]);
                crossings.push(if y1 != y0 {
                    t0 + (0.0 - y0) / (y1 - y0) * (t1 - t0)
                } else {
                    t0
                });
            }
            sign = s;
            best = (rec.t[k], v.abs());
        } else if v.abs() > best.1 {
            best = (rec.t[k], v.abs());
        }
        last_inside = k;
    }
    // Keep the leading run of half-cycles above min_amplitude (the first one may be the
    // release; it is a valid extremum).
    let m = extrema.iter().take_while(|e| e.1 >= min_amplitude).count();
    if m < 4 {
        return Err(IdentError::NotFound(format!(
            "only {m} half-cycles above {min_amplitude:.4} rad: not an oscillating free response"
        )));
    }
    let ext = &extrema[..m];
    // crossings[i] lies between extrema[i] and extrema[i + 1].
    let cr = &crossings[..m - 1];
    let idx: Vec<f64> = (0..cr.len()).map(|i| i as f64).collect();
    let (_, half_period) = line_fit(&idx, cr);
    let omega_d = PI / half_period;
    let te: Vec<f64> = ext.iter().map(|e| e.0).collect();
    let la: Vec<f64> = ext.iter().map(|e| e.1.ln()).collect();
    let (_, slope) = line_fit(&te, &la);
    let sigma = -slope;
    let omega_n = (omega_d * omega_d + sigma * sigma).sqrt();
    let xi = sigma / omega_n;
    let jp_pivot = p.mp * p.lp * p.g / (omega_n * omega_n);
    Ok(PendulumEstimate {
        omega_d,
        xi,
        omega_n,
        jp_pivot,
        jp: jp_pivot - p.mp * p.lp * p.lp,
        bp: 2.0 * sigma * jp_pivot,
        crossings: cr.len(),
        extrema: m,
    })
}

/// Second-order arm step estimate (2.3.5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ArmEstimate {
    /// Time of the voltage step \[s\].
    pub t_step: f64,
    /// Voltage step \[V\].
    pub dv: f64,
    /// Steady state relative to the start \[rad\].
    pub theta_ss: f64,
    /// `mu = theta_ss / V` [rad/V].
    pub mu: f64,
    /// Overshoot `(theta_peak - theta_ss) / theta_ss`.
    pub overshoot: f64,
    /// Peak time after the step \[s\].
    pub t_peak: f64,
    /// Damping ratio from the overshoot.
    pub xi: f64,
    /// Natural frequency [rad/s] from the peak time and `xi`.
    pub omega_n: f64,
    /// `Ks = (Km/Rm) / mu` [N m/rad].
    pub ks: f64,
    /// `Jtot = Ks / wn^2` [kg m^2].
    pub jtot: f64,
    /// `Br = 2 xi wn Jtot - Km^2/Rm` [N m s/rad].
    pub br: f64,
}

/// The arm's step with the pendulum held (2.3.5): `theta / V = (Km/Rm) / (Jtot s^2 + (Br +
/// Km^2/Rm) s + Ks)` matched to `mu wn^2 / (s^2 + 2 xi wn s + wn^2)` through the overshoot
/// `Mp`, `xi = sqrt(ln^2 Mp / (ln^2 Mp + pi^2))`, the peak time `t_p = pi / (wn sqrt(1 -
/// xi^2))` and the steady state (mean over the last `window` seconds).
///
/// `ks`: use a known cable stiffness (e.g. from [`cable_stiffness`]) instead of the one implied
/// by the steady state. Assumptions and accuracy:
/// - the pendulum does not move relative to the arm (rubber band). With the pendulum free, its
///   coupling shifts the arm's mode: about 1-2 % on `wn` for a small step, more when the
///   pendulum resonance is excited;
/// - no static friction: friction stops the arm early (steady state anywhere in the band
///   `tau_s / Ks`, about 0.36 rad, which dwarfs a small step) and eats the overshoot, so on
///   the real rig `Br` comes out high (the report's 6.5e-4 vs the SEM's 1.9e-4) and `Ks` is
///   uncertain; use a step large against that band;
/// - settled by the last window; the peak is refined by a parabola through three samples.
///   Without friction the fit is exact up to quantisation: better than 1 % on `Jtot`, a few
///   percent on `Br` (again a difference, Br is about half of `Br + Km^2/Rm`).
pub fn arm_step(
    rec: &Record,
    p: &Params,
    ks: Option<f64>,
    window: f64,
) -> Result<ArmEstimate, IdentError> {
    rec.validate(50)?;
    let (k0, dv) = find_step(&rec.v)?;
    let n = rec.len();
    let t_end = rec.t[n - 1];
    let i_ss = rec.t.partition_point(|&t| t < t_end - window);
    if i_ss <= k0 + 5 {
        return Err(IdentError::NotFound(
            "the steady-state window overlaps the step".into(),
        ));
    }
    let th0 = mean(&rec.theta[k0.saturating_sub(50)..=k0]);
    let s = dv.signum();
    let theta_ss = mean(&rec.theta[i_ss..]) - th0;
    if (s * theta_ss) < 5.0 * RES {
        return Err(IdentError::NotFound(
            "the arm did not move with the step".into(),
        ));
    }
    let (jp, _) =
        rec.theta[k0..i_ss]
            .iter()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |acc, (j, &th)| {
                if s * (th - th0) > acc.1 {
                    (j, s * (th - th0))
                } else {
                    acc
                }
            });
    let jp = k0 + jp;
    let ts = rec.ts();
    let _ = ts;
    let (t_pk, peak) = refine_peak(&rec.t, &rec.theta, th0, s, jp, k0, i_ss);
    let ss = s * theta_ss;
    let mp = (peak - ss) / ss;
    if mp <= 0.0 {
        return Err(IdentError::NotFound(
            "no overshoot: the response is not underdamped".into(),
        ));
    }
    let l = mp.ln();
    let xi = (l * l / (l * l + PI * PI)).sqrt();
    let t_peak = t_pk - rec.t[k0];
    let omega_n = PI / (t_peak * (1.0 - xi * xi).sqrt());
    let kv = p.Km / p.Rm;
    let mu = theta_ss / dv;
    let ks = ks.unwrap_or(kv / mu);
    let jtot = ks / (omega_n * omega_n);
    Ok(ArmEstimate {
        t_step: rec.t[k0],
        dv,
        theta_ss,
        mu,
        overshoot: mp,
        t_peak,
        xi,
        omega_n,
        ks,
        jtot,
        br: 2.0 * xi * omega_n * jtot - p.Km * p.Km / p.Rm,
    })
}

/// Refine a quantised maximum: near the peak the arm moves less than a count for tens of
/// milliseconds, so the first maximal sample is early. Fit a parabola by least squares to the
/// contiguous samples within 6 counts of the maximum and take its vertex.
fn refine_peak(
    t: &[f64],
    y: &[f64],
    y0: f64,
    s: f64,
    jp: usize,
    lo: usize,
    hi: usize,
) -> (f64, f64) {
    let v = |j: usize| s * (y[j] - y0);
    let top = v(jp);
    let band = 6.0 * RES;
    let mut a = jp;
    while a > lo && v(a - 1) >= top - band {
        a -= 1;
    }
    let mut b = jp;
    while b + 1 < hi && v(b + 1) >= top - band {
        b += 1;
    }
    if b - a < 2 {
        return (t[jp], top);
    }
    let tc = t[jp];
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut aty = nalgebra::Vector3::<f64>::zeros();
    for (j, &tj) in t.iter().enumerate().take(b + 1).skip(a) {
        let x = tj - tc;
        let r = nalgebra::Vector3::new(1.0, x, x * x);
        ata += r * r.transpose();
        aty += r * v(j);
    }
    match ata.lu().solve(&aty) {
        Some(c) if c[2] < 0.0 => {
            let xv = (-c[1] / (2.0 * c[2])).clamp(t[a] - tc, t[b] - tc);
            (tc + xv, c[0] + c[1] * xv + c[2] * xv * xv)
        }
        _ => (t[jp], top),
    }
}

/// The first sample where `v` moves by more than half of its total change (final 10 % mean
/// minus the first sample) and the size of the step.
fn find_step(v: &[f64]) -> Result<(usize, f64), IdentError> {
    let n = v.len();
    let v0 = v[0];
    let v1 = mean(&v[n - n / 10 - 1..]);
    let dv = v1 - v0;
    if dv.abs() < 1e-6 {
        return Err(IdentError::NotFound("no voltage step in the record".into()));
    }
    let k = v
        .iter()
        .position(|&x| (x - v0).abs() > 0.5 * dv.abs())
        .ok_or_else(|| IdentError::NotFound("no voltage step in the record".into()))?;
    Ok((k, dv))
}

/// Mean of `y` over a centred window of `2 m + 1` samples (shrunk at the ends).
fn moving_mean(y: &[f64], m: usize) -> Vec<f64> {
    let n = y.len();
    let mut cum = Vec::with_capacity(n + 1);
    cum.push(0.0);
    for &v in y {
        cum.push(cum.last().unwrap() + v);
    }
    (0..n)
        .map(|k| {
            let a = k.saturating_sub(m);
            let b = (k + m).min(n - 1);
            (cum[b + 1] - cum[a]) / (b + 1 - a) as f64
        })
        .collect()
}

/// Least-squares slope of `y` over a centred window of `2 m + 1` samples (shrunk at the ends).
pub fn local_slope(y: &[f64], ts: f64, m: usize) -> Vec<f64> {
    let n = y.len();
    (0..n)
        .map(|k| {
            let a = k.saturating_sub(m);
            let b = (k + m).min(n - 1);
            if b == a {
                return 0.0;
            }
            let xs: Vec<f64> = (a..=b).map(|i| i as f64 * ts).collect();
            line_fit(&xs, &y[a..=b]).1
        })
        .collect()
}
