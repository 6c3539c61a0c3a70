//! `qube freq {open|closed} LOG... [--plot FIG.png|svg] [--json]`: frequency validation from
//! sine experiments (report sections 4, 7, 9.3). Thin: read each log, estimate gain and phase
//! (`qube_plant::freqest`), compare with the model (`qube_ident::freqval`), plot.

use crate::cli::exit::{load_failure, Code, Failure};
use crate::figures::bode::{bode_figure, unwrap_deg, BodeSeries, Mark};
use clap::{Args, Subcommand, ValueEnum};
use nalgebra::Complex;
use qube_ident::freqval::{closed_loop_point, open_loop_point, split_segments, ClosedLoopPoint};
use qube_ident::log::read_experiment;
use qube_ident::sem::{simulate, InitialState};
use qube_ident::Record;
use qube_mpc::closed_loop::ArmLoop;
use qube_mpc::design::{
    arm_loop, DesignFailure, EstimatorDesign, LoopDesign, PidDesign, StabiliserDesign,
    StabiliserKind,
};
use qube_mpc::estimators::EstimatorKind;
use qube_mpc::spec::DesignSpec;
use qube_plant::freqest::{FreqEstSettings, FreqMethod};
use qube_plant::lti::{linear_response, zoh_factor, StateSpace};
use qube_plant::Method;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Estimator {
    /// Least-squares sine fit (with drift).
    Ls,
    /// FFT peak over whole periods.
    Fft,
}

/// Controllers of a closed-loop model curve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LoopKind {
    /// Section 6/7: the IFB PID on the arm, pendulum hanging.
    Pid,
    /// Plain pole placement (8.1.1), upright.
    Pp,
    /// Plain LQR (8.1.2), upright.
    Lqr,
    /// Integral-extended pole placement (9.1).
    PpIntegral,
    /// Integral-extended LQR (9.2).
    LqrIntegral,
    /// Plain PP plus the outer PID (9.6).
    PpPid,
    /// Plain LQR plus the outer PID (9.6).
    LqrPid,
}

/// Estimators of a closed-loop model curve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ObserverKind {
    /// Filtered derivative (8.2.1), 100 Hz.
    Fd,
    /// Luenberger observer (8.2.2), the report's poles.
    Luenberger,
    /// Steady-state Kalman filter (8.2.3), the report's Q and R.
    Kalman,
    /// The true state; also the model of any linear observer on the exact model (the
    /// reference does not excite its error) and so of the EKF near upright.
    Exact,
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
    /// Length of each constant-frequency segment in a log, in s (default: the whole log).
    #[arg(long, value_name = "S")]
    pub segment: Option<f64>,
    /// Transient discarded at the start of each experiment or segment (s).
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
    /// Closed loop (7, 9.3): theta_ref -> theta against the loop's model, rebuilt from the
    /// design of the controller and estimator named in the log's scenario metadata (or by
    /// `--controller` / `--observer` / `--pid`).
    Closed {
        #[command(flatten)]
        common: Common,
        /// PID gains (the report's IFB form) for the model curve: Kp,Ki,Kd,N (instead of the
        /// logged scenario's; implies `--controller pid` unless another is given).
        #[arg(long, value_delimiter = ',', value_name = "KP,KI,KD,N")]
        pid: Option<Vec<f64>>,
        /// The controller of the model curve (default: the one the logged scenario ran).
        #[arg(long, value_enum)]
        controller: Option<LoopKind>,
        /// The estimator of the model curve (default: the one the logged scenario ran).
        #[arg(long, value_enum)]
        observer: Option<ObserverKind>,
        /// Arm amplitude below this many encoder counts is marked as under the floor.
        #[arg(long, default_value_t = 4.0)]
        floor_counts: f64,
        /// Also rerun each logged scenario on the nonlinear simulator (no quantisation, no
        /// noise) and estimate its points (the report's crosses).
        #[arg(long)]
        simulate: bool,
    },
}

