//! `qube fhocp`: solve the report's finite-horizon swing-up (section 12) or a variant by
//! multiple-shooting SQP; progress (iteration, cost, infeasibility, step, KKT) on stderr, a
//! summary on stdout (`--json`: the trajectory file's summary object), the trajectory with
//! `--out` (schema: `qube_ocp::fhocp::trajectory`).
//!
//! From a state other than the problem's rest (`--x0`, or a problem file whose `x0` is not
//! where the `--init` trajectory starts) the solve is a re-plan (`qube_ocp::fhocp::replan`):
//! warm-started from the nearest node of the `--init` trajectory (or, without one, of the
//! plan from the problem's own `x0`, solved first), with the target on the upright the
//! guess goes to.

/// `--sweep` and `--check`: families of sequences and their robustness.
#[path = "fhocp_offline.rs"]
mod offline;

use crate::cli::exit::{load_failure, Code, Failure};
use crate::figures::trajectory::{plot_trajectories, Member};
use clap::{Args, ValueEnum};
use qube_ocp::fhocp::{
    self, Format, Init, PlanLibrary, Problem, ReplanSettings, ReplanStatus, Replanner, Request,
    Start, Trajectory,
};
use qube_ocp::nlp::{HessianKind, IterLog, SqpSettings, SqpStatus};
use qube_ocp::qp::{ClarabelSolver, RiccatiIpm};
use qube_plant::Params;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum QpBackend {
    /// Native Riccati IPM, Clarabel for any subproblem it does not solve (the default).
    Auto,
    Clarabel,
    Riccati,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    Json,
    Csv,
    Npz,
    Mat,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Json => Format::Json,
            FormatArg::Csv => Format::Csv,
            FormatArg::Npz => Format::Npz,
            FormatArg::Mat => Format::Mat,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum HessianArg {
    Exact,
    GaussNewton,
}

#[derive(Debug, Args)]
pub struct FhocpArgs {
    /// Problem file (TOML; every key optional, defaults = the report's problem).
    #[arg(long)]
    pub problem: Option<PathBuf>,
    /// Parameter file (TOML, as `qube params` prints it).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Initial guess: `zero`, `ramp` (alpha ramp, the default), or a trajectory file to warm
    /// start from. The cold starts go through the solver's horizon continuation (both reach
    /// the same optimum, cost 2680.11, on the report's problem).
    #[arg(long)]
    pub init: Option<String>,
    /// Initial state `theta,alpha,theta_dot,alpha_dot` in deg and deg/s (alpha = 0 hanging,
    /// 180 upright, unwrapped) instead of the problem's `x0`: a re-plan, warm-started from
    /// the nearest node of the `--init` trajectory or (without one) of the plan from the
    /// problem's own `x0`, to the upright that guess goes to. Example: `--x0 30,-150,0,200`.
    #[arg(long, allow_hyphen_values = true)]
    pub x0: Option<String>,
    /// Minimum-time variant: the horizon search with x_N = target (see `[min_time]`).
    #[arg(long)]
    pub min_time: bool,
    /// Solve from N initial guesses in parallel and keep the best.
    #[arg(long, value_parser = super::flags::multistart)]
    pub multistart: Option<usize>,
    /// Write the trajectory here (format by `--format` or the extension: .json, .csv,
    /// .npz, .mat; see `qube_ocp::fhocp::export`). With `--sweep`: the output directory
    /// (default `out/sweep`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Format of `--out` (and of a sweep's point files); default: the extension of `--out`,
    /// else JSON.
    #[arg(long, value_enum)]
    pub format: Option<FormatArg>,
    /// Draw the report's section-12 figure of the solution (or of a sweep's family) here
    /// (.png or .svg).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// A family over a grid: `KEY=LO:HI:N` (repeatable; plant parameters such as mp, Km, and
    /// the problem keys horizon, voltage_max, theta_max_deg, weights.*, terminal_weights.*).
    /// Solved in parallel, each point warm-started from a solved neighbour; one file per point,
    /// a table (printed, and sweep.csv / sweep.json) and the family's figure in `--out`.
    #[arg(long, value_name = "KEY=LO:HI:N")]
    pub sweep: Vec<String>,
    /// Check a saved sequence instead of solving: replay it open loop and tracked by the
    /// LTV-MPC over the plant spread of `--campaign`, and report how often each reaches the
    /// catch window.
    #[arg(long, value_name = "TRAJ", requires = "campaign")]
    pub check: Option<PathBuf>,
    /// Campaign file of `--check` (its base scenario's stack with the swing-up slot replaced).
    #[arg(long, requires = "check")]
    pub campaign: Option<PathBuf>,
    /// Runs of `--check` per mode (default: the campaign's `runs`).
    #[arg(long, requires = "check")]
    pub runs: Option<u64>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// SQP iteration limit.
    #[arg(long, default_value_t = 1000, value_parser = super::flags::iterations)]
    pub max_iter: usize,
    /// KKT tolerance.
    #[arg(long, default_value_t = 1e-6, value_parser = super::flags::tolerance)]
    pub tol: f64,
    /// Hessian of the QP subproblems.
    #[arg(long, value_enum, default_value = "exact")]
    pub hessian: HessianArg,
    /// QP backend.
    #[arg(long, value_enum, default_value = "auto")]
    pub qp: QpBackend,
    /// Solve the cold starts on the full horizon directly, without the horizon continuation
    /// (see `qube_ocp::fhocp::continuation_intervals`; for comparison).
    #[arg(long)]
    pub no_continuation: bool,
    /// No progress lines on stderr.
    #[arg(long)]
    pub quiet: bool,
}

/// The re-plan of `problem` (its `x0`) from the `--init` trajectory or, without one, from
/// the plan from `file_problem`'s own `x0`.
fn replan_from(
    file_problem: &Problem,
    problem: &Problem,
    params: &Params,
    init: &Init,
    settings: SqpSettings,
    quiet: bool,
) -> Result<Trajectory, String> {
    let rs = ReplanSettings {
        sqp: SqpSettings {
            monotone_bounds: true,
            retry_infeasible_qp: true,
            ..settings
        },
        ..ReplanSettings::default()
    };
    let mut rp = match init {
        Init::Trajectory(tr) => {
            let mirror = Replanner::mirror_symmetric(file_problem);
            let mut lib = PlanLibrary::new(file_problem.dt(), rs.metric, mirror);
            lib.push(tr).map_err(|e| format!("--init: {e}"))?;
            Replanner::with_library(file_problem, params, rs, lib)
        }
        _ => {
            if !quiet {
                eprintln!("re-plan: solving the plan from the problem's x0 first");
            }
            Replanner::new(file_problem, params, rs)
        }
    }
    .map_err(|e| e.to_string())?;
    let mut out = rp.new_plan();
    let x0 = nalgebra::Vector4::from(problem.x0);
    let deg = problem
        .x0
        .map(|v| format!("{:.1}", v.to_degrees()))
        .join(",");
    let o = rp.replan_logged(&Request::new(x0, Start::Library), &mut out, progress(quiet));
    if !quiet {
        eprintln!(
            "re-plan: {:?} from {:?}, {} start(s), {} homotopy steps, {} iterations, {:.1} ms",
            o.status,
            o.start,
            o.attempts,
            o.homotopy_steps,
            o.iterations,
            o.solve_time.as_secs_f64() * 1e3
        );
    }
    match o.status {
        ReplanStatus::Solved => Ok(out),
        ReplanStatus::OutsideArmBound | ReplanStatus::ArmBoundUnavoidable => Err(format!(
            "re-plan from x0 = {deg} (deg, deg/s): {:?}: |theta| <= {} deg cannot hold",
            o.status, problem.theta_max_deg
        )),
        s => Err(format!("re-plan from x0 = {deg} (deg, deg/s): {s:?}")),
    }
}

fn progress(quiet: bool) -> impl FnMut(&IterLog) {
    move |l: &IterLog| {
        if !quiet {
            eprintln!(
                "iter {:4}  cost {:14.6}  infeas {:9.2e}  step {:8.2e}  kkt {:9.2e}  reg {:8.1e}{}",
                l.iter,
                l.cost,
                l.infeasibility,
                l.step,
                l.kkt.max(),
                l.regularization,
                if l.full_qp { "  qp" } else { "" }
            );
        }
    }
}

/// `--x0` in deg and deg/s to the model's rad and rad/s.
fn parse_x0(text: &str) -> Result<[f64; 4], String> {
    let bad = || {
        format!(
            "--x0 `{text}`: expected four numbers theta,alpha,theta_dot,alpha_dot in deg and deg/s"
        )
    };
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    if v.len() != 4 || v.iter().any(|x| !x.is_finite()) {
        return Err(bad());
    }
    Ok([v[0], v[1], v[2], v[3]].map(f64::to_radians))
}

/// Exits [`Code::NotConverged`] when the solve ends without a solution (the trajectory is
/// still written with `--out`, its `status` saying so, and the summary printed).
pub fn run(args: FhocpArgs) -> Result<(), Failure> {
    if let (Some(traj), Some(campaign)) = (&args.check, &args.campaign) {
        return offline::check(traj, campaign, args.runs, args.json, args.quiet);
    }
    let mut problem = match &args.problem {
        Some(p) => Problem::load(p).map_err(|e| load_failure(&e))?,
        None => Problem::default(),
    };
    // The problem as given (its x0 seeds a re-plan) and the re-plan's initial state.
    let file_problem = problem.clone();
    if let Some(text) = &args.x0 {
        problem.x0 = parse_x0(text).map_err(|e| Failure::new(Code::Usage, e))?;
        if problem.x0[0].abs() > problem.theta_max_deg.to_radians() {
            return Err(Failure::new(
                Code::Usage,
                format!(
                    "--x0: theta {:.1} deg is beyond theta_max_deg = {} deg",
                    problem.x0[0].to_degrees(),
                    problem.theta_max_deg
                ),
            ));
        }
    }
    let params = match &args.params {
        Some(p) => Params::load(p).map_err(|e| load_failure(&e))?,
        None => Params::default(),
    };
    let settings = SqpSettings {
        max_iter: args.max_iter,
        kkt_tol: args.tol,
        hessian: match args.hessian {
            HessianArg::Exact => HessianKind::Exact,
            HessianArg::GaussNewton => HessianKind::GaussNewton,
        },
        ..SqpSettings::default()
    };
    settings
        .validate()
        .map_err(|e| Failure::new(Code::Usage, e.to_string()))?;
    if !args.sweep.is_empty() {
        return offline::sweep(&args, &problem, &params, settings);
    }
    let init_arg = args.init.clone().unwrap_or_else(|| "ramp".into());
    let init = match init_arg.as_str() {
        "zero" => Init::Zero,
        "ramp" => Init::Ramp,
        path => Init::Trajectory(Box::new(
            Trajectory::load(path).map_err(|e| load_failure(&e))?,
        )),
    };
    let init_label = match &init {
        Init::Trajectory(_) => format!("file:{init_arg}"),
        other => other.label(),
    };
    let multistart = args.multistart;
    let quiet = args.quiet;
    let replan = !args.min_time
        && multistart.is_none()
        && match &init {
            Init::Trajectory(tr) => tr.x.first() != Some(&problem.x0),
            _ => args.x0.is_some(),
        };
    let tr = if replan {
        if matches!(init_arg.as_str(), "zero" | "ramp") && args.init.is_some() {
            return Err(
                "--x0 re-plans from a trajectory: give --init a trajectory file or leave it out"
                    .into(),
            );
        }
        // A re-plan that finds no solution is a solve that did not converge.
        replan_from(&file_problem, &problem, &params, &init, settings, quiet)
            .map_err(|e| Failure::new(Code::NotConverged, e))?
    } else if args.min_time {
        fhocp::min_time(&problem, &params, settings, |t, tr| {
            if !quiet {
                eprintln!(
                    "T {t:.4} s: {:?} after {} iterations, terminal error {:.2e}",
                    tr.status, tr.iterations, tr.kkt.feasibility
                );
            }
        })
        .map_err(|e| e.to_string())?
    } else if let Some(n) = multistart {
        if n == 0 {
            return Err(Failure::new(
                Code::Usage,
                "--multistart needs at least 1 start",
            ));
        }
        if !quiet {
            eprintln!("multi-start: {n} initial guesses in parallel");
        }
        fhocp::multistart(&problem, &params, n, settings).map_err(|e| e.to_string())?
    } else {
        let log = progress(quiet);
        let cont = !args.no_continuation;
        let (p, pa, i) = (&problem, &params, &init);
        let r = match args.qp {
            QpBackend::Auto => fhocp::solve_with(
                p,
                pa,
                i,
                settings,
                cont,
                fhocp::NativeWithFallback::new(problem.intervals),
                log,
            ),
            QpBackend::Clarabel => {
                fhocp::solve_with(p, pa, i, settings, cont, ClarabelSolver::default(), log)
            }
            QpBackend::Riccati => fhocp::solve_with(
                p,
                pa,
                i,
                settings,
                cont,
                RiccatiIpm::<4, 1>::new(problem.intervals),
                log,
            ),
        };
        let mut tr = r.map_err(|e| e.to_string())?;
        tr.init = init_label.clone();
        tr
    };
    let mut tr = tr;
    if replan {
        tr.init = format!("{}:{}", tr.init, init_label);
    }
    if let Some(out) = &args.out {
        let format = args
            .format
            .map(Format::from)
            .or_else(|| Format::from_path(out))
            .unwrap_or(Format::Json);
        tr.save_as(out, format).map_err(|e| load_failure(&e))?;
    }
    if let Some(fig) = &args.plot {
        let m = [Member {
            tr: &tr,
            label: "fhocp".into(),
        }];
        plot_trajectories(&m, fig, "qube fhocp").map_err(|e| Failure::new(Code::Io, e))?;
    }
    if args.json {
        println!("{}", tr.summary());
    } else {
        println!("status        {:?}", tr.status);
        println!("iterations    {}", tr.iterations);
        println!("solve time    {:.3} s", tr.solve_time_s);
        println!("cost          {:.6}", tr.cost);
        println!(
            "kkt           stationarity {:.2e}, feasibility {:.2e}, complementarity {:.2e}",
            tr.kkt.stationarity, tr.kkt.feasibility, tr.kkt.complementarity
        );
        if let Some(t) = tr.min_time_s {
            println!("minimum time  {t:.6} s");
        }
        println!(
            "resim         max |theta| {:.2} deg, max |V| {:.3} V, alpha(T) {:.2} deg",
            tr.resim.max_abs_theta.to_degrees(),
            tr.resim.max_abs_voltage,
            tr.resim.x.last().map_or(0.0, |x| x[1].to_degrees())
        );
        if let Some(out) = &args.out {
            println!("trajectory    {}", out.display());
        }
        if let Some(fig) = &args.plot {
            println!("figure        {}", fig.display());
        }
    }
    if matches!(tr.status, SqpStatus::Solved | SqpStatus::Feasible) {
        Ok(())
    } else {
        Err(Failure::new(
            Code::NotConverged,
            format!(
                "the solve ended {:?} after {} iterations: no solution{}",
                tr.status,
                tr.iterations,
                args.out.as_ref().map_or(String::new(), |o| format!(
                    " ({} holds the last iterate, status {:?})",
                    o.display(),
                    tr.status
                ))
            ),
        ))
    }
}
