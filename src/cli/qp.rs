//! `qube qp replay LOG.mcap [--index N] [--backend native|clarabel|osqp]`: re-solve the QP of
//! a failed MPC tick, captured in the log as an attachment (or given as a `.json` artefact).

use crate::cli::exit::{log_failure, read_failure, Code, Failure};
use clap::{Args as ClapArgs, Subcommand, ValueEnum};
use qube_mpc::ltv::{BudgetedSolver, NativeWithRescue, QpArtefact};
use qube_ocp::qp::{ClarabelSolver, RiccatiIpm};
use std::path::PathBuf;

#[derive(Debug, ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: QpCommand,
}

#[derive(Debug, Subcommand)]
pub enum QpCommand {
    /// Re-solve a failed tick's QP from an MCAP log (or a JSON artefact) with a backend.
    Replay(ReplayArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// The native Riccati interior-point method.
    Native,
    /// The native method with a Clarabel rescue (the MPC tests' default).
    Rescue,
    Clarabel,
    /// OSQP (only in builds with the `osqp` feature).
    Osqp,
}

#[derive(Debug, ClapArgs)]
pub struct ReplayArgs {
    /// An MCAP log written by `qube run`, or a `.json` artefact.
    pub log: PathBuf,
    /// Which artefact of the log (0-based, file order); all of them when absent.
    #[arg(long)]
    pub index: Option<usize>,
    #[arg(long, value_enum, default_value = "native")]
    pub backend: Backend,
    /// Give the backend the tick's time limit (the MPC's budget) instead of none.
    #[arg(long)]
    pub with_budget: bool,
    /// Start the solver cold even if the artefact has a warm start.
    #[arg(long)]
    pub cold: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    match args.command {
        QpCommand::Replay(a) => replay(a),
    }
}

fn load(path: &std::path::Path) -> Result<Vec<(String, QpArtefact)>, Failure> {
    use qube_plant::files::{read_text, JSON_LIMIT};
    let bad = |e: String| Failure::new(Code::BadInput, format!("{}: {e}", path.display()));
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
    {
        let text = read_text(path, JSON_LIMIT).map_err(|e| read_failure(&e))?;
        let a = QpArtefact::from_json(&text).map_err(|e| bad(e.to_string()))?;
        return Ok(vec![(path.display().to_string(), a)]);
    }
    // Streamed through the bounded log reader (every record at most MCAP_RECORD_LIMIT).
    let (atts, _) = qube_plant::log::read_attachments_from(
        path,
        qube_runtime::control::mpc::ARTEFACT_ATTACHMENT_PREFIX,
    )
    .map_err(log_failure)?;
    qube_runtime::control::mpc::parse_artefact_attachments(atts).map_err(|e| bad(e.to_string()))
}

fn solver(b: Backend, n: usize) -> Result<Box<dyn BudgetedSolver>, String> {
    Ok(match b {
        Backend::Native => Box::new(RiccatiIpm::<4, 1>::new(n)),
        Backend::Rescue => Box::new(NativeWithRescue::new(n)),
        Backend::Clarabel => Box::new(ClarabelSolver::default()),
        #[cfg(feature = "osqp")]
        Backend::Osqp => Box::new(qube_ocp::qp::OsqpSolver::default()),
        #[cfg(not(feature = "osqp"))]
        Backend::Osqp => {
            return Err("this build has no OSQP backend (rebuild with `--features osqp`)".into())
        }
    })
}

fn replay(a: ReplayArgs) -> Result<(), Failure> {
    solver(a.backend, 1)?; // an unavailable backend fails before any output
    let all = load(&a.log)?;
    if all.is_empty() {
        return Err(format!(
            "{}: no QP artefacts in this log (no MPC tick failed)",
            a.log.display()
        )
        .into());
    }
    let picked: Vec<(usize, &(String, QpArtefact))> = match a.index {
        Some(i) if i < all.len() => vec![(i, &all[i])],
        Some(i) => {
            return Err(Failure::new(
                Code::Usage,
                format!(
                    "--index {i}: the log has {} artefacts (0..{})",
                    all.len(),
                    all.len() - 1
                ),
            ))
        }
        None => all.iter().enumerate().collect(),
    };
    println!("{} artefact(s) in {}", all.len(), a.log.display());
    for (i, (name, art)) in picked {
        let mut art = art.clone();
        if a.cold {
            art.warm = None;
        }
        let n = art.qp.stages.len();
        let mut s = solver(a.backend, n)?;
        s.set_time_limit(if a.with_budget {
            Some(art.settings.budget())
        } else {
            None
        });
        let recorded = match (&art.outcome, &art.info) {
            (Some(o), Some(inf)) => format!(
                "{o:?}; solver {} said {:?} after {} iterations, {:.1} us",
                art.solver, inf.status, inf.iterations, inf.solve_time_us
            ),
            (Some(o), None) => format!("{o:?} (did not reach the solver)"),
            _ => "no outcome recorded".into(),
        };
        let (info, sol) = art.replay(&mut *s).map_err(|e| {
            let m = format!("{}: artefact {i} ({name}): {e}", a.log.display());
            Failure::new(Code::BadInput, m)
        })?;
        println!(
            "[{i}] {name}: t = {:.3} s, N = {n}, warm start: {}",
            art.t.0,
            art.warm.is_some()
        );
        println!("    recorded: {recorded}");
        println!(
            "    replay ({}): {:?}, {} iterations, {:.1} us, objective {:.6e}, primal res {:.2e}, dual res {:.2e}, du0 {:+.4} V",
            s.name(),
            info.status,
            info.iterations,
            info.solve_time.as_secs_f64() * 1e6,
            info.objective,
            info.primal_residual,
            info.dual_residual,
            QpArtefact::first_deviation(&sol)
        );
    }
    Ok(())
}
