//! `qube identify {friction|stiffness|stiffness-both|motor|pendulum|arm|sem|plan|noise|all} LOG
//! [...]`: identify
//! parameters from a logged experiment (report 2.3 and 8.2.3/11). Thin: read the log into a
//! `Record`, call `qube_ident` (the noise estimate: `qube_mpc::kalman`), print.

use crate::cli::exit::{load_failure, Code, Failure};
use clap::{Args, Subcommand, ValueEnum};
use qube_ident::byhand::{self, RES};
use qube_ident::log::read_experiment;
use qube_ident::noise::measured_states;
use qube_ident::sem::{sem, InitialState, SemSettings};
use qube_ident::Record;
use qube_plant::{IdParam, Method, Model, Params, State};
use std::path::PathBuf;

/// The parameter files and output form of every identification (one log or `all`).
#[derive(Debug, Args)]
pub struct Files {
    /// The current parameters: the known constants and the warm start (and what `all`
    /// compares with); default: the built-in set.
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Write the parameters with the identified values to this TOML file.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print the result as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Options every identification takes.
#[derive(Debug, Args)]
pub struct Common {
    /// The experiment's log: `.mcap` from `qube run`, or `.csv` with columns t,V,theta,alpha.
    #[arg(value_name = "LOG")]
    pub log: PathBuf,
    #[command(flatten)]
    pub files: Files,
    /// Only use samples from this time on (s).
    #[arg(long, value_name = "S")]
    pub from: Option<f64>,
    /// Only use samples up to this time (s).
    #[arg(long, value_name = "S")]
    pub to: Option<f64>,
}

#[derive(Debug, Args)]
pub struct IdentifyArgs {
    #[command(subcommand)]
    pub kind: Kind,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Integrator {
    Rk2,
    Rk4,
}

/// `qube identify all`.
#[derive(Debug, Args)]
pub struct AllArgs {
    /// The experiments' logs (`qube run scenarios/ident_*.toml`), any subset, any order.
    #[arg(value_name = "LOG", required = true)]
    pub logs: Vec<PathBuf>,
    #[command(flatten)]
    pub files: Files,
    /// Draw the model against the SEM log's measurement (PNG).
    #[arg(long, value_name = "FIG.png")]
    pub plot: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum PlanKindArg {
    /// The report's sine at the (unit's) pendulum resonance, then a sawtooth.
    SineSawtooth,
    /// A chirp over the unit's band.
    Chirp,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum NoiseModel {
    /// Nonlinear one-step prediction (section 11).
    Nonlinear,
    /// ZOH of the linearisation hanging down (section 8.2.3).
    Linear,
}

#[derive(Debug, Subcommand)]
pub enum Kind {
    /// Static friction from a slow voltage ramp (2.3.1): tau_s = Km/Rm V_breakaway.
    Friction {
        #[command(flatten)]
        common: Common,
        /// Motion threshold [encoder counts].
        #[arg(long, default_value_t = 2.0)]
        threshold_counts: f64,
        /// Span of the creep fitted for the extrapolated breakaway (counts).
        #[arg(long, default_value_t = 30.0)]
        creep_counts: f64,
    },
    /// Cable stiffness from a voltage step's equilibrium (2.3.2): Ks theta_eq + tau_s = Km/Rm V.
    Stiffness {
        #[command(flatten)]
        common: Common,
        /// Static friction to subtract [N m] (default: tau_s of the params).
        #[arg(long)]
        tau_s: Option<f64>,
        /// Equilibrium window at the end of the record (s).
        #[arg(long, default_value_t = 2.0)]
        window: f64,
    },
    /// Cable stiffness (and tau_s) from two rests at the same voltage, reached rising and
    /// falling (`scenarios/ident_stiffness_both_sides.toml`): independent of static friction.
    StiffnessBoth {
        #[command(flatten)]
        common: Common,
        /// Length of each hold's averaging window (s).
        #[arg(long, default_value_t = 3.0)]
        window: f64,
    },
    /// First-order motor step, arm removed (2.3.3): K, tau -> Br and Jm + Jh.
    Motor {
        #[command(flatten)]
        common: Common,
        /// Friction torque while spinning [N m] (0 = ignore).
        #[arg(long, default_value_t = 0.0)]
        tau_s: f64,
        /// Half-width of the speed's local slope (samples).
        #[arg(long, default_value_t = 3)]
        half_window: usize,
    },
    /// Pendulum free response, arm held (2.3.4): wd, xi -> mp lp^2 + Jp and Bp.
    Pendulum {
        #[command(flatten)]
        common: Common,
        /// Smallest half-cycle amplitude used (counts).
        #[arg(long, default_value_t = 8.0)]
        min_counts: f64,
    },
    /// Second-order arm step, pendulum held (2.3.5): overshoot, peak time -> Jtot, Br, Ks.
    Arm {
        #[command(flatten)]
        common: Common,
        /// Known cable stiffness [N m/rad] (default: from the steady state).
        #[arg(long)]
        ks: Option<f64>,
        /// Steady-state window at the end of the record (s).
        #[arg(long, default_value_t = 2.0)]
        window: f64,
    },
    /// Simulation-error method (2.3.6): bounded Gauss-Newton fit of the simulated response.
    Sem {
        #[command(flatten)]
        common: Common,
        /// Parameters to fit, comma-separated (Jp, Jtot, Br, Bp, Ks, Km). Default: Jp, Jtot,
        /// Br, Bp and Ks (a unit's cable stiffness is as unknown as the rest; the report
        /// fitted the first four from by-hand warm starts).
        #[arg(long, value_delimiter = ',', default_value = "Jp,Jtot,Br,Bp,Ks")]
        fit: Vec<String>,
        /// Lower bound as a factor of the warm start.
        #[arg(long, default_value_t = 0.5)]
        lower: f64,
        /// Upper bound as a factor of the warm start.
        #[arg(long, default_value_t = 2.0)]
        upper: f64,
        /// Weight of the alpha error.
        #[arg(long, default_value_t = 1.0)]
        w_alpha: f64,
        /// Weight of the theta error (default 1: both angles; the report: 0, against the
        /// arm's offset by static friction on the rig).
        #[arg(long, default_value_t = 1.0)]
        w_theta: f64,
        #[arg(long, value_enum, default_value = "rk2")]
        integrator: Integrator,
        #[arg(long, default_value_t = 50, value_parser = super::flags::iterations)]
        max_iter: usize,
        /// Do not fit the initial state (start at rest at the first measured angles).
        #[arg(long)]
        fixed_x0: bool,
    },
    /// Plan the next experiment on this unit: the SEM (default settings) on a first log,
    /// the unit's resonances from it, and a scenario whose sine sits on the unit's pendulum
    /// resonance (or whose chirp sweeps the unit's band), amplitudes within the limits the
    /// shipped experiments reach on the report's plant.
    Plan {
        #[command(flatten)]
        common: Common,
        /// The experiment to write.
        #[arg(long, value_enum, default_value = "sine-sawtooth")]
        kind: PlanKindArg,
        /// Where to write the scenario (default: print it).
        #[arg(long, value_name = "FILE")]
        scenario: Option<PathBuf>,
    },
    /// Every method on the given logs (each recognised by the scenario name stored in it):
    /// the estimates side by side and against the current parameter file, implausible ones
    /// flagged and left out, the combined parameter file (`--out`) and the SEM log's model
    /// against its measurement (`--plot`).
    All(AllArgs),
    /// Generative process-noise covariance Q (8.2.3, 11).
    Noise {
        #[command(flatten)]
        common: Common,
        #[arg(long, value_enum, default_value = "nonlinear")]
        model: NoiseModel,
        /// Cut-off of the filtered derivative for the velocities (Hz).
        #[arg(long, default_value_t = 25.0)]
        cutoff_hz: f64,
        /// Samples skipped at the start while the filter settles.
        #[arg(long, default_value_t = 50)]
        skip: usize,
    },
}

fn load(c: &Common) -> Result<(Record, Params), Failure> {
    let p = crate::cli::plant::load_params(c.files.params.as_ref())?;
    let exp = read_experiment(&c.log).map_err(|e| load_failure(&e))?;
    let mut rec = exp.record;
    if c.from.is_some() || c.to.is_some() {
        let (from, to) = (
            c.from.unwrap_or(f64::NEG_INFINITY),
            c.to.unwrap_or(f64::INFINITY),
        );
        let short = qube_plant::limits::short;
        if from.is_nan() || to.is_nan() || from >= to {
            let m = format!(
                "--from {} --to {}: the window must be a time interval, from before to",
                short(from),
                short(to)
            );
            return Err(Failure::new(Code::Usage, m));
        }
        rec = rec.window(from, to);
    }
    Ok((rec, p))
}

/// A by-hand estimate that is not positive is an error (the log is not this experiment, or
/// the experiment did not work); one more than 3x away from the current value is a warning.
fn plausible(log: &std::path::Path, est: &[(&str, f64, f64)]) -> Result<(), String> {
    for &(k, v, cur) in est {
        if !(v > 0.0 && v.is_finite()) {
            return Err(format!(
                "{}: {k} came out {v:.4e}, not positive: this log is not that experiment, or the experiment did not work",
                log.display()
            ));
        }
        if cur > 0.0 && !(v / cur > 1.0 / 3.0 && v / cur < 3.0) {
            eprintln!(
                "warning: {}: {k} = {v:.4e} is {:.3}x the current {cur:.4e}: implausible, check that the log is that experiment",
                log.display(),
                v / cur
            );
        }
    }
    Ok(())
}

fn save(c: &Common, p: &Params) -> Result<(), Failure> {
    if let Some(out) = &c.files.out {
        let file = std::path::Path::new("identified parameters");
        p.validate(file).map_err(|e| e.to_string())?;
        p.save(out).map_err(|e| load_failure(&e))?;
        if !c.files.json {
            println!("wrote {}", out.display());
        }
    }
    Ok(())
}

fn emit<T: serde::Serialize>(json: bool, value: &T, text: String) -> Result<(), Failure> {
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(value).map_err(|e| e.to_string())?
        );
    } else {
        print!("{text}");
    }
    Ok(())
}

/// A by-hand or SEM result printed (text or JSON), then the parameters with it saved
/// (`--out`).
fn finish<T: serde::Serialize>(
    c: &Common,
    result: &T,
    text: String,
    p: &Params,
) -> Result<(), Failure> {
    emit(c.files.json, result, text)?;
    save(c, p)
}

impl Kind {
    /// The one log of a single-log command.
    fn log(&self) -> Option<&std::path::Path> {
        match self {
            Kind::Friction { common, .. }
            | Kind::Stiffness { common, .. }
            | Kind::StiffnessBoth { common, .. }
            | Kind::Motor { common, .. }
            | Kind::Pendulum { common, .. }
            | Kind::Arm { common, .. }
            | Kind::Sem { common, .. }
            | Kind::Plan { common, .. }
            | Kind::Noise { common, .. } => Some(&common.log),
            Kind::All(_) => None,
        }
    }
}

/// `qube identify ...`: errors name the log.
pub fn run(args: IdentifyArgs) -> Result<(), Failure> {
    let log = args.kind.log().map(|l| l.display().to_string());
    run_kind(args).map_err(|mut f| {
        // An I/O failure names its own file (the log that cannot be read, the output that
        // cannot be written); a usage error names its flag.
        let names_itself = matches!(f.code, Code::Io | Code::Usage);
        match log {
            Some(l) if !names_itself && !f.message.starts_with(&l) => {
                f.message = format!("{l}: {}", f.message)
            }
            _ => {}
        }
        f
    })
}

fn run_kind(args: IdentifyArgs) -> Result<(), Failure> {
    let e = |x: qube_ident::IdentError| x.to_string();
    match args.kind {
        Kind::Friction {
            common,
            threshold_counts,
            creep_counts,
        } => {
            let (rec, mut p) = load(&common)?;
            let r = byhand::static_friction(&rec, &p, threshold_counts * RES, creep_counts * RES)
                .map_err(e)?;
            plausible(&common.log, &[("tau_s", r.tau_s, p.tau_s)])?;
            p.tau_s = r.tau_s;
            let text = format!(
                "static friction (2.3.1)\n  first motion at t = {:.3} s, |V| = {:.4} V -> tau_s = {:.4e} N m\n  extrapolated breakaway: {}\n",
                r.t_motion,
                r.v_first_motion,
                r.tau_s,
                match (r.v_extrapolated, r.tau_s_extrapolated) {
                    (Some(v), Some(t)) => format!("{v:.4} V -> tau_s = {t:.4e} N m"),
                    _ => "not available (creep not linear)".into(),
                }
            );
            finish(&common, &r, text, &p)
        }
        Kind::Stiffness {
            common,
            tau_s,
            window,
        } => {
            let (rec, mut p) = load(&common)?;
            let r =
                byhand::cable_stiffness(&rec, &p, tau_s.unwrap_or(p.tau_s), window).map_err(e)?;
            plausible(&common.log, &[("Ks", r.ks, p.Ks)])?;
            p.Ks = r.ks;
            let text = format!(
                "cable stiffness (2.3.2)\n  theta_eq = {:.4} rad at V = {:.4} V, settled from {} -> Ks = {:.4e} N m/rad ({})\n  from the settling side: {:.4e}; from both sides ({} turning points): {}\n  band allowed by static friction: [{:.4e}, {:.4e}]\n",
                r.theta_eq,
                r.v,
                if r.settled_from > 0 { "below" } else { "above" },
                r.ks,
                if r.ks_both_sides.is_some() { "centre of the oscillation" } else { "settling side" },
                r.ks_settled_side,
                r.turning_points,
                match (r.ks_both_sides, r.tau_s_both_sides) {
                    (Some(k), Some(t)) => format!("{k:.4e} (tau_s {t:.3e} N m)"),
                    _ => "fewer than three half-cycles".into(),
                },
                r.ks_band.0,
                r.ks_band.1
            );
            finish(&common, &r, text, &p)
        }
        Kind::StiffnessBoth { common, window } => {
            let (rec, mut p) = load(&common)?;
            let r = byhand::cable_stiffness_both_sides(&rec, &p, window).map_err(e)?;
            let text = format!(
                "cable stiffness from both sides (2.3.2)\n  rests at V = {:.4} V: theta {:.4} rad from below, {:.4} rad from above\n  Ks = {:.4e} N m/rad, tau_s = {:.4e} N m\n",
                r.v, r.theta_below, r.theta_above, r.ks, r.tau_s
            );
            plausible(
                &common.log,
                &[("Ks", r.ks, p.Ks), ("tau_s", r.tau_s, p.tau_s)],
            )?;
            p.Ks = r.ks;
            p.tau_s = r.tau_s;
            finish(&common, &r, text, &p)
        }
        Kind::Motor {
            common,
            tau_s,
            half_window,
        } => {
            let (rec, mut p) = load(&common)?;
            let r = byhand::motor_step(&rec, &p, tau_s, half_window).map_err(e)?;
            plausible(&common.log, &[("Jm + Jh", r.jmh, p.Jm + p.Jh)])?;
            p.Br = r.br.max(0.0);
            p.Jm = (r.jmh - p.Jh).max(0.0);
            let text = format!(
                "motor step (2.3.3)\n  step {:+.3} V at t = {:.3} s, steady speed {:.3} rad/s\n  K = {:.4} rad/s/V, tau (63.2 %) = {:.4} s, tau (lag) = {:.4} s\n  Br = {:.4e} N m s/rad, Jm + Jh = {:.4e} kg m^2 (from the lag; {:.4e} from the 63.2 % crossing)\n",
                r.dv, r.t_step, r.omega_ss, r.k, r.tau, r.tau_lag, r.br, r.jmh, r.jmh_63
            );
            finish(&common, &r, text, &p)
        }
        Kind::Pendulum { common, min_counts } => {
            let (rec, mut p) = load(&common)?;
            let r = byhand::pendulum_free_response(&rec, &p, min_counts * RES).map_err(e)?;
            plausible(&common.log, &[("Jp", r.jp, p.Jp), ("Bp", r.bp, p.Bp)])?;
            p.Jp = r.jp.max(0.0);
            p.Bp = r.bp.max(0.0);
            let text = format!(
                "pendulum free response (2.3.4)\n  {} crossings, {} extrema\n  wd = {:.4} rad/s, xi = {:.5}, wn = {:.4} rad/s\n  mp lp^2 + Jp = {:.4e} kg m^2 (Jp = {:.4e}), Bp = {:.4e} N m s/rad\n",
                r.crossings, r.extrema, r.omega_d, r.xi, r.omega_n, r.jp_pivot, r.jp, r.bp
            );
            finish(&common, &r, text, &p)
        }
        Kind::Arm { common, ks, window } => {
            let (rec, mut p) = load(&common)?;
            let r = byhand::arm_step(&rec, &p, ks, window).map_err(e)?;
            plausible(
                &common.log,
                &[
                    ("Ks", r.ks, p.Ks),
                    ("Jtot", r.jtot, p.jtot()),
                    ("Br", r.br, p.Br),
                ],
            )?;
            p.Jtot = Some(r.jtot);
            p.Br = r.br.max(0.0);
            p.Ks = r.ks;
            let text = format!(
                "arm step (2.3.5)\n  step {:+.3} V at t = {:.3} s: theta_ss = {:.4} rad, overshoot {:.2} %, peak time {:.4} s\n  mu = {:.4} rad/V, xi = {:.4}, wn = {:.4} rad/s\n  Ks = {:.4e} N m/rad, Jtot = {:.4e} kg m^2, Br = {:.4e} N m s/rad\n",
                r.dv,
                r.t_step,
                r.theta_ss,
                100.0 * r.overshoot,
                r.t_peak,
                r.mu,
                r.xi,
                r.omega_n,
                r.ks,
                r.jtot,
                r.br
            );
            finish(&common, &r, text, &p)
        }
        Kind::Sem {
            common,
            fit,
            lower,
            upper,
            w_alpha,
            w_theta,
            integrator,
            max_iter,
            fixed_x0,
        } => {
            let (rec, p) = load(&common)?;
            let params = fit
                .iter()
                .map(|s| s.trim().parse::<IdParam>())
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| e.to_string())?;
            let s = SemSettings {
                params,
                bound_factors: (lower, upper),
                w_alpha,
                w_theta,
                method: match integrator {
                    Integrator::Rk2 => Method::Rk2,
                    Integrator::Rk4 => Method::Rk4,
                },
                initial: InitialState::AtRestFromData,
                fit_x0: !fixed_x0,
                max_iter,
                ..Default::default()
            };
            let r = sem(&rec, &p, &s).map_err(e)?;
            let mut text = format!(
                "simulation-error method (2.3.6): {:?} after {} iterations, cost {:.4e} -> {:.4e}\n  NRMSE alpha {:.4} -> {:.4} (fit {:.1} %), theta {:.4} -> {:.4}\n",
                r.status,
                r.iterations,
                r.cost_initial,
                r.cost,
                r.nrmse_alpha_initial,
                r.nrmse_alpha,
                100.0 * (1.0 - r.nrmse_alpha),
                r.nrmse_theta_initial,
                r.nrmse_theta
            );
            for f in &r.fitted {
                text += &format!(
                    "  {:<5} {:.5e}  (warm {:.5e}, 95 % CI [{:.5e}, {:.5e}] = +-{:.2} %{})\n",
                    f.param.key(),
                    f.value,
                    f.warm,
                    f.ci95.0,
                    f.ci95.1,
                    100.0 * 1.96 * f.std / f.value.abs(),
                    if f.at_bound { ", AT BOUND" } else { "" }
                );
            }
            for w in &r.warnings {
                eprintln!("warning: {w}");
            }
            emit(common.files.json, &r, text)?;
            save(&common, &r.params)
        }
        Kind::Plan {
            common,
            kind,
            scenario,
        } => {
            let (rec, p) = load(&common)?;
            let r = sem(&rec, &p, &SemSettings::default()).map_err(e)?;
            for w in &r.warnings {
                eprintln!("warning: {w}");
            }
            let plan = qube_ident::plan::plan(&r.params, &qube_ident::plan::PlanLimits::shipped())
                .map_err(|e| e.to_string())?;
            let kind = match kind {
                PlanKindArg::SineSawtooth => qube_ident::plan::PlanKind::SineSawtooth,
                PlanKindArg::Chirp => qube_ident::plan::PlanKind::Chirp,
            };
            let toml =
                qube_ident::plan::scenario_toml(&plan, kind, &format!("{}", common.log.display()));
            let mut text = format!(
                "unit from the first log (SEM, {:?}): pendulum {:.4} Hz (xi {:.4}){}\n  next: sine {:.4} V at {:.5} Hz (alpha +-{:.3} rad, theta +-{:.3} rad), chirp {:.3}-{:.3} Hz at {:.3} V\n",
                r.status,
                plan.sine_hz,
                plan.resonances.pendulum.xi,
                plan.resonances
                    .arm
                    .map(|m| format!(", arm {:.4} Hz (xi {:.3})", m.omega_d / (2.0 * std::f64::consts::PI), m.xi))
                    .unwrap_or_default(),
                plan.sine_amplitude,
                plan.sine_hz,
                plan.alpha_amplitude,
                plan.theta_amplitude,
                plan.chirp_f0_hz,
                plan.chirp_f1_hz,
                plan.chirp_amplitude
            );
            match &scenario {
                Some(f) => {
                    std::fs::write(f, &toml).map_err(|e| format!("{}: {e}", f.display()))?;
                    text += &format!("wrote {}\n", f.display());
                }
                None if !common.files.json => text += &toml,
                None => {}
            }
            emit(
                common.files.json,
                &serde_json::json!({ "plan": plan, "sem": r, "scenario": toml }),
                text,
            )?;
            save(&common, &r.params)
        }
        Kind::All(a) => crate::cli::identify_all::run(a),
        Kind::Noise {
            common,
            model,
            cutoff_hz,
            skip,
        } => {
            let (rec, p) = load(&common)?;
            rec.validate(skip + 10).map_err(e)?;
            if cutoff_hz.is_nan() || cutoff_hz <= 0.0 {
                return Err(Failure::new(
                    Code::Usage,
                    format!(
                        "--cutoff-hz must be > 0, got {}",
                        qube_plant::limits::short(cutoff_hz)
                    ),
                ));
            }
            let ts = rec.ts();
            let wc = 2.0 * std::f64::consts::PI * cutoff_hz;
            let x: Vec<State> = measured_states(&rec, wc).map_err(e)?.split_off(skip);
            let u = &rec.v[skip..];
            let q = match model {
                NoiseModel::Nonlinear => {
                    qube_mpc::kalman::generative_q_nonlinear(&Model::new(&p), ts, 1, &x, u)
                }
                NoiseModel::Linear => {
                    let (_, a, b) = Model::new(&p).jacobians(&State::zeros(), 0.0);
                    let (f, g) =
                        qube_plant::integrate::zoh_siso(&a, &b, ts).map_err(|e| e.to_string())?;
                    qube_mpc::kalman::generative_q_linear(&f, &g, &State::zeros(), &x, u)
                }
            }
            .map_err(|e| e.to_string())?;
            let rows: Vec<[f64; 4]> = (0..4)
                .map(|i| [q[(i, 0)], q[(i, 1)], q[(i, 2)], q[(i, 3)]])
                .collect();
            let mut text = format!(
                "generative process-noise covariance ({} model, {} transitions, velocities by filtered derivative at {cutoff_hz} Hz)\n",
                match model {
                    NoiseModel::Nonlinear => "nonlinear",
                    NoiseModel::Linear => "linear",
                },
                x.len().saturating_sub(1)
            );
            for r in &rows {
                text += &format!(
                    "  [{:+.3e} {:+.3e} {:+.3e} {:+.3e}]\n",
                    r[0], r[1], r[2], r[3]
                );
            }
            if let Some(out) = &common.files.out {
                let doc = toml::to_string(&serde_json::json!({ "q": rows }))
                    .map_err(|e| e.to_string())?;
                qube_plant::files::write_file(out, doc).map_err(|e| e.to_string())?;
            }
            emit(common.files.json, &serde_json::json!({ "q": rows }), text)
        }
    }
}
