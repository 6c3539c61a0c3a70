//! The report's section-12 figure of a swing-up sequence (`qube fhocp --plot`, `qube plot
//! TRAJ`): theta, alpha and V against time, the 2 ms re-simulation drawn through the
//! shooting nodes (markers), the bounds `|theta| <= theta_max`, `|V| <= voltage_max` dashed,
//! and the supervisor's catch window (the band around upright, shaded from the time the
//! re-simulation first enters it). A family (`qube fhocp --sweep`) is drawn the same way, one
//! colour per member, without the node markers. PNG or SVG by the extension.

use plotters::coord::Shift;
use plotters::prelude::*;
use qube_ocp::fhocp::Trajectory;
use qube_runtime::supervisor::SupervisorConfig;
use std::path::Path;

/// The first time the re-simulation of `tr` is in the catch window of `cfg` (the catch a
/// replay hands over at), if it gets there.
pub fn catch_time(tr: &Trajectory, cfg: &SupervisorConfig) -> Option<f64> {
    let r = &tr.resim;
    r.t.iter()
        .zip(&r.x)
        .find(|(_, x)| cfg.in_catch_window(x[1], x[2], x[3]))
        .map(|(t, _)| *t)
}

/// One member of a figure and its legend text.
pub struct Member<'a> {
    pub tr: &'a Trajectory,
    pub label: String,
}

/// Draw `members` into `out` (`.png` or `.svg`, 1200 x 1000); one member gets its nodes
/// marked and its catch time named in the title.
pub fn plot_trajectories(members: &[Member<'_>], out: &Path, title: &str) -> Result<(), String> {
    super::register_fonts();
    if members.is_empty() {
        return Err(format!("{}: no trajectory to plot", out.display()));
    }
    if let Some(dir) = out.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
    }
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let size = (1200, 1000);
    match ext.as_str() {
        "png" => {
            let root = BitMapBackend::new(out, size).into_drawing_area();
            draw(&root, members, title)
                .map_err(|e| format!("{}: cannot draw: {e}", out.display()))?;
            root.present()
                .map_err(|e| format!("{}: cannot write: {e}", out.display()))
        }
        "svg" => {
            let root = SVGBackend::new(out, size).into_drawing_area();
            draw(&root, members, title)
                .map_err(|e| format!("{}: cannot draw: {e}", out.display()))?;
            root.present()
                .map_err(|e| format!("{}: cannot write: {e}", out.display()))
        }
        _ => Err(format!(
            "{}: plot file must end in .png or .svg",
            out.display()
        )),
    }
}

fn span(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let Some((lo, hi)) = super::finite_extent(v) else {
        return (-1.0, 1.0);
    };
    let p = ((hi - lo) * 0.06).max(1e-3);
    (lo - p, hi + p)
}

