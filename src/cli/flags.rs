//! Ranges of the numeric command-line flags, checked by clap while it parses (so a bad flag
//! is a usage error before any work): each parser reads the number and checks it against a
//! documented [`Limit`] of `qube_plant::limits`, and the message names the range:
//! `invalid value '100000' for '--threads <THREADS>': more threads than any machine (allowed
//! [1, 1024])`.

use qube_plant::limits::{common, Limit};

/// Runs of one campaign (the campaign file's own bound).
const RUNS: Limit = Limit::closed(1.0, 1e8).why("more runs than a campaign may hold");
/// Kept failure artefacts.
const KEEP: Limit = Limit::closed(0.0, 10_000.0).why("more artefacts than anyone reads");
/// Initial guesses of `qube fhocp --multistart` (each holds a full trajectory and a solve).
const MULTISTART: Limit = Limit::closed(1.0, 1000.0).why("unbounded work");

fn parse<T: std::str::FromStr>(s: &str) -> Result<T, String>
where
    T::Err: std::fmt::Display,
{
    s.trim().parse::<T>().map_err(|e| e.to_string())
}

/// The message of a refusal without the key (clap names the flag itself).
fn refuse(e: qube_plant::limits::OutOfRange) -> String {
    format!("{} (allowed {})", e.problem, e.allowed)
}

/// `--threads N`.
pub fn threads(s: &str) -> Result<usize, String> {
    common::THREADS
        .check_int("", parse::<usize>(s)?)
        .map_err(refuse)
}

/// `--runs N`.
pub fn runs(s: &str) -> Result<u64, String> {
    RUNS.check_int("", parse::<u64>(s)?).map_err(refuse)
}

/// `--keep N`.
pub fn keep(s: &str) -> Result<usize, String> {
    KEEP.check_int("", parse::<usize>(s)?).map_err(refuse)
}

/// `--multistart N`.
pub fn multistart(s: &str) -> Result<usize, String> {
    MULTISTART.check_int("", parse::<usize>(s)?).map_err(refuse)
}

/// `--max-iter N` of a solver.
pub fn iterations(s: &str) -> Result<usize, String> {
    common::ITERATIONS
        .check_int("", parse::<usize>(s)?)
        .map_err(refuse)
}

/// `--tol X` of a solver.
pub fn tolerance(s: &str) -> Result<f64, String> {
    common::TOLERANCE
        .check("", parse::<f64>(s)?)
        .map_err(refuse)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 15: `--threads 100000` hung starting threads, `--runs 2^64-1` grew without
    /// bound (ignoring SIGTERM), `--multistart 1e8` aborted on a failed allocation.
    #[test]
    fn hostile_flags_are_refused_with_the_range() {
        assert_eq!(
            threads("100000").unwrap_err(),
            "more threads than any machine (allowed [1, 1024])"
        );
        assert!(threads("0").is_err() && threads("-1").is_err() && threads("x").is_err());
        assert_eq!(threads("8"), Ok(8));
        assert!(runs("18446744073709551615").is_err());
        assert_eq!(runs("500"), Ok(500));
        assert!(multistart("100000000").is_err());
        assert!(iterations("100000000000").is_err());
        assert!(tolerance("1e-300").is_err() && tolerance("nan").is_err());
        assert_eq!(tolerance("1e-6"), Ok(1e-6));
        assert!(keep("1000000").is_err());
    }
}