/// One experiment: its record and, for closed loop, its `theta_ref`.
type Experiment = (Record, Option<Vec<f64>>);

fn experiments(c: &Common) -> Result<Vec<Experiment>, Failure> {
    let mut out = vec![];
    for path in &c.logs {
        let e = read_experiment(path).map_err(|e| load_failure(&e))?;
        out.extend(split(c, &e)?);
    }
    Ok(out)
}

/// One log as experiments: the whole of it, or its `--segment`s.
fn split(c: &Common, e: &qube_ident::log::Experiment) -> Result<Vec<Experiment>, String> {
    let Some(seg) = c.segment else {
        return Ok(vec![(e.record.clone(), e.theta_ref.clone())]);
    };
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
    Ok(parts
        .into_iter()
        .zip(refs)
        .map(|(r, q)| (r, e.theta_ref.as_ref().map(|_| q.v)))
        .collect())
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
pub fn run(args: FreqArgs) -> Result<(), Failure> {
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
                    println!("  {q}");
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
                let pick = |v: &[qube_ident::freqval::OpenLoopPoint],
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
        Kind::Closed {
            common,
            pid,
            controller,
            observer,
            floor_counts,
            simulate: sim,
        } => closed(&common, pid, controller, observer, floor_counts, sim),
    }
}

/// The loop a closed-loop log ran, rebuilt from its design: the model curves.
struct LoopModel {
    label: String,
    /// As run at `Ts` (what the sampled sine fit measures).
    discrete: StateSpace,
    /// The continuous-time design.
    continuous: StateSpace,
}

impl LoopModel {
    fn at(ss: &StateSpace, w: f64) -> Complex<f64> {
        ArmLoop::theta_over_ref(ss, w).unwrap_or(Complex::new(f64::NAN, f64::NAN))
    }
}

/// The controller as the runtime built it: the logged stabiliser when it is of kind `kind`
/// (else that kind with the design file's defaults), resolved by the scenario into
/// `qube-mpc`'s design ([`StabiliserSpec::design`](qube_runtime::scenario::StabiliserSpec::design));
/// `pid_gains` overrides the (outer) PID.
fn controller_design(
    kind: LoopKind,
    spec: Option<&qube_runtime::scenario::StabiliserSpec>,
    pid_src: &qube_runtime::scenario::PidSource,
    pid_gains: Option<qube_mpc::pid::PidGains>,
    estimator: Option<EstimatorDesign>,
) -> Result<LoopDesign, String> {
    let Some(sk) = stabiliser_kind(kind) else {
        return Ok(LoopDesign::ArmPid(match pid_gains {
            Some(g) => PidDesign::Given(g),
            None => pid_src.arm_design().map_err(|e| e.to_string())?,
        }));
    };
    let mut stabiliser = match spec {
        Some(s) if kind_of_stabiliser(s)? == kind => s.design().map_err(|e| e.to_string())?,
        _ => StabiliserDesign::of_kind(sk, &DesignSpec::default()),
    };
    if let (Some(g), StabiliserDesign::WithPid { pid, .. }) = (pid_gains, &mut stabiliser) {
        *pid = PidDesign::Given(g);
    }
    Ok(LoopDesign::Upright {
        stabiliser,
        estimator,
    })
}

/// The stabiliser kind of a `--controller` (`None`: the arm PID hanging down).
fn stabiliser_kind(kind: LoopKind) -> Option<StabiliserKind> {
    Some(match kind {
        LoopKind::Pid => return None,
        LoopKind::Pp => StabiliserKind::Pp,
        LoopKind::Lqr => StabiliserKind::Lqr,
        LoopKind::PpIntegral => StabiliserKind::PpIntegral,
        LoopKind::LqrIntegral => StabiliserKind::LqrIntegral,
        LoopKind::PpPid => StabiliserKind::PpPid,
        LoopKind::LqrPid => StabiliserKind::LqrPid,
    })
}

