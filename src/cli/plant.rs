//! `qube params`, `qube linearize`, `qube analyze`: the plant's parameters and its linear
//! analysis (report section 5). Thin: parse, call `qube_plant`, print.
//!
//! JSON shapes (`--json`), numbers in SI units, complex numbers as `[re, im]`:
//! - `linearize`: `{"at", "A": 4x4 rows, "B": 4x1 rows, "poles", "zeros_theta", "zeros_alpha"}`;
//! - `analyze`: `{"down": {..as linearize..}, "up": {..}, "dominant": {"omega_n", "xi",
//!   "peak_time_s", "settling_time_s", "overshoot_pct"} or null}`.
//!
//! Everything is recomputed from the parameters on every call (nothing is cached).

use crate::cli::exit::{load_failure, Failure};
use clap::{Args, ValueEnum};
use qube_plant::lti::{margins, Equilibrium, LinearModel, MarginOptions, Output, StepFigures, C64};
use qube_plant::{Model, Params};
use serde::Serialize;
use std::path::PathBuf;

/// Print the default parameter file, or validate and print a given one.
#[derive(Debug, Args)]
pub struct ParamsArgs {
    /// Parameter file to validate and print (default: the built-in set).
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Also write the (validated) parameters to this file.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

/// Which equilibrium to linearise about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum At {
    /// Hanging, alpha = 0.
    Down,
    /// Upright, alpha = pi.
    Up,
}

impl From<At> for Equilibrium {
    fn from(a: At) -> Self {
        match a {
            At::Down => Equilibrium::Down,
            At::Up => Equilibrium::Up,
        }
    }
}

