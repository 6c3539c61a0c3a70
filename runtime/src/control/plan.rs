//! What a controller plans and how it may be retuned while running: the two small things the
//! live view (the 3D scene's ghosts) and live steering (the MPC weights) ask of a controller.
//! Both are `Copy` and fixed-size, so they cross the tick without allocating.

/// Points of a [`Plan`]: the MPC's horizon resampled to this many (N = 50 stages -> every 5th).
pub const PLAN_POINTS: usize = 11;

/// A controller's plan for the scene: the predicted `(theta, alpha)` and the reference it
/// tracks, at `n` equally spaced times from the next sample on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Plan {
    /// Valid points in `predicted` and `reference`.
    pub n: u8,
    /// Time between points \[s\].
    pub dt: f32,
    /// Predicted `(theta, alpha)` \[rad\].
    pub predicted: [[f32; 2]; PLAN_POINTS],
    /// The reference `(theta, alpha)` at the same times \[rad\] (the FHOCP swing-up or the
    /// set-point).
    pub reference: [[f32; 2]; PLAN_POINTS],
}

impl Plan {
    /// The index into a horizon of `stages` stages of plan point `i` (first and last kept).
    pub fn stage_of(i: usize, stages: usize) -> usize {
        if PLAN_POINTS < 2 {
            return 0;
        }
        (i * stages + (PLAN_POINTS - 1) / 2) / (PLAN_POINTS - 1)
    }
}

/// A change of a running controller's tuning (validated by the controller, applied between
/// ticks, allocation-free).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Tuning {
    /// The MPC's stage weights: `q` on `[theta, alpha, theta_dot, alpha_dot]`, `r` on the
    /// input; `None` keeps the current one.
    MpcWeights {
        /// Weights on `[theta, alpha, theta_dot, alpha_dot]`.
        q: Option<[f64; 4]>,
        /// Weight on the input.
        r: Option<f64>,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_points_span_the_horizon() {
        assert_eq!(Plan::stage_of(0, 50), 0);
        assert_eq!(Plan::stage_of(PLAN_POINTS - 1, 50), 50);
        assert_eq!(Plan::stage_of(1, 50), 5);
        let idx: Vec<usize> = (0..PLAN_POINTS).map(|i| Plan::stage_of(i, 7)).collect();
        assert!(idx.windows(2).all(|w| w[0] <= w[1]) && idx[PLAN_POINTS - 1] == 7);
    }
}
