//! `qube-mpc`: model-based feedback design, estimation and (in `ltv`) the LTV-MPC.
//!
//! Design ([`riccati`], [`lqr`], [`place`], [`pid`], [`kalman`], settings and their defaults in
//! [`spec`], all of it at once in [`design::Designs`], and one design at a time as the runtime
//! builds its controllers and estimators in [`design`]) runs once at setup on `DMatrix` and is computed from a
//! [`qube_plant::Params`], never hard-coded. Estimation ([`estimators`]: filtered derivative,
//! Luenberger, Kalman, EKF behind one [`estimators::Estimator`] trait) is the per-tick,
//! allocation-free, fixed-size part.
//!
//! Sign convention everywhere: state feedback `u = -K (x - x_ref)` with
//! `x_ref = [theta_ref, pi, 0, 0]`.

#![warn(missing_docs)]
pub mod closed_loop;
pub mod design;
pub mod estimators;
pub mod kalman;
pub mod lqr;
pub mod ltv;
pub mod pid;
pub mod place;
pub mod riccati;
pub mod spec;
