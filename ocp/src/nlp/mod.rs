//! Direct multiple shooting for the pendulum and its SQP solver.
//!
//! - [`shooting`]: one interval of RK4 substeps with exact first- and second-order
//!   sensitivities (the exact Lagrangian Hessian by a second-order adjoint pass).
//! - [`kernel`]: the model's right-hand side and Jacobians with one `sin_cos` per point.
//! - [`second_order`]: the contracted Hessian of the model's right-hand side in closed form.
//! - [`sqp`]: the SQP ([`Sqp`]) over any OCP-QP backend, its settings, statuses and KKT
//!   residuals.

pub mod kernel;
pub mod second_order;
pub mod shooting;
pub mod sqp;

pub use shooting::{IntervalSpec, QuadCost};
pub use sqp::{
    HessianKind, IterLog, KktResiduals, MsOcp, Sqp, SqpError, SqpResult, SqpSettings, SqpStatus,
    WarmStart,
};
