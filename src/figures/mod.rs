//! The figures the CLI draws (plotters). Only the CLI draws plots (DESIGN.md): the library
//! crates compute, this module renders.
//!
//! - [`bode`]: Bode figures of the frequency validation (`qube freq`);
//! - [`campaign`]: the campaign summary (`qube campaign`);
//! - [`log`]: a run's log against time (`qube run`, `qube plot`).

pub mod bode;
pub mod campaign;
pub mod log;
