//! `qube`: the command-line front end. Thin by design (DESIGN.md): parse, call library
//! functions, print. Every subcommand lives in its own `src/cli/<name>.rs` with a clap `Args`
//! struct and a `run` function returning `Result<(), Failure>` (a `String` error converts to
//! the general class; input files map through `cli::exit::load_failure`/`read_failure`);
//! errors print as one line, and the exit code is the class's (`cli::exit`, README "Exit
//! codes").
//!
//! To add a command: one `pub mod` line in `mod cli`, one `Command` variant, one match arm.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod figures;

mod cli {
    pub mod campaign;
    pub mod check;
    pub mod design;
    pub mod device;
    pub mod exit;
    pub mod fhocp;
    pub mod flags;
    pub mod freq;
    pub mod identify;
    pub mod identify_all;
    pub mod log;
    pub mod plant;
    pub mod plot;
    pub mod qp;
    pub mod rt_check;
    pub mod run;
}

#[derive(Debug, Parser)]
#[command(
    name = "qube",
    version,
    about = "Optimisation-based control of the Quanser QUBE-Servo 2"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Feedback and observer design (LQR, pole placement, integral variants, Luenberger,
    /// Kalman, PID) with closed-loop poles; gains are used as u = -K (x - x_ref),
    /// x_ref = [theta_ref, pi, 0, 0].
    Design(cli::design::DesignArgs),
    /// Print the default parameter file (TOML), or validate and print `--params FILE`.
    Params(cli::plant::ParamsArgs),
    /// Linearise about the down or up equilibrium: A, B, poles and zeros.
    Linearize(cli::plant::LinearizeArgs),
    /// Open-loop analysis (report section 5): both linearisations, dominant-pole figures.
    Analyze(cli::plant::AnalyzeArgs),
    /// Guided four-step sign check of a QUBE (HIL or SPI), or of the emulator with --emulate.
    Check(cli::check::CheckArgs),
    /// Identify parameters from a logged experiment (report 2.3): by-hand formulas, the
    /// simulation-error method, or the generative process-noise estimate.
    Identify(cli::identify::IdentifyArgs),
    /// Frequency validation from sine experiments (report 4, 7, 9.3), with Bode plots.
    Freq(cli::freq::FreqArgs),
    /// Optimal swing-up (report 12): multiple-shooting SQP, variants, trajectory file.
    Fhocp(cli::fhocp::FhocpArgs),
    /// Constraint-satisfaction campaign: randomised runs with faults in parallel; `merge` shards.
    Campaign(cli::campaign::CampaignArgs),
    /// Run a scenario (simulated or real time): MCAP log, plot and summary.
    Run(cli::run::RunArgs),
    /// Plot theta, alpha, V and the mode from an MCAP log.
    Plot(cli::plot::PlotArgs),
    /// Re-solve the QP of a failed MPC tick from an MCAP log with any backend.
    Qp(cli::qp::Args),
    /// MCAP log tools: `recover` a killed run's log as a finished, indexed file; `check` how a
    /// log ends.
    Log(cli::log::Args),
    /// Machine check before a real-time run: wake-up latency histogram, deadline misses,
    /// SCHED_FIFO / mlockall, CPU governor, SMT, isolcpus, a verdict for 500 Hz and advice.
    RtCheck(cli::rt_check::RtCheckArgs),
}

fn main() -> ExitCode {
    cli::exit::guard_stdout();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version print as usual; usage errors become one line.
        Err(e) if !e.use_stderr() => e.exit(),
        Err(e) => {
            let msg = e.to_string();
            let first = msg.lines().next().unwrap_or("error: bad arguments");
            eprintln!("{first} (see `qube --help`)");
            return ExitCode::from(cli::exit::Code::Usage as u8);
        }
    };
    use cli::exit::Failure;
    let result: Result<(), Failure> = match cli.command {
        Command::Design(a) => cli::design::run(a),
        Command::Params(a) => cli::plant::run_params(a),
        Command::Linearize(a) => cli::plant::run_linearize(a),
        Command::Analyze(a) => cli::plant::run_analyze(a),
        Command::Check(a) => cli::check::run(a),
        Command::Identify(a) => cli::identify::run(a),
        Command::Freq(a) => cli::freq::run(a),
        Command::Fhocp(a) => cli::fhocp::run(a),
        Command::Campaign(a) => cli::campaign::run(a),
        Command::Run(a) => cli::run::run(a),
        Command::Plot(a) => cli::plot::run(a),
        Command::Qp(a) => cli::qp::run(a),
        Command::Log(a) => cli::log::run(a),
        Command::RtCheck(a) => cli::rt_check::run(a),
    };
    cli::exit::finish(result)
}
