//! Bode figures like the report's figures 18, 19, 26 and 34-37: model curves as lines (solid or
//! dashed),
//! measured points as circles, simulated points as crosses; magnitude \[dB\] above, phase \[deg\]
//! below, log frequency axis in rad/s. PNG or SVG by the file extension.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    Line,
    /// A dashed line (a second model curve over the first, e.g. the continuous design over
    /// the loop as run).
    Dashed,
    Circle,
    Cross,
}

/// One series of a Bode figure.
#[derive(Debug, Clone, PartialEq)]
pub struct BodeSeries {
    pub label: String,
    pub w: Vec<f64>,
    pub db: Vec<f64>,
    pub deg: Vec<f64>,
    pub mark: Mark,
    /// Index into a fixed palette.
    pub color: usize,
}

const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(23, 190, 207),
];

/// Unwrap a phase sequence in degrees (successive jumps above 180 deg removed).
pub fn unwrap_deg(deg: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(deg.len());
    let mut off = 0.0;
    for (i, &d) in deg.iter().enumerate() {
        if i > 0 {
            let prev = deg[i - 1] + off;
            while d + off - prev > 180.0 {
                off -= 360.0;
            }
            while d + off - prev < -180.0 {
                off += 360.0;
            }
        }
        out.push(d + off);
    }
    out
}

/// Write a Bode figure to `path` (`.png` or `.svg`).
pub fn bode_figure(path: &Path, title: &str, series: &[BodeSeries]) -> Result<(), String> {
    super::register_fonts();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match ext.as_str() {
        "png" => {
            let root = BitMapBackend::new(path, (1000, 800)).into_drawing_area();
            draw(&root, title, series)?;
            root.present()
                .map_err(|e| format!("{}: {e}", path.display()))
        }
        "svg" => {
            let root = SVGBackend::new(path, (1000, 800)).into_drawing_area();
            draw(&root, title, series)?;
            root.present()
                .map_err(|e| format!("{}: {e}", path.display()))
        }
        _ => Err(format!(
            "{}: plot file must end in .png or .svg",
            path.display()
        )),
    }
}

fn range(series: &[BodeSeries], f: impl Fn(&BodeSeries) -> &Vec<f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for &v in f(s) {
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        return (lo - 1.0, hi + 1.0);
    }
    (lo, hi)
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    series: &[BodeSeries],
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(err)?;
    let (upper, lower) = root.split_vertically(390);
    let (w0, w1) = range(series, |s| &s.w);
    let (mut w0, mut w1) = (w0.max(1e-6) * 0.9, w1.max(1e-6) * 1.1);
    // Span at least a decade, so the log axis has a labelled power of ten.
    if w1 / w0 < 12.0 {
        let c = (w0 * w1).sqrt();
        (w0, w1) = (c / 12f64.sqrt(), c * 12f64.sqrt());
    }
    for (area, is_mag) in [(&upper, true), (&lower, false)] {
        let (y0, y1) = if is_mag {
            range(series, |s| &s.db)
        } else {
            range(series, |s| &s.deg)
        };
        let pad = 0.05 * (y1 - y0);
        let mut chart = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d((w0..w1).log_scale(), (y0 - pad)..(y1 + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("w [rad/s]")
            .y_desc(if is_mag {
                "magnitude [dB]"
            } else {
                "phase [deg]"
            })
            .draw()
            .map_err(err)?;
        for s in series {
            let c = PALETTE[s.color % PALETTE.len()];
            let ys = if is_mag { &s.db } else { &s.deg };
            let pts: Vec<(f64, f64)> =
                s.w.iter()
                    .copied()
                    .zip(ys.iter().copied())
                    .filter(|p| p.1.is_finite())
                    .collect();
            let anno = match s.mark {
                Mark::Line => chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                    .map_err(err)?,
                Mark::Dashed => chart
                    .draw_series(DashedLineSeries::new(pts, 8, 6, c.stroke_width(2)))
                    .map_err(err)?,
                Mark::Circle => chart
                    .draw_series(
                        pts.into_iter()
                            .map(|p| Circle::new(p, 5, c.stroke_width(2))),
                    )
                    .map_err(err)?,
                Mark::Cross => chart
                    .draw_series(pts.into_iter().map(|p| Cross::new(p, 5, c.stroke_width(2))))
                    .map_err(err)?,
            };
            if is_mag {
                // The legend shows each series as it is drawn.
                let anno = anno.label(s.label.clone());
                match s.mark {
                    Mark::Line | Mark::Dashed => anno.legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                    }),
                    Mark::Circle => {
                        anno.legend(move |(x, y)| Circle::new((x + 10, y), 5, c.stroke_width(2)))
                    }
                    Mark::Cross => {
                        anno.legend(move |(x, y)| Cross::new((x + 10, y), 5, c.stroke_width(2)))
                    }
                };
            }
        }
        if is_mag {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(err)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unwrap_removes_jumps() {
        let u = unwrap_deg(&[-170.0, 175.0, 160.0, -175.0]);
        assert_eq!(u, vec![-170.0, -185.0, -200.0, -175.0]);
    }
}
