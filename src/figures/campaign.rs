//! The campaign's summary figure (`qube campaign`): histograms of the catch time and of the
//! arm's largest excursion over the runs.

use qube_campaign::{Aggregate, RunOutcome};
use std::path::Path;

/// Summary plot: histograms of t_catch and of max |theta| (PNG).
pub fn plot_summary(a: &Aggregate, outs: &[RunOutcome], path: &Path) -> Result<(), String> {
    use plotters::prelude::*;
    super::register_fonts();
    if let Some(d) = path.parent() {
        if !d.as_os_str().is_empty() {
            std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
        }
    }
    let err = |e: &dyn std::fmt::Display| format!("{}: cannot draw: {e}", path.display());
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = format!(
        "{}: {} runs, success {:.1} % [{:.1}, {:.1}]",
        a.campaign,
        a.runs,
        100.0 * a.success_rate,
        100.0 * a.success_ci95[0],
        100.0 * a.success_ci95[1]
    );
    let root = root
        .titled(&title, ("sans-serif", 22))
        .map_err(|e| err(&e))?;
    let panels = root.split_evenly((1, 2));
    let series: [(Vec<f64>, &str); 2] = [
        (
            outs.iter().filter_map(|o| o.t_catch_s).collect(),
            "t_catch [s]",
        ),
        (
            outs.iter()
                .map(|o| o.max_abs_theta_deg_before_trip)
                .collect(),
            "max |theta| before any trip [deg]",
        ),
    ];
    for (p, (v, label)) in panels.iter().zip(series.iter()) {
        let bins = 40usize;
        let (lo, hi) = v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
                (l.min(x), h.max(x))
            });
        let (lo, hi) = if lo.is_finite() && hi > lo {
            (lo, hi)
        } else if lo.is_finite() {
            (lo - 0.5, lo + 0.5)
        } else {
            (0.0, 1.0)
        };
        let w = (hi - lo) / bins as f64;
        let mut counts = vec![0u64; bins];
        for &x in v {
            let i = (((x - lo) / w) as usize).min(bins - 1);
            counts[i] += 1;
        }
        let ymax = counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.05;
        let mut ch = ChartBuilder::on(p)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(lo..hi, 0.0..ymax)
            .map_err(|e| err(&e))?;
        ch.configure_mesh()
            .x_desc(*label)
            .y_desc("runs")
            .draw()
            .map_err(|e| err(&e))?;
        ch.draw_series(counts.iter().enumerate().map(|(i, &c)| {
            let x0 = lo + i as f64 * w;
            Rectangle::new([(x0, 0.0), (x0 + w, c as f64)], BLUE.mix(0.6).filled())
        }))
        .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
