//! Frequency response of a linear state-space model, continuous or sampled:
//! `G = C (sI - A)^-1 B + D` at `s = j w` (continuous) or at `z = e^{j w Ts}` (discrete).
//!
//! The closed-loop model curves of the frequency validation (7, 9.3) are computed from the
//! assembled loop (plant, estimator and controller states together, see
//! `qube_mpc::closed_loop`), not from a fitted transfer function, so this evaluates the
//! state-space form directly with one complex LU per frequency, which stays well conditioned
//! where a polynomial transfer function of order 10+ would not.

use nalgebra::{Complex, DMatrix};

/// A linear time-invariant model `x' = A x + B u, y = C x + D u` (`ts = None`) or
/// `x_{k+1} = A x_k + B u_k, y_k = C x_k + D u_k` (`ts = Some(Ts)`).
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace {
    /// State matrix `A` (n x n).
    pub a: DMatrix<f64>,
    /// Input matrix `B` (n x m).
    pub b: DMatrix<f64>,
    /// Output matrix `C` (p x n).
    pub c: DMatrix<f64>,
    /// Feed-through `D` (p x m).
    pub d: DMatrix<f64>,
    /// Sample time of a discrete model; `None` for continuous time.
    pub ts: Option<f64>,
}

/// Inconsistent dimensions or a bad sample time.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("state-space model: {0}")]
pub struct StateSpaceError(pub String);

impl StateSpace {
    /// Build and check the dimensions (`A` n x n, `B` n x m, `C` p x n, `D` p x m) and, for a
    /// discrete model, that `Ts > 0`.
    pub fn new(
        a: DMatrix<f64>,
        b: DMatrix<f64>,
        c: DMatrix<f64>,
        d: DMatrix<f64>,
        ts: Option<f64>,
    ) -> Result<Self, StateSpaceError> {
        let n = a.nrows();
        if a.ncols() != n || b.nrows() != n || c.ncols() != n {
            return Err(StateSpaceError(format!(
                "A {}x{}, B {}x{}, C {}x{} do not fit",
                a.nrows(),
                a.ncols(),
                b.nrows(),
                b.ncols(),
                c.nrows(),
                c.ncols()
            )));
        }
        if d.nrows() != c.nrows() || d.ncols() != b.ncols() {
            return Err(StateSpaceError(format!(
                "D is {}x{}, need {}x{}",
                d.nrows(),
                d.ncols(),
                c.nrows(),
                b.ncols()
            )));
        }
        if let Some(t) = ts {
            if !(t.is_finite() && t > 0.0) {
                return Err(StateSpaceError(format!("sample time must be > 0, got {t}")));
            }
        }
        Ok(Self { a, b, c, d, ts })
    }

    /// Number of states.
    pub fn order(&self) -> usize {
        self.a.nrows()
    }

    /// The transfer-function variable at angular frequency `w` [rad/s]: `j w` or
    /// `e^{j w Ts}`.
    pub fn variable(&self, w: f64) -> Complex<f64> {
        match self.ts {
            None => Complex::new(0.0, w),
            Some(ts) => Complex::from_polar(1.0, w * ts),
        }
    }

    /// `G(s) = C (s I - A)^-1 B + D` at a given complex `s` (p x m). `None` if `s` is an
    /// eigenvalue of `A`.
    pub fn eval(&self, s: Complex<f64>) -> Option<DMatrix<Complex<f64>>> {
        let n = self.order();
        let cx = |m: &DMatrix<f64>| m.map(|v| Complex::new(v, 0.0));
        let mut m = -cx(&self.a);
        for i in 0..n {
            m[(i, i)] += s;
        }
        let x = m.lu().solve(&cx(&self.b))?;
        let g = cx(&self.c) * x + cx(&self.d);
        g.iter()
            .all(|v| v.re.is_finite() && v.im.is_finite())
            .then_some(g)
    }

    /// Frequency response at `w` [rad/s] (p x m).
    pub fn response(&self, w: f64) -> Option<DMatrix<Complex<f64>>> {
        self.eval(self.variable(w))
    }

    /// Eigenvalues of `A` (poles of the model, s- or z-plane).
    pub fn poles(&self) -> Result<Vec<Complex<f64>>, super::NumericError> {
        super::eig::eigenvalues(&self.a)
    }

    /// Asymptotically stable: every pole in the open left half plane (continuous) or inside
    /// the unit circle (discrete); false when the poles cannot be computed.
    pub fn is_stable(&self) -> bool {
        self.poles().is_ok_and(|p| {
            p.iter().all(|p| match self.ts {
                None => p.re < 0.0,
                Some(_) => p.norm() < 1.0,
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn first_order(a: f64, ts: Option<f64>) -> StateSpace {
        StateSpace::new(
            DMatrix::from_element(1, 1, a),
            DMatrix::from_element(1, 1, 1.0),
            DMatrix::from_element(1, 1, 2.0),
            DMatrix::from_element(1, 1, 0.5),
            ts,
        )
        .unwrap()
    }

    #[test]
    fn continuous_first_order_matches_its_transfer_function() {
        // 2 / (s + 3) + 0.5 at s = 4j.
        let g = first_order(-3.0, None).response(4.0).unwrap()[(0, 0)];
        let want = Complex::new(2.0, 0.0) / Complex::new(3.0, 4.0) + 0.5;
        assert!((g - want).norm() < 1e-14, "{g} vs {want}");
    }

    #[test]
    fn discrete_response_matches_the_simulated_sine_steady_state() {
        // x_{k+1} = 0.9 x_k + u_k, y = 2 x + 0.5 u, driven by cos(w k): the steady state is
        // Re(G e^{j w k}) (independent derivation by simulation).
        let ss = first_order(0.9, Some(0.01));
        let w = 30.0;
        let g = ss.response(w).unwrap()[(0, 0)];
        let mut x = 0.0;
        let mut err: f64 = 0.0;
        for k in 0..2000 {
            let u = (w * 0.01 * k as f64).cos();
            let y = 2.0 * x + 0.5 * u;
            if k > 1000 {
                let want = (g * Complex::from_polar(1.0, w * 0.01 * k as f64)).re;
                err = err.max((y - want).abs());
            }
            x = 0.9 * x + u;
        }
        assert!(err < 1e-9, "{err}");
        assert!(ss.is_stable());
        assert!(!first_order(1.1, Some(0.01)).is_stable());
    }

    #[test]
    fn bad_dimensions_are_rejected() {
        let e = StateSpace::new(
            DMatrix::zeros(2, 2),
            DMatrix::zeros(3, 1),
            DMatrix::zeros(1, 2),
            DMatrix::zeros(1, 1),
            None,
        )
        .unwrap_err();
        assert!(e.to_string().contains("do not fit"), "{e}");
        assert!(StateSpace::new(
            DMatrix::zeros(1, 1),
            DMatrix::zeros(1, 1),
            DMatrix::zeros(1, 1),
            DMatrix::zeros(1, 1),
            Some(0.0)
        )
        .is_err());
    }
}
