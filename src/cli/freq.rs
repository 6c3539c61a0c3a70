//! `qube freq {open|closed} LOG... [--plot FIG.png|svg] [--json]`: frequency validation from
//! sine experiments (report sections 4, 7, 9.3). Thin: read each log, estimate gain and phase
//! (`qube_plant::freqest`), compare with the model (`qube_ocp::ident::freqval`), plot.

use clap::{Args, Subcommand, ValueEnum};
use nalgebra::Complex;
use qube_ocp::ident::freqval::{
    closed_loop_point, linear_response, open_loop_point, split_segments, zoh_factor,
};
use qube_ocp::ident::log::read_experiment;
use qube_ocp::ident::plot::{bode_figure, unwrap_deg, BodeSeries, Mark};
use qube_ocp::ident::sem::{simulate, InitialState};
use qube_ocp::ident::Record;
use qube_plant::freqest::{FreqEstSettings, FreqMethod};
use qube_plant::Method;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Estimator {
    /// Least-squares sine fit (with drift).
    Ls,
    /// FFT peak over whole periods.
    Fft,
}

/// Options shared by both validations.
#[derive(Debug, Args)]
pub struct Common {
    /// Sine-experiment logs (`.mcap` or `.csv`); each holds one frequency, or several in
    /// consecutive segments of `--segment` seconds.
    #[arg(value_name = "LOG", required = true)]
    pub logs: Vec<PathBuf>,
    /// Model parameters (default: the built-in set).
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Length of each constant-frequency segment in a log [s] (default: the whole log).
    #[arg(long, value_name = "S")]
    pub segment: Option<f64>,
    /// Transient discarded at the start of each experiment or segment [s].
    #[arg(long, default_value_t = 10.0)]
    pub settle: f64,
    #[arg(long, value_enum, default_value = "ls")]
    pub estimator: Estimator,
    /// Bode figure (`.png` or `.svg`).
    #[arg(long, value_name = "FIG")]
    pub plot: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct FreqArgs {
    #[command(subcommand)]
    pub kind: Kind,
}

#[derive(Debug, Subcommand)]
pub enum Kind {
    /// Open loop (4): V -> theta and V -> alpha against the model linearised hanging down.
    Open {
        #[command(flatten)]
        common: Common,
        /// Output amplitude below this many encoder counts is marked as under the floor.
        #[arg(long, default_value_t = 4.0)]
        floor_counts: f64,
        /// Also simulate each logged input on the nonlinear model and estimate its points.
        #[arg(long)]
        simulate: bool,
    },
    /// Closed loop (7, 9.3): theta_ref -> theta, against the PID loop when gains are given.
    Closed {
        #[command(flatten)]
        common: Common,
        /// PID gains (the report's IFB form) for the model curve: Kp,Ki,Kd,N.
        #[arg(long, value_delimiter = ',', value_name = "KP,KI,KD,N")]
        pid: Option<Vec<f64>>,
    },
}

/// One experiment: its record and, for closed loop, its `theta_ref`.
type Experiment = (Record, Option<Vec<f64>>);

fn experiments(c: &Common) -> Result<Vec<Experiment>, String> {
    let mut out = vec![];
    for path in &c.logs {
        let e = read_experiment(path).map_err(|e| e.to_string())?;
        match c.segment {
            Some(seg) => {
                if seg.is_nan() || seg <= c.settle {
                    return Err(format!(
                        "--segment ({seg} s) must be longer than --settle ({} s)",
                        c.settle
                    ));
                }
                let full = Record {
                    t: e.record.t.clone(),
                    v: e.theta_ref.clone().unwrap_or_else(|| e.record.v.clone()),
                    theta: e.record.theta.clone(),
                    alpha: e.record.alpha.clone(),
                };
                // Split the record, and the reference alongside it (carried in `v`).
                let parts = split_segments(&e.record, seg);
                let refs = split_segments(&full, seg);
                for (r, q) in parts.into_iter().zip(refs) {
                    let rr = e.theta_ref.as_ref().map(|_| q.v);
                    out.push((r, rr));
                }
            }
            None => out.push((e.record, e.theta_ref)),
        }
    }
    Ok(out)
}

fn est(c: &Common, t0: f64) -> FreqEstSettings {
    FreqEstSettings {
        method: match c.estimator {
            Estimator::Ls => FreqMethod::LeastSquares,
            Estimator::Fft => FreqMethod::FftPeak,
        },
        w: None,
        t_settle: t0 + c.settle,
        detrend: true,
    }
}

fn log_grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let (a, b) = (lo.ln(), hi.ln());
    (0..n)
        .map(|i| (a + (b - a) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

/// Put a measured phase on the branch nearest the model's (for plotting).
fn near(deg: f64, model: f64) -> f64 {
    deg + 360.0 * ((model - deg) / 360.0).round()
}

/// `qube freq ...`.
pub fn run(args: FreqArgs) -> Result<(), String> {
    match args.kind {
        Kind::Open {
            common,
            floor_counts,
            simulate: sim,
        } => {
            let p = crate::cli::plant::load_params(common.params.as_ref())?;
            let mut pts = vec![];
            let mut sims = vec![];
            for (rec, _) in experiments(&common)? {
                let s = est(&common, rec.t[0]);
                let q = open_loop_point(&rec, &p, &s, floor_counts).map_err(|e| e.to_string())?;
                if sim {
                    let xs = simulate(&rec, &p, Method::Rk4, InitialState::AtRestFromData);
                    let srec = Record {
                        theta: xs.iter().map(|x| x[0]).collect(),
                        alpha: xs.iter().map(|x| x[1]).collect(),
                        ..rec.clone()
                    };
                    let s = FreqEstSettings { w: Some(q.w), ..s };
                    sims.push(open_loop_point(&srec, &p, &s, 0.0).map_err(|e| e.to_string())?);
                }
                pts.push(q);
            }
            if common.json {
                let v = serde_json::json!({ "measured": pts, "simulated": sims });
                println!(
                    "{}",
                    serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?
                );
            } else {
                println!(
                    "open-loop frequency validation (model linearised hanging down, ZOH included)"
                );
                println!("  w [rad/s] | theta dB (model)  deg (model)  err dB/deg     | alpha dB (model)  deg (model)  err dB/deg");
                for q in &pts {
                    println!(
                        "  {:9.3} | {:+7.2} ({:+7.2}) {:+7.1} ({:+7.1}) {:+5.2}/{:+5.1}{} | {:+7.2} ({:+7.2}) {:+7.1} ({:+7.1}) {:+5.2}/{:+5.1}{}",
                        q.w,
                        q.theta.gain_db(),
                        q.model_theta_db,
                        q.theta.phase_deg(),
                        q.model_theta_deg,
                        q.theta_err_db,
                        q.theta_err_deg,
                        if q.theta_valid { " " } else { "*" },
                        q.alpha.gain_db(),
                        q.model_alpha_db,
                        q.alpha.phase_deg(),
                        q.model_alpha_deg,
                        q.alpha_err_db,
                        q.alpha_err_deg,
                        if q.alpha_valid { " " } else { "*" },
                    );
                }
                println!("  (* = output below the quantisation floor of {floor_counts} counts)");
            }
            if let Some(fig) = &common.plot {
                let lo = pts.iter().map(|q| q.w).fold(f64::INFINITY, f64::min) / 2.0;
                let hi = pts.iter().map(|q| q.w).fold(0.0, f64::max) * 2.0;
                let ws = log_grid(lo.max(1e-3), hi.max(lo * 4.0), 400);
                let ts = p.Ts;
                let g: Vec<(Complex<f64>, Complex<f64>)> = ws
                    .iter()
                    .map(|&w| {
                        let (a, b) = linear_response(&p, w);
                        let z = zoh_factor(w, ts);
                        (a * z, b * z)
                    })
                    .collect();
                let db = |c: Complex<f64>| 20.0 * c.norm().log10();
                let mt: Vec<f64> =
                    unwrap_deg(&g.iter().map(|c| c.0.arg().to_degrees()).collect::<Vec<_>>());
                let ma: Vec<f64> =
                    unwrap_deg(&g.iter().map(|c| c.1.arg().to_degrees()).collect::<Vec<_>>());
                let model_at = |m: &[f64], w: f64| {
                    let i = ws.partition_point(|&x| x < w).min(ws.len() - 1);
                    m[i]
                };
                let mut series = vec![
                    BodeSeries {
                        label: "theta/V model".into(),
                        w: ws.clone(),
                        db: g.iter().map(|c| db(c.0)).collect(),
                        deg: mt.clone(),
                        mark: Mark::Line,
                        color: 0,
                    },
                    BodeSeries {
                        label: "alpha/V model".into(),
                        w: ws.clone(),
                        db: g.iter().map(|c| db(c.1)).collect(),
                        deg: ma.clone(),
                        mark: Mark::Line,
                        color: 1,
                    },
                ];
                let pick = |v: &[qube_ocp::ident::freqval::OpenLoopPoint],
                            th: bool,
                            label: &str,
                            mark,
                            color| BodeSeries {
                    label: label.into(),
                    w: v.iter().map(|q| q.w).collect(),
                    db: v
                        .iter()
                        .map(|q| {
                            if th {
                                q.theta.gain_db()
                            } else {
                                q.alpha.gain_db()
                            }
                        })
                        .collect(),
                    deg: v
                        .iter()
                        .map(|q| {
                            let (d, m) = if th {
                                (q.theta.phase_deg(), &mt)
                            } else {
                                (q.alpha.phase_deg(), &ma)
                            };
                            near(d, model_at(m, q.w))
                        })
                        .collect(),
                    mark,
                    color,
                };
                series.push(pick(&pts, true, "theta measured", Mark::Circle, 0));
                series.push(pick(&pts, false, "alpha measured", Mark::Circle, 1));
                if !sims.is_empty() {
                    series.push(pick(&sims, true, "theta simulated", Mark::Cross, 2));
                    series.push(pick(&sims, false, "alpha simulated", Mark::Cross, 3));
                }
                bode_figure(fig, "Open-loop frequency validation", &series)?;
            }
            Ok(())
        }
        Kind::Closed { common, pid } => {
            let p = crate::cli::plant::load_params(common.params.as_ref())?;
            let gains = match pid {
                Some(v) if v.len() != 4 => {
                    return Err(format!(
                        "--pid needs four values KP,KI,KD,N, got {}",
                        v.len()
                    ));
                }
                Some(v) => {
                    let g = qube_mpc::pid::PidGains {
                        kp: v[0],
                        ki: v[1],
                        kd: v[2],
                        n: v[3],
                    };
                    g.validate().map_err(|e| e.to_string())?;
                    Some(g)
                }
                None => None,
            };
            let g_down = qube_mpc::pid::TransferFunction::theta_over_v_down(&p);
            let ts = p.Ts;
            let model = |w: f64| {
                let gains = gains.expect("model used only with gains");
                let l = gains.loop_at(&g_down, Complex::new(0.0, w)) * zoh_factor(w, ts);
                l / (Complex::new(1.0, 0.0) + l)
            };
            let mut pts = vec![];
            for (rec, r) in experiments(&common)? {
                let r = r.ok_or("closed-loop validation needs theta_ref in the log (the /command channel or a theta_ref CSV column)")?;
                let s = est(&common, rec.t[0]);
                let m: Option<&dyn Fn(f64) -> Complex<f64>> =
                    if gains.is_some() { Some(&model) } else { None };
                pts.push(
                    closed_loop_point(&rec.t, &r, &rec.theta, &s, m).map_err(|e| e.to_string())?,
                );
            }
            if common.json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&pts).map_err(|e| e.to_string())?
                );
            } else {
                println!("closed-loop frequency validation: theta_ref -> theta");
                for q in &pts {
                    print!(
                        "  w {:8.3} rad/s: {:+7.2} dB {:+7.1} deg",
                        q.w,
                        q.measured.gain_db(),
                        q.measured.phase_deg()
                    );
                    if let (Some(a), Some(b), Some(c), Some(d)) =
                        (q.model_db, q.model_deg, q.err_db, q.err_deg)
                    {
                        print!("  model {a:+7.2} dB {b:+7.1} deg  err {c:+.2} dB {d:+.1} deg");
                    }
                    println!();
                }
            }
            if let Some(fig) = &common.plot {
                let mut series = vec![];
                let lo = pts.iter().map(|q| q.w).fold(f64::INFINITY, f64::min) / 2.0;
                let hi = pts.iter().map(|q| q.w).fold(0.0, f64::max) * 2.0;
                let mut mdeg = vec![];
                let ws = log_grid(lo.max(1e-3), hi.max(lo * 4.0), 400);
                if gains.is_some() {
                    let g: Vec<Complex<f64>> = ws.iter().map(|&w| model(w)).collect();
                    mdeg = unwrap_deg(&g.iter().map(|c| c.arg().to_degrees()).collect::<Vec<_>>());
                    series.push(BodeSeries {
                        label: "closed-loop model".into(),
                        w: ws.clone(),
                        db: g.iter().map(|c| 20.0 * c.norm().log10()).collect(),
                        deg: mdeg.clone(),
                        mark: Mark::Line,
                        color: 0,
                    });
                }
                series.push(BodeSeries {
                    label: "measured".into(),
                    w: pts.iter().map(|q| q.w).collect(),
                    db: pts.iter().map(|q| q.measured.gain_db()).collect(),
                    deg: pts
                        .iter()
                        .map(|q| {
                            if mdeg.is_empty() {
                                q.measured.phase_deg()
                            } else {
                                let i = ws.partition_point(|&x| x < q.w).min(ws.len() - 1);
                                near(q.measured.phase_deg(), mdeg[i])
                            }
                        })
                        .collect(),
                    mark: Mark::Circle,
                    color: 1,
                });
                bode_figure(
                    fig,
                    "Closed-loop frequency validation (theta_ref -> theta)",
                    &series,
                )?;
            }
            Ok(())
        }
    }
}