type Err = Box<dyn std::error::Error>;

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    members: &[Member<'_>],
    title: &str,
) -> Result<(), Err>
where
    DB::ErrorType: 'static,
{
    let cfg = SupervisorConfig::default();
    let single = members.len() == 1;
    root.fill(&WHITE)?;
    let first = members[0].tr;
    let title = if single {
        let c = catch_time(first, &cfg).map_or("never".to_string(), |t| format!("{t:.2} s"));
        format!(
            "{title}: cost {:.2}, {:?}, catch window at {c}",
            first.cost, first.status
        )
    } else {
        format!("{title}: {} sequences", members.len())
    };
    let root = root.titled(&title, ("sans-serif", 22))?;
    let panels = root.split_evenly((3, 1));
    let t1 = members
        .iter()
        .map(|m| m.tr.horizon())
        .fold(0.0, f64::max)
        .max(1e-3);
    let colour = |i: usize| -> RGBColor {
        if single {
            BLUE
        } else {
            let c = Palette99::pick(i).to_rgba();
            RGBColor(c.0, c.1, c.2)
        }
    };
    let deg = f64::to_degrees;
    // (label, state index or None for V, bound)
    let th_max = members
        .iter()
        .map(|m| m.tr.problem.theta_max_deg)
        .fold(0.0, f64::max);
    let v_max = members
        .iter()
        .map(|m| m.tr.problem.voltage_max)
        .fold(0.0, f64::max);
    for (p, panel) in panels.iter().enumerate() {
        let value = |m: &Member, k: usize, resim: bool| -> f64 {
            let (x, u) = if resim {
                (&m.tr.resim.x, &m.tr.resim.u)
            } else {
                (&m.tr.x, &m.tr.u)
            };
            match p {
                0 => deg(x[k][0]),
                1 => deg(x[k][1]),
                _ => u.get(k).copied().unwrap_or(0.0),
            }
        };
        let (mut lo, mut hi) = span(members.iter().flat_map(|m| {
            let n = if p == 2 {
                m.tr.resim.u.len()
            } else {
                m.tr.resim.x.len()
            };
            (0..n).map(move |k| value(m, k, true))
        }));
        let bound = match p {
            0 => Some(th_max),
            2 => Some(v_max),
            _ => None,
        };
        if let Some(b) = bound {
            lo = lo.min(-b * 1.05);
            hi = hi.max(b * 1.05);
        }
        let up = deg(first.problem.target[1]);
        let window = cfg.catch_angle_deg;
        if p == 1 {
            hi = hi.max(up + window * 1.5);
        }
        let mut c = ChartBuilder::on(panel)
            .margin(8)
            .x_label_area_size(if p == 2 { 40 } else { 30 })
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t1, lo..hi)?;
        let ydesc = ["theta [deg]", "alpha [deg] (0 down)", "V [V]"][p];
        let mut mesh = c.configure_mesh();
        mesh.y_desc(ydesc);
        if p == 2 {
            mesh.x_desc("t [s]");
        }
        mesh.draw()?;
        if p == 1 {
            // The catch window around the target's upright, shaded from the first entry.
            let t_in = if single {
                catch_time(first, &cfg)
            } else {
                None
            };
            c.draw_series(std::iter::once(Rectangle::new(
                [(0.0, up - window), (t1, up + window)],
                GREEN.mix(0.10).filled(),
            )))?
            .label(format!("catch window |alpha - up| < {window} deg"))
            .legend(|(x, y)| {
                Rectangle::new([(x, y - 5), (x + 20, y + 5)], GREEN.mix(0.3).filled())
            });
            if let Some(t) = t_in {
                c.draw_series(std::iter::once(Rectangle::new(
                    [(t, up - window), (t1, up + window)],
                    GREEN.mix(0.25).filled(),
                )))?;
                c.draw_series(DashedLineSeries::new(
                    [(t, lo), (t, hi)],
                    6,
                    4,
                    ShapeStyle::from(&GREEN).stroke_width(2),
                ))?
                .label(format!("enters at {t:.3} s"))
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
            }
        }
        if let Some(b) = bound {
            for s in [-b, b] {
                c.draw_series(DashedLineSeries::new(
                    [(0.0, s), (t1, s)],
                    8,
                    5,
                    ShapeStyle::from(&RED).stroke_width(1),
                ))?;
            }
        }
        for (i, m) in members.iter().enumerate() {
            let col = colour(i);
            let r = &m.tr.resim;
            let n = if p == 2 { r.u.len() } else { r.x.len() };
            let pts: Vec<(f64, f64)> = if p == 2 {
                // Zero-order hold: each substep's voltage over its step.
                (0..n)
                    .flat_map(|k| {
                        let v = value(m, k, true);
                        [(r.t[k], v), (r.t[k + 1], v)]
                    })
                    .collect()
            } else {
                (0..n).map(|k| (r.t[k], value(m, k, true))).collect()
            };
            let label = if single {
                "2 ms resimulation".to_string()
            } else {
                m.label.clone()
            };
            let s = c.draw_series(LineSeries::new(pts, ShapeStyle::from(&col).stroke_width(2)))?;
            if p == 0 || single {
                s.label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col));
            }
            if single && p < 2 {
                c.draw_series(
                    (0..m.tr.x.len())
                        .map(|k| Circle::new((m.tr.t[k], value(m, k, false)), 2, BLACK.filled())),
                )?
                .label("shooting nodes")
                .legend(|(x, y)| Circle::new((x + 10, y), 3, BLACK.filled()));
            }
        }
        if p == 0 || single || p == 1 {
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use qube_ocp::fhocp::{solve_default, Init, Problem};
    use qube_ocp::nlp::SqpSettings;
    use qube_plant::Params;

    #[test]
    fn the_shipped_sequence_enters_the_catch_window_and_plots_in_both_formats() {
        let tr = Trajectory::load(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/data/fhocp_default.json"),
        )
        .unwrap();
        let t = catch_time(&tr, &SupervisorConfig::default()).unwrap();
        // The replay scenario reaches the window at ~2.3 s (scenarios/README.md).
        assert!((1.5..3.0).contains(&t), "{t}");
        let dir = std::env::temp_dir().join(format!("qube_fig_traj_{}", std::process::id()));
        let p = Problem {
            horizon: 1.0,
            intervals: 25,
            substeps: 4,
            ..Problem::default()
        };
        let other = solve_default(
            &p,
            &Params::default(),
            &Init::Zero,
            SqpSettings::default(),
            |_| {},
        )
        .unwrap();
        for ext in ["png", "svg"] {
            let out = dir.join(format!("one.{ext}"));
            let m = [Member {
                tr: &tr,
                label: "default".into(),
            }];
            plot_trajectories(&m, &out, "fhocp").unwrap();
            let len = std::fs::metadata(&out).unwrap().len();
            assert!(len > 20_000, "{ext}: {len} bytes");
            let fam = [
                Member {
                    tr: &tr,
                    label: "a".into(),
                },
                Member {
                    tr: &other,
                    label: "b".into(),
                },
            ];
            let out = dir.join(format!("family.{ext}"));
            plot_trajectories(&fam, &out, "family").unwrap();
            assert!(std::fs::metadata(&out).unwrap().len() > 20_000);
        }
        let svg = std::fs::read_to_string(dir.join("one.svg")).unwrap();
        assert!(svg.contains("catch window") && svg.contains("theta [deg]"));
        let e = plot_trajectories(
            &[Member {
                tr: &tr,
                label: String::new(),
            }],
            &dir.join("x.jpg"),
            "t",
        )
        .unwrap_err();
        assert!(e.contains(".png or .svg"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