fn kind_of_stabiliser(s: &qube_runtime::scenario::StabiliserSpec) -> Result<LoopKind, String> {
    Ok(match s.design().map_err(|e| e.to_string())?.kind() {
        StabiliserKind::Lqr => LoopKind::Lqr,
        StabiliserKind::Pp => LoopKind::Pp,
        StabiliserKind::LqrIntegral => LoopKind::LqrIntegral,
        StabiliserKind::PpIntegral => LoopKind::PpIntegral,
        StabiliserKind::PpPid => LoopKind::PpPid,
        StabiliserKind::LqrPid => LoopKind::LqrPid,
    })
}

/// The estimator as the runtime built it: the logged spec when it is of kind `kind` (else
/// that kind with the design file's defaults), resolved by the scenario into `qube-mpc`'s
/// design ([`EstimatorSpec::design`](qube_runtime::scenario::EstimatorSpec::design));
/// `None` for the true state.
fn estimator_design(
    kind: ObserverKind,
    spec: Option<&qube_runtime::scenario::EstimatorSpec>,
) -> Result<Option<EstimatorDesign>, String> {
    let wanted = match kind {
        ObserverKind::Exact => return Ok(None),
        ObserverKind::Fd => EstimatorKind::Fd,
        ObserverKind::Luenberger => EstimatorKind::Luenberger,
        // The report's filter (8.2.3), whose loop the report's figures show.
        ObserverKind::Kalman => EstimatorKind::Kalman,
    };
    let logged = spec
        .map(|s| s.design())
        .transpose()
        .map_err(|e| e.to_string())?;
    Ok(Some(match logged {
        Some(d) if d.kind() == wanted => d,
        _ => EstimatorDesign::of_kind(wanted, &DesignSpec::default()),
    }))
}

/// What the log's scenario ran, as (controller kind, its stabiliser spec, PID source,
/// estimator kind, estimator spec).
struct Ran {
    kind: LoopKind,
    stabiliser: Option<qube_runtime::scenario::StabiliserSpec>,
    pid: qube_runtime::scenario::PidSource,
    observer: ObserverKind,
    estimator: Option<qube_runtime::scenario::EstimatorSpec>,
}

fn ran(sf: &qube_runtime::scenario::ScenarioFile) -> Result<Ran, String> {
    use qube_runtime::scenario::{EstimatorSpec as E, TrackerSpec};
    use qube_runtime::supervisor::StartMode;
    let c = &sf.scenario.controller;
    if sf.scenario.supervisor.start == StartMode::Track {
        return match &c.tracker {
            Some(TrackerSpec::Pid { pid }) => Ok(Ran {
                kind: LoopKind::Pid,
                stabiliser: None,
                pid: *pid,
                observer: ObserverKind::Exact,
                estimator: None,
            }),
            None => Err(
                "the logged scenario has no closed-loop arm tracker (an open-loop experiment?)"
                    .into(),
            ),
        };
    }
    let s = c
        .stabiliser
        .as_ref()
        .ok_or("the logged scenario has no [controller.stabiliser]")?;
    let est = c.balance_estimator.as_ref().unwrap_or(&c.estimator);
    Ok(Ran {
        kind: kind_of_stabiliser(s)?,
        stabiliser: Some(s.clone()),
        pid: Default::default(),
        observer: match est {
            E::Fd { .. } => ObserverKind::Fd,
            E::Luenberger { .. } => ObserverKind::Luenberger,
            E::Kalman { .. } => ObserverKind::Kalman,
            E::Ekf {} => ObserverKind::Exact,
        },
        estimator: Some(est.clone()),
    })
}

fn label(kind: LoopKind, obs: ObserverKind) -> String {
    let k = kind
        .to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default();
    if kind == LoopKind::Pid {
        return k;
    }
    let o = obs
        .to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default();
    format!("{k} + {o}")
}

