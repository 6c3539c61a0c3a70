//! Gain and phase margins of any loop given as `omega -> L(j omega)`.

use super::{LinearError, C64};
use crate::angle::wrap_pi;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Frequency grid for [`margins`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MarginOptions {
    /// Lowest frequency searched \[rad/s\].
    pub omega_min: f64,
    /// Highest frequency searched \[rad/s\].
    pub omega_max: f64,
    /// Log-spaced grid density; crossings are then refined by bisection to machine precision.
    /// The grid must be dense enough that the phase moves by less than 180 deg between points.
    pub points_per_decade: usize,
}

impl Default for MarginOptions {
    fn default() -> Self {
        Self {
            omega_min: 1e-3,
            omega_max: 1e4,
            points_per_decade: 400,
        }
    }
}

/// One crossing of the loop's frequency response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Crossing {
    /// Where it crosses \[rad/s\].
    pub omega: f64,
    /// Phase margin \[deg\] at a gain crossover (`|L| = 1`), or gain margin \[dB\] at a phase
    /// crossover (`arg L = -180 deg mod 360`).
    pub margin: f64,
}

/// Stability margins of a loop transfer function (like MATLAB's `allmargin` + `margin`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Margins {
    /// Every gain crossover with its phase margin `180 + arg L` wrapped to (-180, 180].
    pub gain_crossings: Vec<Crossing>,
    /// Every phase crossover with its gain margin `-20 log10 |L|`.
    pub phase_crossings: Vec<Crossing>,
    /// The smallest phase margin \[deg\] (None: no gain crossover in the range).
    pub phase_margin_deg: Option<f64>,
    /// Where the smallest phase margin occurs \[rad/s\].
    pub gain_crossover: Option<f64>,
    /// The gain margin closest to 0 dB (None: no phase crossover in the range).
    pub gain_margin_db: Option<f64>,
    /// Where that gain margin occurs \[rad/s\].
    pub phase_crossover: Option<f64>,
}

/// Gain and phase margins of the loop `L(j omega)` given as a closure, searched on a log grid
/// and refined by bisection. Margins say nothing about closed-loop stability on their own for
/// an open-loop unstable `L`; check the closed-loop poles too.
pub fn margins(l: impl Fn(f64) -> C64, opts: &MarginOptions) -> Result<Margins, LinearError> {
    if !(opts.omega_min > 0.0 && opts.omega_min.is_finite()) {
        return Err(LinearError::Option {
            key: "omega_min",
            problem: format!("must be > 0, got {}", opts.omega_min),
        });
    }
    if !(opts.omega_max > opts.omega_min && opts.omega_max.is_finite()) {
        return Err(LinearError::Option {
            key: "omega_max",
            problem: format!("must be > omega_min, got {}", opts.omega_max),
        });
    }
    if opts.points_per_decade < 10 {
        return Err(LinearError::Option {
            key: "points_per_decade",
            problem: format!("must be >= 10, got {}", opts.points_per_decade),
        });
    }
    let (lo, hi) = (opts.omega_min.ln(), opts.omega_max.ln());
    let decades = (hi - lo) / std::f64::consts::LN_10;
    let n = ((decades * opts.points_per_decade as f64).ceil() as usize).max(2);
    let w_at = |i: usize| (lo + (hi - lo) * i as f64 / n as f64).exp();

    let mut gain_crossings = Vec::new();
    let mut phase_crossings = Vec::new();
    let mut w_prev = w_at(0);
    let mut l_prev = l(w_prev);
    let mut ph_prev = l_prev.arg();
    for i in 1..=n {
        let w = w_at(i);
        let lw = l(w);
        let finite = |z: C64| z.re.is_finite() && z.im.is_finite();
        if !finite(lw) || !finite(l_prev) {
            w_prev = w;
            l_prev = lw;
            ph_prev = lw.arg();
            continue;
        }
        let ph = ph_prev + wrap_pi(lw.arg() - l_prev.arg());
        // Unwrapped phase inside [w_prev, w], anchored at the left end.
        let phase_in = |om: f64| ph_prev + wrap_pi(l(om).arg() - l_prev.arg());
        // Gain crossover: ln|L| changes sign.
        let (g0, g1) = (l_prev.norm().ln(), lw.norm().ln());
        if g0 == 0.0 || (g0 < 0.0) != (g1 < 0.0) {
            let wc = bisect(w_prev, w, |om| l(om).norm().ln(), g0);
            let pm = wrap_pi(PI + phase_in(wc)).to_degrees();
            gain_crossings.push(Crossing {
                omega: wc,
                margin: pm,
            });
        }
        // Phase crossover: the unwrapped phase passes an odd multiple of pi.
        let k0 = ((ph_prev - PI) / (2.0 * PI)).floor();
        let k1 = ((ph - PI) / (2.0 * PI)).floor();
        if k0 != k1 {
            let level = PI + 2.0 * PI * k0.max(k1);
            let wp = bisect(w_prev, w, |om| phase_in(om) - level, ph_prev - level);
            let gm = -20.0 * l(wp).norm().log10();
            phase_crossings.push(Crossing {
                omega: wp,
                margin: gm,
            });
        }
        w_prev = w;
        l_prev = lw;
        ph_prev = ph;
    }
    let pm = gain_crossings
        .iter()
        .min_by(|a, b| a.margin.total_cmp(&b.margin))
        .copied();
    let gm = phase_crossings
        .iter()
        .min_by(|a, b| a.margin.abs().total_cmp(&b.margin.abs()))
        .copied();
    Ok(Margins {
        gain_crossings,
        phase_crossings,
        phase_margin_deg: pm.map(|c| c.margin),
        gain_crossover: pm.map(|c| c.omega),
        gain_margin_db: gm.map(|c| c.margin),
        phase_crossover: gm.map(|c| c.omega),
    })
}

/// Bisection on log omega for a sign change of `f` in `[a, b]`; `fa = f(a)`.
fn bisect(a: f64, b: f64, f: impl Fn(f64) -> f64, fa: f64) -> f64 {
    let (mut lo, mut hi) = (a.ln(), b.ln());
    let mut flo = fa;
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        let fm = f(mid.exp());
        if fm == 0.0 {
            return mid.exp();
        }
        if (fm < 0.0) == (flo < 0.0) {
            lo = mid;
            flo = fm;
        } else {
            hi = mid;
        }
    }
    (0.5 * (lo + hi)).exp()
}
