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

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::ops::Range;
use std::path::Path;

/// A panel of values against time.
pub(crate) type TimeChart<'a, DB> =
    ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The layout every time-series panel shares (margin, label areas), over `t` and `y`.
pub(crate) fn time_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    t: Range<f64>,
    y: Range<f64>,
    x_label_area: u32,
) -> Result<TimeChart<'_, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
    ChartBuilder::on(area)
        .margin(8)
        .x_label_area_size(x_label_area)
        .y_label_area_size(60)
        .build_cartesian_2d(t, y)
}

/// The legend box of a time-series panel.
pub(crate) fn draw_legend<'a, DB: DrawingBackend + 'a>(
    c: &mut TimeChart<'a, DB>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    c.configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
}

/// The smallest and largest finite value of `v` (None when none is finite).
pub(crate) fn finite_extent(v: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = v
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    lo.is_finite().then_some((lo, hi))
}

/// A drawing error as the one line the CLI prints: the figure's file and plotters' reason.
pub(crate) fn cannot_draw<E: std::fmt::Display>(out: &Path) -> impl Fn(E) -> String + '_ {
    move |e| format!("{}: cannot draw: {e}", out.display())
}
