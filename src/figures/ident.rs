//! `qube identify all --plot`: the model against the measurement, theta and alpha over time,
//! as a PNG (plotters' bitmap backend, the embedded font of [`super::register_fonts`]).

use plotters::prelude::*;
use std::path::Path;

use super::{cannot_draw as err, draw_legend, finite_extent, time_chart};

/// One angle measured and simulated.
pub struct FitPanel<'a> {
    pub label: &'a str,
    pub measured: &'a [f64],
    pub model: &'a [f64],
}

/// Draw one panel per angle (degrees) against `t` into `out` (PNG, 1200 x 400 per panel).
pub fn plot_fit(out: &Path, title: &str, t: &[f64], panels: &[FitPanel]) -> Result<(), String> {
    super::register_fonts();
    if t.len() < 2 || panels.is_empty() {
        return Err(format!("{}: nothing to plot", out.display()));
    }
    let root = BitMapBackend::new(out, (1200, 400 * panels.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(err(out))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err(out))?;
    let areas = root.split_evenly((panels.len(), 1));
    let tr = t[0]..t[t.len() - 1];
    for (area, p) in areas.iter().zip(panels) {
        let deg = |v: &[f64]| v.iter().map(|x| x.to_degrees()).collect::<Vec<f64>>();
        let (m, s) = (deg(p.measured), deg(p.model));
        let (lo, hi) = finite_extent(m.iter().chain(&s).copied())
            .unwrap_or((f64::INFINITY, f64::NEG_INFINITY));
        let pad = ((hi - lo) * 0.05).max(1e-3);
        let mut c = time_chart(area, tr.clone(), (lo - pad)..(hi + pad), 30).map_err(err(out))?;
        c.configure_mesh()
            .x_desc("t [s]")
            .y_desc(format!("{} [deg]", p.label))
            .draw()
            .map_err(err(out))?;
        c.draw_series(LineSeries::new(t.iter().copied().zip(m), &BLUE))
            .map_err(err(out))?
            .label("measured")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        c.draw_series(LineSeries::new(t.iter().copied().zip(s), &RED))
            .map_err(err(out))?
            .label("model")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        draw_legend(&mut c).map_err(err(out))?;
    }
    root.present().map_err(err(out))
}
