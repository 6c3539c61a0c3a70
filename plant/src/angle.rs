//! Angles: wrapping to one turn, written once for every crate.
//!
//! Both wraps subtract the nearest whole number of turns, `a - 2 pi round(a / 2 pi)`: an
//! angle already within a half turn comes back bit for bit (no `a + pi - pi` round trip that
//! loses the low bits of a small angle), and a wound-up angle loses only the rounding of
//! `2 pi k`. They differ only in which end of the half-open interval an odd multiple of `pi`
//! goes to:
//! - [`wrap_pi`] to `(-pi, pi]`, the range of `atan2` and `arg`: phases, phase errors,
//!   offsets between trajectories;
//! - [`wrap_pi_closed_below`] to `[-pi, pi)`: the runtime's `alpha_up`, where the pendulum
//!   hanging exactly down reads `-pi` (logs and controllers keep that reading).

use std::f64::consts::{PI, TAU};

/// `a` less the nearest whole number of turns, in `[-pi, pi]`.
#[inline]
fn less_turns(a: f64) -> f64 {
    a - TAU * (a / TAU).round()
}

/// `a` wrapped to `(-pi, pi]`.
#[inline]
pub fn wrap_pi(a: f64) -> f64 {
    let w = less_turns(a);
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// `a` wrapped to `[-pi, pi)`.
#[inline]
pub fn wrap_pi_closed_below(a: f64) -> f64 {
    let w = less_turns(a);
    if w >= PI {
        w - TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps_land_in_their_intervals_and_keep_the_angle() {
        for a in [
            -7.0,
            -3.0 * PI,
            -PI,
            -1.0,
            -0.0,
            0.0,
            1e-300,
            1.0,
            PI,
            4.0,
            13.0,
            3.0 * PI,
            1e6,
        ] {
            let (r, l) = (wrap_pi(a), wrap_pi_closed_below(a));
            assert!(r > -PI && r <= PI, "{a} -> {r}");
            assert!((-PI..PI).contains(&l), "{a} -> {l}");
            for w in [r, l] {
                // A whole number of turns apart.
                let turns = (a - w) / TAU;
                assert!((turns - turns.round()).abs() < 1e-9, "{a} -> {w}");
            }
        }
        assert_eq!(wrap_pi(-PI), PI);
        assert_eq!(wrap_pi(3.0 * PI), PI);
        assert_eq!(wrap_pi_closed_below(PI), -PI);
        assert_eq!(wrap_pi_closed_below(-PI), -PI);
        // Within a half turn an angle comes back exactly, however small.
        for a in [1e-17, -2.5e-12, 0.3, -3.1, PI - 1e-15] {
            assert_eq!(wrap_pi(a), a);
            assert_eq!(wrap_pi_closed_below(a), a);
        }
    }

    #[test]
    fn the_closed_below_wrap_is_the_runtimes_floor_formula() {
        // The runtime wrapped with `a - 2 pi floor((a + pi) / 2 pi)`: the same bits wherever
        // that formula lands in its interval (everything but the last ulp below an odd
        // multiple of pi, where `a + pi` rounds up a turn).
        let floor = |a: f64| a - TAU * ((a + PI) / TAU).floor();
        let mut a = -40.0;
        while a < 40.0 {
            assert_eq!(floor(a).to_bits(), wrap_pi_closed_below(a).to_bits(), "{a}");
            a += 0.0137;
        }
        for a in [0.0, PI, -PI, 3.0 * PI, -3.0 * PI, 0.0 - PI] {
            assert_eq!(floor(a).to_bits(), wrap_pi_closed_below(a).to_bits(), "{a}");
        }
    }
}
