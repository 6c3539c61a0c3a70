//! `qube-ocp`: optimal control problems and their solvers.
//!
//! The stage-structured [`qp::OcpQp`] is shared by the FHOCP's SQP and the LTV-MPC; solvers
//! implement [`qp::QpSolver`].

#![warn(missing_docs)]
pub mod fhocp;
pub mod nlp;
pub mod qp;
