//! The figures the CLI draws (plotters). Only the CLI draws plots (DESIGN.md): the library
//! crates compute, this module renders.
//!
//! - [`bode`]: Bode figures of the frequency validation (`qube freq`).

pub mod bode;