/// Rebuild the loop of a log (its scenario metadata), with the CLI's overrides.
fn loop_model(
    sf: Option<&qube_runtime::scenario::ScenarioFile>,
    params: &qube_plant::Params,
    kind: Option<LoopKind>,
    observer: Option<ObserverKind>,
    pid: Option<qube_mpc::pid::PidGains>,
) -> Result<Option<LoopModel>, String> {
    let r = sf.map(ran).transpose()?;
    let kind = match (kind, &r, pid) {
        (Some(k), _, _) => k,
        (None, Some(r), _) => r.kind,
        (None, None, Some(_)) => LoopKind::Pid,
        (None, None, None) => return Ok(None),
    };
    let same = r.as_ref().filter(|r| r.kind == kind);
    let stab = same.and_then(|r| r.stabiliser.as_ref());
    let pid_src = same.map(|r| r.pid).unwrap_or_default();
    let obs = match (kind, observer, &r) {
        (LoopKind::Pid, _, _) => ObserverKind::Exact,
        (_, Some(o), _) => o,
        (_, None, Some(r)) => r.observer,
        (_, None, None) => ObserverKind::Fd,
    };
    let est_spec = r
        .as_ref()
        .filter(|r| r.observer == obs)
        .and_then(|r| r.estimator.as_ref());
    let estimator = estimator_design(obs, est_spec)?;
    let offset_free = matches!(estimator, Some(EstimatorDesign::KalmanOffsetFree { .. }));
    let design = controller_design(kind, stab, &pid_src, pid, estimator)?;
    let l = arm_loop(params, &design).map_err(|e| match e {
        DesignFailure::NoLoopModel(_) if offset_free => {
            format!("{e} yet; run the scenario with `variant = \"report\"` in its kalman estimator")
        }
        e => e.to_string(),
    })?;
    let discrete = l.discrete().map_err(|e| e.to_string())?;
    let continuous = l.continuous().map_err(|e| e.to_string())?;
    let ekf = matches!(
        est_spec,
        Some(qube_runtime::scenario::EstimatorSpec::Ekf {})
    );
    let label = if ekf {
        format!("{} (ekf)", label(kind, obs))
    } else {
        label(kind, obs)
    };
    if !discrete.is_stable() {
        return Err(format!("the {label} loop model is unstable at Ts"));
    }
    Ok(Some(LoopModel {
        label,
        discrete,
        continuous,
    }))
}

/// The logged scenario, rebuilt from the log's metadata (`None` for a CSV or a log without
/// it).
fn logged_scenario(
    e: &qube_ident::log::Experiment,
    path: &std::path::Path,
) -> Result<Option<qube_runtime::scenario::ScenarioFile>, String> {
    match e.scenario_toml() {
        None => Ok(None),
        Some(text) => qube_runtime::scenario::ScenarioFile::from_str(text, path)
            .map(Some)
            .map_err(|e| {
                format!(
                    "{}: cannot rebuild the logged scenario: {e}",
                    path.display()
                )
            }),
    }
}

/// Rerun a scenario on the nonlinear simulator without quantisation and noise; returns the
/// same experiment shape as a log (theta = the true arm angle). The device interface is in
/// encoder counts, so "without quantisation" means 2^24 counts per revolution (0.4 urad) on
/// both sides of it (the simulated encoder and the loop's conversion).
fn simulate_scenario(
    sf: &qube_runtime::scenario::ScenarioFile,
) -> Result<qube_ident::log::Experiment, String> {
    let mut sf = sf.clone();
    let qube_runtime::scenario::DeviceSpec::Sim(cfg) = &mut sf.scenario.plant.device;
    cfg.quantize = false;
    cfg.noise_std = [0.0, 0.0];
    cfg.sign_map.counts_per_rev = 16_777_216.0;
    let stop = std::sync::atomic::AtomicBool::new(false);
    let res = qube_runtime::runner::run_scenario(&sf, &Default::default(), &stop)
        .map_err(|e| e.to_string())?;
    let tr = res.engine.trace();
    Ok(qube_ident::log::Experiment {
        record: Record {
            t: tr.iter().map(|r| r.t).collect(),
            v: tr.iter().map(|r| r.v_applied).collect(),
            theta: tr.iter().map(|r| r.x[0]).collect(),
            alpha: tr.iter().map(|r| r.x[1]).collect(),
        },
        theta_ref: Some(tr.iter().map(|r| r.theta_ref).collect()),
        metadata: Default::default(),
    })
}

