//! `qube fhocp`: solve the report's finite-horizon swing-up (section 12) or a variant by
//! multiple-shooting SQP; progress (iteration, cost, infeasibility, step, KKT) on stderr, a
//! summary on stdout (`--json`: the trajectory file's summary object), the trajectory with
//! `--out` (schema: `qube_ocp::fhocp::trajectory`).

use crate::cli::exit::{load_failure, Code, Failure};
use clap::{Args, ValueEnum};
use qube_ocp::fhocp::{self, Init, Problem, Trajectory};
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
    /// Minimum-time variant: bisection on the horizon with x_N = target (see `[min_time]`).
    #[arg(long)]
    pub min_time: bool,
    /// Solve from N initial guesses in parallel and keep the best.
    #[arg(long, value_parser = super::flags::multistart)]
    pub multistart: Option<usize>,
    /// Write the trajectory (JSON) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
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

/// Exits [`Code::NotConverged`] when the solve ends without a solution (the trajectory is
/// still written with `--out`, its `status` saying so, and the summary printed).
pub fn run(args: FhocpArgs) -> Result<(), Failure> {
    let problem = match &args.problem {
        Some(p) => Problem::load(p).map_err(|e| load_failure(&e))?,
        None => Problem::default(),
    };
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
    let tr = if args.min_time {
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
        tr.init = init_label;
        tr
    };
    if let Some(out) = &args.out {
        tr.save(out).map_err(|e| load_failure(&e))?;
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
            println!("minimum time  {t:.4} s");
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
