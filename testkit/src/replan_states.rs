//! The state sets of issue 17's re-plan figures, drawn the same way by the tests, the bench
//! and the example (`qube-ocp`), so that their figures speak of one set.
//!
//! States are `[theta, alpha, theta_dot, alpha_dot]` in rad and rad/s.

use rand::Rng;
use std::f64::consts::PI;

/// A perturbation of a plan's state: up to 10 deg in each angle and 1 rad/s in each rate (the
/// warm re-plan set, added to a state of the current plan).
pub fn perturbation<R: Rng>(rng: &mut R) -> [f64; 4] {
    [
        rng.random_range(-10f64..10.0).to_radians(),
        rng.random_range(-10f64..10.0).to_radians(),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    ]
}

/// An arbitrary state: |theta| <= 90 deg, any alpha, |rates| <= 10 rad/s (the cold re-plan
/// set).
pub fn arbitrary_state<R: Rng>(rng: &mut R) -> [f64; 4] {
    [
        rng.random_range(-90f64..90.0).to_radians(),
        rng.random_range(-PI..PI),
        rng.random_range(-10.0..10.0),
        rng.random_range(-10.0..10.0),
    ]
}
