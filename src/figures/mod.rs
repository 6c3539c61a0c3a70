//! The figures the CLI draws (plotters). Only the CLI draws plots (DESIGN.md): the library
//! crates compute, this module renders.
//!
//! - [`bode`]: Bode figures of the frequency validation (`qube freq`);
//! - [`campaign`]: the campaign summary (`qube campaign`);
//! - [`log`]: a run's log against time (`qube run`, `qube plot`).
//! - [`ident`]: the identified model against the measurement (`qube identify all`).
//! - [`trajectory`]: a swing-up sequence or a family of them (`qube fhocp --plot`, `qube plot
//!   TRAJ`).
//!
//! Text is drawn with DejaVu Sans embedded in the binary (the `dejavu` crate, registered with
//! plotters' `ab_glyph` font backend), so drawing needs no system font library or font files.

pub mod bode;
pub mod campaign;
pub mod ident;
pub mod log;
pub mod trajectory;

/// Register the embedded DejaVu Sans as plotters' `sans-serif` family (once; every figure
/// calls this before drawing text).
pub fn register_fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            dejavu::sans::regular(),
        )
        .unwrap_or_else(|_| panic!("the embedded DejaVu Sans is a valid TrueType font"));
    });
}