fn closed(
    common: &Common,
    pid: Option<Vec<f64>>,
    controller: Option<LoopKind>,
    observer: Option<ObserverKind>,
    floor_counts: f64,
    sim: bool,
) -> Result<(), Failure> {
    let gains = match pid {
        Some(v) if v.len() != 4 => {
            return Err(Failure::new(
                Code::Usage,
                format!("--pid needs four values KP,KI,KD,N, got {}", v.len()),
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
    let mut model: Option<LoopModel> = None;
    let mut pts: Vec<ClosedLoopPoint> = vec![];
    let mut sims: Vec<ClosedLoopPoint> = vec![];
    for path in &common.logs {
        let e = read_experiment(path).map_err(|e| load_failure(&e))?;
        // An explicit model does not need the logged scenario (which may name files that
        // are not where the log is now).
        let explicit = controller.is_some() || gains.is_some();
        let sf = match logged_scenario(&e, path) {
            Ok(sf) => sf,
            Err(_) if explicit && !sim => None,
            Err(e) => return Err(format!("{e} (give --controller, --observer or --pid)").into()),
        };
        let params = match (&common.params, &sf) {
            (Some(_), _) | (None, None) => crate::cli::plant::load_params(common.params.as_ref())?,
            (None, Some(sf)) => sf.design,
        };
        let m = loop_model(sf.as_ref(), &params, controller, observer, gains)?;
        match (&model, m) {
            (None, m) if pts.is_empty() => model = m,
            (Some(a), Some(b)) if a.label != b.label => {
                return Err(format!(
                    "{}: the logs ran different loops ({} and {}); validate them separately",
                    path.display(),
                    a.label,
                    b.label
                )
                .into())
            }
            _ => {}
        }
        let f = model.as_ref().map(|m| {
            let d = m.discrete.clone();
            move |w: f64| LoopModel::at(&d, w)
        });
        let fm: Option<&dyn Fn(f64) -> Complex<f64>> =
            f.as_ref().map(|f| f as &dyn Fn(f64) -> Complex<f64>);
        let p0 = pts.len();
        for (rec, r) in split(common, &e)? {
            let r = r.ok_or_else(|| format!("{}: closed-loop validation needs theta_ref in the log (the /command channel or a theta_ref CSV column)", path.display()))?;
            let s = est(common, rec.t[0]);
            pts.push(
                closed_loop_point(&rec.t, &r, &rec.theta, &s, fm, floor_counts)
                    .map_err(|e| format!("{}: {e}", path.display()))?,
            );
        }
        if sim {
            let sf = sf.as_ref().ok_or_else(|| {
                format!(
                    "{}: --simulate needs the scenario in the log's metadata",
                    path.display()
                )
            })?;
            let se = simulate_scenario(sf)?;
            for (i, (rec, r)) in split(common, &se)?.into_iter().enumerate() {
                let r = r.unwrap_or_default();
                // At the frequency found in the log's segment.
                let s = FreqEstSettings {
                    w: pts.get(p0 + i).map(|q| q.w),
                    ..est(common, rec.t[0])
                };
                sims.push(
                    closed_loop_point(&rec.t, &r, &rec.theta, &s, fm, 0.0)
                        .map_err(|e| format!("{}: simulated: {e}", path.display()))?,
                );
            }
        }
    }
    if common.json {
        // Continuous-design poles [re, im] (the z-plane ones of the run model mapped back by
        // ln z / Ts), so the transient a --settle must cover is visible.
        let poles = model.as_ref().map(|m| {
            let ts = m.discrete.ts.unwrap_or(1.0);
            let mut v: Vec<[f64; 2]> = m
                .discrete
                .poles()
                .unwrap_or_default()
                .iter()
                .map(|z| {
                    let s = z.ln() / ts;
                    [s.re, s.im]
                })
                .collect();
            v.sort_by(|a, b| b[0].total_cmp(&a[0]));
            v
        });
        let v = serde_json::json!({
            "model": model.as_ref().map(|m| m.label.clone()),
            "model_poles_s": poles,
            "measured": pts,
            "simulated": sims,
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?
        );
    } else {
        match &model {
            Some(m) => println!(
                "closed-loop frequency validation: theta_ref -> theta, {} (model: the loop as run at Ts)",
                m.label
            ),
            None => println!("closed-loop frequency validation: theta_ref -> theta (no model: give --controller or --pid)"),
        }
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
            println!("{}", if q.valid { "" } else { " *" });
        }
        println!("  (* = arm amplitude below the quantisation floor of {floor_counts} counts)");
    }
    if let Some(fig) = &common.plot {
        closed_plot(fig, model.as_ref(), &pts, &sims)?;
    }
    Ok(())
}

fn closed_plot(
    fig: &std::path::Path,
    model: Option<&LoopModel>,
    pts: &[ClosedLoopPoint],
    sims: &[ClosedLoopPoint],
) -> Result<(), String> {
    let mut series = vec![];
    let lo = pts.iter().map(|q| q.w).fold(f64::INFINITY, f64::min) / 2.0;
    let hi = pts.iter().map(|q| q.w).fold(0.0, f64::max) * 2.0;
    let ws = log_grid(lo.max(1e-3), hi.max(lo * 4.0), 400);
    let mut mdeg = vec![];
    if let Some(m) = model {
        for (ss, name, color, mark) in [
            (&m.discrete, "model (as run, Ts)", 0, Mark::Line),
            (&m.continuous, "model (continuous design)", 2, Mark::Dashed),
        ] {
            let g: Vec<Complex<f64>> = ws.iter().map(|&w| LoopModel::at(ss, w)).collect();
            let deg = unwrap_deg(&g.iter().map(|c| c.arg().to_degrees()).collect::<Vec<_>>());
            if mdeg.is_empty() {
                mdeg = deg.clone();
            }
            series.push(BodeSeries {
                label: format!("{}: {name}", m.label),
                w: ws.clone(),
                db: g.iter().map(|c| 20.0 * c.norm().log10()).collect(),
                deg,
                mark,
                color,
            });
        }
    }
    let phase = |q: &ClosedLoopPoint| {
        if mdeg.is_empty() {
            q.measured.phase_deg()
        } else {
            let i = ws.partition_point(|&x| x < q.w).min(ws.len() - 1);
            near(q.measured.phase_deg(), mdeg[i])
        }
    };
    for (v, name, mark, color) in [
        (pts, "measured", Mark::Circle, 0),
        (sims, "simulated (nonlinear)", Mark::Cross, 1),
    ] {
        if v.is_empty() {
            continue;
        }
        series.push(BodeSeries {
            label: name.into(),
            w: v.iter().map(|q| q.w).collect(),
            db: v.iter().map(|q| q.measured.gain_db()).collect(),
            deg: v.iter().map(phase).collect(),
            mark,
            color,
        });
    }
    bode_figure(
        fig,
        &format!(
            "Closed-loop frequency validation (theta_ref -> theta){}",
            model.map(|m| format!(", {}", m.label)).unwrap_or_default()
        ),
        &series,
    )
}
