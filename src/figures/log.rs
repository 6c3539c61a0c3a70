//! `qube plot`: theta (with its reference), alpha, the applied voltage and the supervisor
//! mode against time, from an MCAP log, as a PNG (plotters' bitmap backend; text in the embedded
//! DejaVu Sans, see [`super::register_fonts`]).

use plotters::prelude::*;
use qube_plant::log::LogData;
use qube_runtime::Mode;
use std::path::Path;

use super::{cannot_draw as err, draw_legend, finite_extent, time_chart};

fn range(v: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let Some((lo, hi)) = finite_extent(v) else {
        return (-1.0, 1.0);
    };
    if hi - lo < 1e-9 {
        return (lo - 1.0, hi + 1.0);
    }
    let p = (hi - lo) * pad;
    (lo - p, hi + p)
}

/// Draw the four panels of `d` into `out` (PNG, 1200 x 1000).
pub fn plot_log(d: &LogData, out: &Path, title: &str) -> Result<(), String> {
    super::register_fonts();
    if d.t.is_empty() {
        // The caller names the log (`qube plot` checks before drawing); this is the figure.
        return Err(format!("{}: no measurements to draw", out.display()));
    }
    if let Some(dir) = out.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
    }
    let root = BitMapBackend::new(out, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err(out))?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(err(out))?;
    let panels = root.split_evenly((4, 1));
    let t0 = d.t[0];
    let t1 = *d.t.last().unwrap();
    let tr = t0..t1.max(t0 + 1e-3);
    let deg = |v: &[f64]| -> Vec<f64> { v.iter().map(|x| x.to_degrees()).collect() };
    let theta = deg(&d.theta);
    let theta_ref = deg(&d.theta_ref);
    let alpha = deg(&d.alpha);

    // theta
    let (lo, hi) = range(theta.iter().chain(theta_ref.iter()).copied(), 0.05);
    let mut c = time_chart(&panels[0], tr.clone(), lo..hi, 30).map_err(err(out))?;
    c.configure_mesh()
        .y_desc("theta [deg]")
        .draw()
        .map_err(err(out))?;
    c.draw_series(LineSeries::new(
        d.t.iter().copied().zip(theta.iter().copied()),
        &BLUE,
    ))
    .map_err(err(out))?
    .label("theta")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    if theta_ref.iter().any(|v| *v != 0.0) {
        c.draw_series(LineSeries::new(
            d.t.iter().copied().zip(theta_ref.iter().copied()),
            &RED,
        ))
        .map_err(err(out))?
        .label("theta_ref")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    }
    draw_legend(&mut c).map_err(err(out))?;

    // alpha
    let (lo, hi) = range(alpha.iter().copied(), 0.05);
    let mut c = time_chart(&panels[1], tr.clone(), lo..hi, 30).map_err(err(out))?;
    c.configure_mesh()
        .y_desc("alpha [deg] (0 down)")
        .draw()
        .map_err(err(out))?;
    c.draw_series(LineSeries::new(
        d.t.iter().copied().zip(alpha.iter().copied()),
        &BLUE,
    ))
    .map_err(err(out))?;

    // V
    let (lo, hi) = range(d.v_applied.iter().copied(), 0.05);
    let mut c = time_chart(&panels[2], tr.clone(), lo..hi, 30).map_err(err(out))?;
    c.configure_mesh()
        .y_desc("V applied [V]")
        .draw()
        .map_err(err(out))?;
    c.draw_series(LineSeries::new(
        d.t.iter().copied().zip(d.v_applied.iter().copied()),
        &BLACK,
    ))
    .map_err(err(out))?;

    // mode (a step plot over the state machine's order)
    let mut c = time_chart(&panels[3], tr.clone(), -0.5f64..6.5f64, 40).map_err(err(out))?;
    c.configure_mesh()
        .x_desc("t [s]")
        .y_desc("mode")
        .y_labels(7)
        .y_label_formatter(&|y| {
            let i = y.round() as i64;
            if (0..7).contains(&i) && (y - i as f64).abs() < 0.01 {
                Mode::ALL[i as usize].as_str().to_string()
            } else {
                String::new()
            }
        })
        .draw()
        .map_err(err(out))?;
    let mut pts = Vec::with_capacity(2 * d.mode.len() + 1);
    for (i, (&t, m)) in d.mode_t.iter().zip(&d.mode).enumerate() {
        if i > 0 {
            pts.push((t, pts.last().map_or(0.0, |p: &(f64, f64)| p.1)));
        }
        pts.push((t, Mode::from_name(m).unwrap_or_default().index() as f64));
    }
    if let Some(&(_, y)) = pts.last() {
        pts.push((t1, y));
    }
    c.draw_series(LineSeries::new(
        pts,
        ShapeStyle::from(&MAGENTA).stroke_width(2),
    ))
    .map_err(err(out))?;
    root.present().map_err(err(out))?;
    Ok(())
}
