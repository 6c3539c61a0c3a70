//! Linear analysis: linearisation, poles, transmission zeros, frequency response, stability
//! margins and the step-response figures of the report's section 5.
//!
//! Two layers:
//! - [`LinearModel`]: the plant linearised about any `(x, u)`, fixed-size (`A` 4x4, `B` 4x1,
//!   `C` 2x4 selecting theta and alpha), with the report's analysis as methods;
//! - [`Ss`] and [`Tf`]: small general SISO state-space / transfer-function types (dynamic
//!   size) that the PID design and any loop analysis reuse (series, feedback, evaluation at
//!   any `s`, poles, zeros), and [`margins()`], which takes the loop as a closure `omega -> L(j omega)`
//!   so that any loop (state-space, rational, with delays) can be analysed.
//!
//! Numerical notes (why it is done this way):
//! - Zeros are computed from the zero dynamics (relative degree `r`, the kernel of
//!   `[C; CA; ...; CA^{r-1}]` and the output-zeroing feedback), not from a difference of
//!   characteristic polynomials, which cancels catastrophically.
//! - A multiple zero is ill-conditioned: a double zero moves by about `sqrt(eps ||A||)`
//!   (the report prints alpha/V's double zero at the origin as `+-0.79e-7 i`, which is that
//!   artefact). Roots with `|z| <= ROOT_SNAP * max(1, spectral radius of A)` are therefore
//!   reported as exactly 0.
//! - Poles and zeros are sorted deterministically: by modulus, largest first, then by
//!   imaginary part, positive first (this is the order the report prints them in).
//! - Phases are unwrapped by choosing, at each frequency, the branch of `arg G(j omega)` closest
//!   to `arg k + sum arg(j omega - z_i) - sum arg(j omega - p_i)`, which is continuous in omega:
//!   the result does not depend on how dense the frequency grid is.
//!
//! Files by concern: [`linearize`] (the plant's [`LinearModel`] at an operating point),
//! [`ss`] (SISO [`Ss`]), [`state_space`] (MIMO, continuous or sampled [`StateSpace`]),
//! [`tf`] ([`Tf`]), [`poly`] (polynomials and root handling), [`lyap`] (Lyapunov
//! equations and the PBH controllability test the designs check with), [`freq`] (frequency
//! response points and the model's response to sines), [`margins`](mod@margins) and [`step`] (the
//! second-order step-response figures).

use nalgebra::Complex;

pub mod eig;
pub mod freq;
pub mod linearize;
pub mod lyap;
pub mod margins;
pub mod poly;
pub mod ss;
pub mod state_space;
pub mod step;
pub mod tf;

pub use eig::NumericError;
pub use freq::{linear_response, linear_response_at, zoh_factor, FreqPoint};
pub use linearize::{
    Equilibrium, LinearModel, LinearPlant, OperatingPoint, Output, UnknownEquilibrium,
};
pub use lyap::{lyap_continuous, lyap_discrete, uncontrollable_modes};
pub use margins::{margins, Crossing, MarginOptions, Margins};
pub use poly::{
    charpoly, eig_by_real_part, pole_mismatch, poly_add, poly_eval, poly_from_roots, poly_mul,
    poly_roots, sort_by_real_part, sort_roots,
};
pub use ss::Ss;
pub use state_space::{StateSpace, StateSpaceError};
pub use step::{dominant_pole, StepFigures};
pub use tf::Tf;

/// Complex number type used throughout the analysis.
pub type C64 = Complex<f64>;

/// Relative threshold below which a root is reported as exactly zero (see module docs).
pub const ROOT_SNAP: f64 = 1e-6;

/// Errors from the linear-analysis helpers (bad input, never a numerical "did not converge").
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinearError {
    /// Matrix dimensions do not fit together.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A matrix or coefficient is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// An option is out of range.
    #[error("invalid option `{key}`: {problem}")]
    Option {
        /// The option's name.
        key: &'static str,
        /// What is wrong with its value.
        problem: String,
    },
    /// A bounded decomposition failed (non-finite matrix, no convergence).
    #[error(transparent)]
    Numeric(#[from] NumericError),
}

#[cfg(test)]
mod tests;
