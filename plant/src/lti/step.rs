//! Step-response figures of a second-order pole pair (report section 5).

use super::C64;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Figures of the step response of a standard second-order system with the given pole pair:
/// `omega_n`, `xi`, peak time `pi / (omega_n sqrt(1 - xi^2))`, settling time
/// `4.6 / (xi omega_n)` (1 % band, as in the report) and overshoot
/// `100 exp(-pi xi / sqrt(1 - xi^2))`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepFigures {
    /// Natural frequency `omega_n` [rad/s] of the pole pair.
    pub omega_n: f64,
    /// Damping ratio `xi` (dimensionless).
    pub xi: f64,
    /// Peak time `pi / omega_d` \[s\] of the underdamped pair.
    pub peak_time_s: f64,
    /// 1 % settling time `4.6 / (xi omega_n)` \[s\], the report's definition.
    pub settling_time_s: f64,
    /// Percent overshoot of the step response [%].
    pub overshoot_pct: f64,
}

impl StepFigures {
    /// From one pole of a stable, underdamped pair (`re < 0`, `im != 0`); `None` otherwise.
    pub fn from_pole(p: C64) -> Option<Self> {
        if !(p.re < 0.0 && p.im != 0.0 && p.re.is_finite() && p.im.is_finite()) {
            return None;
        }
        let omega_n = p.norm();
        let xi = -p.re / omega_n;
        let wd = omega_n * (1.0 - xi * xi).sqrt();
        Some(Self {
            omega_n,
            xi,
            peak_time_s: PI / wd,
            settling_time_s: 4.6 / (xi * omega_n),
            overshoot_pct: 100.0 * (-PI * xi / (1.0 - xi * xi).sqrt()).exp(),
        })
    }
}

/// The dominant pole: the stable pole closest to the imaginary axis (largest real part), its
/// upper member if it is a complex pair. `None` if no pole is stable.
pub fn dominant_pole(poles: &[C64]) -> Option<C64> {
    poles
        .iter()
        .filter(|p| p.re < 0.0)
        .copied()
        .max_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)))
}
