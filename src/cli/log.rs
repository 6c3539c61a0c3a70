//! `qube log recover IN OUT`: a damaged or unfinished MCAP log (a run killed by SIGKILL or a
//! power loss) rewritten as a finished, indexed file (`qube_plant::log::recover`); `qube log
//! check LOG`: how a log ends (finished, or where it was cut), exit 0 only for a finished one.

use crate::cli::exit::{log_failure, Code, Failure};
use clap::{Args as ClapArgs, Subcommand};
use std::path::PathBuf;

#[derive(Debug, ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: LogCommand,
}

#[derive(Debug, Subcommand)]
pub enum LogCommand {
    /// Copy everything readable of IN (up to its first damage) into OUT, a finished MCAP file
    /// with summary, indexes and statistics.
    Recover {
        /// The damaged or unfinished log.
        input: PathBuf,
        /// The finished log to write (not IN).
        output: PathBuf,
    },
    /// Say whether LOG is a finished log (summary and end magic) or how it was cut short.
    Check {
        /// The log.
        log: PathBuf,
    },
}

pub fn run(a: Args) -> Result<(), Failure> {
    match a.command {
        LogCommand::Recover { input, output } => {
            let r = qube_plant::log::recover(&input, &output).map_err(log_failure)?;
            println!(
                "{}: {}; wrote {}: {} messages on {} channels, {} metadata, {} attachments{}",
                input.display(),
                r.input.describe(),
                output.display(),
                r.messages,
                r.channels,
                r.metadata,
                r.attachments,
                if r.orphan_messages > 0 {
                    format!(
                        " ({} messages without their channel dropped)",
                        r.orphan_messages
                    )
                } else {
                    String::new()
                }
            );
            Ok(())
        }
        LogCommand::Check { log } => {
            let d = qube_plant::log::read_log(&log).map_err(log_failure)?;
            let finished = qube_plant::log::log_is_finalised(&log).map_err(log_failure)?;
            println!(
                "{}: {}, {} messages ({} measurements), {}",
                log.display(),
                d.end.describe(),
                d.messages,
                d.measurements,
                if finished {
                    "finished (summary and end magic)"
                } else {
                    "not finished: `qube log recover` writes an indexed copy"
                }
            );
            if finished {
                Ok(())
            } else {
                Err(Failure::new(Code::Partial, ""))
            }
        }
    }
}