/// Linearise about an equilibrium: A, B, poles, zeros of theta/V and alpha/V.
#[derive(Debug, Args)]
pub struct LinearizeArgs {
    /// The equilibrium.
    #[arg(long, value_enum)]
    pub at: At,
    /// Parameter file (default: the built-in set).
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Open-loop analysis of the report's section 5: both linearisations and the dominant-pole
/// step-response figures.
#[derive(Debug, Args)]
pub struct AnalyzeArgs {
    /// Parameter file (default: the built-in set).
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Load `--params FILE` or fall back to the defaults; errors are one line naming file and key,
/// with the failure's class (a file that is not there: I/O; one that cannot be used: bad input).
pub fn load_params(path: Option<&PathBuf>) -> Result<Params, Failure> {
    match path {
        Some(p) => Params::load(p).map_err(|e| load_failure(&e)),
        None => Ok(Params::default()),
    }
}

/// `qube params`.
pub fn run_params(args: ParamsArgs) -> Result<(), Failure> {
    let p = load_params(args.params.as_ref())?;
    if let Some(out) = &args.out {
        p.save(out).map_err(|e| load_failure(&e))?;
    }
    print!("{}", p.to_toml());
    Ok(())
}

/// The JSON object of one linearisation.
#[derive(Debug, Serialize)]
struct LinearReport {
    at: &'static str,
    #[serde(rename = "A")]
    a: Vec<Vec<f64>>,
    #[serde(rename = "B")]
    b: Vec<Vec<f64>>,
    poles: Vec<[f64; 2]>,
    zeros_theta: Vec<[f64; 2]>,
    zeros_alpha: Vec<[f64; 2]>,
}

fn pairs(v: &[C64]) -> Vec<[f64; 2]> {
    v.iter().map(|z| [z.re, z.im]).collect()
}

fn report(params: &Params, eq: Equilibrium) -> Result<(LinearModel, LinearReport), String> {
    let lm = LinearModel::at_equilibrium(&Model::new(params), eq);
    let e = |err: qube_plant::lti::NumericError| {
        format!("model at the {} equilibrium: {err}", eq.name())
    };
    let r = LinearReport {
        at: eq.name(),
        a: (0..4)
            .map(|i| (0..4).map(|j| lm.a[(i, j)]).collect())
            .collect(),
        b: (0..4).map(|i| vec![lm.b[i]]).collect(),
        poles: pairs(&lm.poles().map_err(e)?),
        zeros_theta: pairs(&lm.zeros(Output::Theta).map_err(e)?),
        zeros_alpha: pairs(&lm.zeros(Output::Alpha).map_err(e)?),
    };
    Ok((lm, r))
}

fn fmt_c(z: &[f64; 2]) -> String {
    format!(
        "{:+.4} {} {:.4}i",
        z[0],
        if z[1] < 0.0 { '-' } else { '+' },
        z[1].abs()
    )
}

fn print_table(r: &LinearReport) {
    let x = r.at;
    println!(
        "Linearisation about the {x} equilibrium (x = [0, {}, 0, 0], V = 0)",
        if x == "up" { "pi" } else { "0" }
    );
    println!("A =");
    for row in &r.a {
        println!(
            "  {}",
            row.iter()
                .map(|v| format!("{v:>12.6}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    println!("B =");
    for row in &r.b {
        println!("  {:>12.6}", row[0]);
    }
    for (name, list) in [
        ("poles", &r.poles),
        ("zeros theta/V", &r.zeros_theta),
        ("zeros alpha/V", &r.zeros_alpha),
    ] {
        println!("{name}:");
        if list.is_empty() {
            println!("  (none)");
        }
        for z in list {
            println!("  {}", fmt_c(z));
        }
    }
}

/// `qube linearize`.
pub fn run_linearize(args: LinearizeArgs) -> Result<(), Failure> {
    let p = load_params(args.params.as_ref())?;
    let (_, r) = report(&p, args.at.into())?;
    if args.json {
        println!("{}", serde_json::to_string(&r).map_err(|e| e.to_string())?);
    } else {
        print_table(&r);
    }
    Ok(())
}

#[derive(Debug, Serialize)]
struct AnalyzeReport {
    down: LinearReport,
    up: LinearReport,
    dominant: Option<StepFigures>,
}

/// `qube analyze`.
pub fn run_analyze(args: AnalyzeArgs) -> Result<(), Failure> {
    let p = load_params(args.params.as_ref())?;
    let (down_lm, down) = report(&p, Equilibrium::Down)?;
    let (_, up) = report(&p, Equilibrium::Up)?;
    let dominant = down_lm.dominant().map_err(|e| e.to_string())?;
    if args.json {
        let r = AnalyzeReport { down, up, dominant };
        println!("{}", serde_json::to_string(&r).map_err(|e| e.to_string())?);
        return Ok(());
    }
    print_table(&down);
    println!();
    print_table(&up);
    println!();
    match dominant {
        Some(f) => {
            println!("Dominant down poles (second-order approximation of the step response):");
            println!("  omega_n        {:.2} rad/s", f.omega_n);
            println!("  xi             {:.3}", f.xi);
            println!("  peak time      {:.2} s", f.peak_time_s);
            println!(
                "  settling time  {:.2} s  (4.6 / (xi omega_n))",
                f.settling_time_s
            );
            println!("  overshoot      {:.1} %", f.overshoot_pct);
        }
        None => println!("Dominant down poles: no stable underdamped pair"),
    }
    // Cross-check against the exact linear step response of theta/V (report Fig. 21).
    let g = down_lm.siso(Output::Theta);
    if let (Some(f), Ok(y)) = (dominant, g.step_response(1e-3, 30_000)) {
        let dc = g.eval(C64::new(0.0, 0.0)).re;
        let horizon = ((3.0 * f.peak_time_s / 1e-3) as usize).clamp(2, y.len());
        let (ipk, ypk) = y[..horizon]
            .iter()
            .enumerate()
            .fold((0, f64::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
        if dc.is_finite() && dc != 0.0 {
            println!(
                "  (exact 4th-order theta/V step: peak {:.2} s, overshoot {:.1} %, DC gain {:.4} rad/V)",
                ipk as f64 * 1e-3,
                100.0 * (ypk - dc) / dc,
                dc
            );
        }
    }
    // The margins of theta/V itself (report Fig. 20), for reference.
    if let Ok(m) = margins(|w| g.freq(w), &MarginOptions::default()) {
        let pm = m.phase_margin_deg.zip(m.gain_crossover);
        let gm = m.gain_margin_db.zip(m.phase_crossover);
        println!(
            "theta/V margins (down): phase {}, gain {}",
            pm.map_or("none (|G| never crosses 1)".into(), |(v, w)| format!(
                "{v:.1} deg at {w:.2} rad/s"
            )),
            gm.map_or(
                "inf (phase never reaches -180 deg)".into(),
                |(v, w)| format!("{v:.1} dB at {w:.2} rad/s")
            ),
        );
    }
    Ok(())
}
