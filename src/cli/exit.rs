//! Exit codes: 0 only for success, one documented code per failure class (README, "Exit
//! codes"), and a closed or full stdout that ends the program like other Unix tools instead
//! of a panic.
//!
//! Commands return `Result<(), String>` (code [`Code::Failed`]) or `Result<(), Failure>` when
//! they know the class; `main` maps both here, in one place. Classes a command cannot tell
//! apart stay [`Code::Failed`]: a wrong class would fool a script more than a general one.

use std::io::Write;
use std::process::ExitCode;

/// The failure classes and their exit codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Code {
    /// A failure not in a class below (a run that could not be carried out, a plot that
    /// could not be drawn).
    Failed = 1,
    /// Bad command line (clap's own errors, conflicting or missing flags).
    Usage = 2,
    /// An input file that is there but cannot be used: not a regular file, too large, not
    /// UTF-8, a syntax error, an unknown key, a value out of range, a damaged MCAP log.
    BadInput = 3,
    /// The operating system refused a read or a write (missing file, permission, full disk,
    /// closed stdout).
    Io = 4,
    /// A solver ended without a solution (`qube fhocp`: NumericalError, QpFailed,
    /// LineSearchFailed, MaxIterations); what it had is still written if asked, marked so.
    NotConverged = 5,
    /// The result is partial (`qube campaign merge` with shards missing).
    Partial = 7,
    /// Stopped by SIGINT (128 + 2) after a clean stop.
    Interrupted = 130,
    /// Stopped by SIGTERM (128 + 15) after a clean stop.
    Terminated = 143,
}

/// A failed command: its class and its one-line message (empty: print nothing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Failure {
    pub code: Code,
    pub message: String,
}

impl Failure {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    /// The exit after a run stopped by `signal` (SIGINT or SIGTERM), the log finished.
    pub fn stopped_by(signal: i32, message: impl Into<String>) -> Self {
        // POSIX fixes SIGTERM = 15 (SIGINT = 2) on every Unix qube builds for.
        let code = if signal == 15 {
            Code::Terminated
        } else {
            Code::Interrupted
        };
        Self::new(code, message)
    }
}

impl From<String> for Failure {
    fn from(message: String) -> Self {
        Self::new(Code::Failed, message)
    }
}

impl From<qube_runtime::runner::SignalHandlerError> for Failure {
    fn from(e: qube_runtime::runner::SignalHandlerError) -> Self {
        Self::new(Code::Failed, e.to_string())
    }
}

impl From<&str> for Failure {
    fn from(message: &str) -> Self {
        Self::new(Code::Failed, message)
    }
}

/// A file reader's error: [`Code::Io`] when the operating system refused, [`Code::BadInput`]
/// when the file is there but is not what it must be.
pub fn read_failure(e: &qube_plant::files::ReadError) -> Failure {
    let code = if e.is_io() { Code::Io } else { Code::BadInput };
    Failure::new(code, e.to_string())
}

/// An input's loader error (`Params::load`, `Problem::load`, `Trajectory::load`, ...):
/// [`Code::Io`] when an `std::io::Error` is in its source chain (the operating system
/// refused), [`Code::BadInput`] otherwise (the file is there but cannot be used).
pub fn load_failure(e: &(dyn std::error::Error + 'static)) -> Failure {
    let mut cur = Some(e);
    while let Some(x) = cur {
        if x.is::<std::io::Error>() {
            return Failure::new(Code::Io, e.to_string());
        }
        cur = x.source();
    }
    Failure::new(Code::BadInput, e.to_string())
}

/// A log reader's or writer's error: [`Code::Io`] when the operating system refused (an input
/// that cannot be read, an output that cannot be written), [`Code::BadInput`] when the input
/// is not a readable MCAP log.
pub fn log_failure(e: qube_plant::log::LogError) -> Failure {
    use qube_plant::log::LogError;
    match &e {
        LogError::Read(r) => read_failure(r),
        LogError::Io { .. } => Failure::new(Code::Io, e.to_string()),
        LogError::Mcap { .. } => Failure::new(Code::BadInput, e.to_string()),
    }
}

/// Write errors on stdout end the program here, not in a panic: EPIPE (`qube ... | head`)
/// quietly with the shell's SIGPIPE status 141, others (`> /dev/full`) with one line and
/// [`Code::Io`]. `println!` panics with "failed printing to stdout: ..." on such an error; the
/// hook recognises that message and exits before the default hook prints a panic.
pub fn guard_stdout() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if let Some(why) = msg.strip_prefix("failed printing to stdout: ") {
            stdout_failed(why);
        }
        default(info);
    }));
}

fn stdout_failed(why: &str) -> ! {
    if why.contains("Broken pipe") || why.contains("os error 32") {
        std::process::exit(141);
    }
    let _ = writeln!(std::io::stderr(), "error: cannot write to stdout: {why}");
    std::process::exit(Code::Io as i32);
}

/// The process's exit: prints the failure's line on stderr and flushes stdout (a buffered
/// tail that cannot be written is an I/O failure, not a silent success).
pub fn finish(result: Result<(), Failure>) -> ExitCode {
    if let Err(e) = std::io::stdout().flush() {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            return ExitCode::from(141);
        }
        let _ = writeln!(std::io::stderr(), "error: cannot write to stdout: {e}");
        return ExitCode::from(Code::Io as u8);
    }
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            if !f.message.is_empty() {
                // One clear line; never a panic or a backtrace for bad input.
                let _ = writeln!(
                    std::io::stderr(),
                    "error: {}",
                    f.message.lines().next().unwrap_or("unknown error")
                );
            }
            ExitCode::from(f.code as u8)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_distinct_and_signals_follow_the_shell_convention() {
        let all = [
            Code::Failed,
            Code::Usage,
            Code::BadInput,
            Code::Io,
            Code::NotConverged,
            Code::Partial,
            Code::Interrupted,
            Code::Terminated,
        ];
        for (i, a) in all.iter().enumerate() {
            assert_ne!(*a as u8, 0);
            for b in &all[i + 1..] {
                assert_ne!(*a as u8, *b as u8);
            }
        }
        assert_eq!(Failure::stopped_by(15, "").code as u8, 143);
        assert_eq!(Failure::stopped_by(2, "").code as u8, 130);
    }
}
