//! `qube design`: every feedback and observer gain of the report, computed from a parameter
//! file and an optional design file, with the closed-loop poles.

use crate::cli::exit::{load_failure, Failure};
use clap::Args;
use qube_mpc::design::{DesignReport, Designs, GainReport, ObserverReport, PidReport};
use qube_mpc::spec::DesignSpec;
use std::fmt::Write as _;
use std::path::PathBuf;

/// Compute LQR, integral LQR, pole placement (plain and integral), Luenberger, Kalman and PID.
///
/// Gains are used as u = -K (x - x_ref) with x = [theta, alpha, theta_dot, alpha_dot] and
/// x_ref = [theta_ref, pi, 0, 0] (upright; SI units, rad). The integral designs use
/// u = -K [x - x_ref; z] with z = integral of (theta_ref - theta) dt. Observers:
/// xhat' = A xhat + B u + L (y - C xhat), y = [theta, alpha]. The PID is the report's IFB form
/// (derivative on the measurement). Poles are [re, im]; discrete designs (2 ms) are in the
/// z-plane, observer gains there in current (filter) form.
#[derive(Debug, Args)]
#[command(after_help = "Every gain is used as u = -K (x - x_ref), x_ref = [theta_ref, pi, 0, 0].")]
pub struct DesignArgs {
    /// Parameter file (TOML, as `qube params` prints it); default: the built-in parameters.
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Design file (TOML) overriding weights, poles, noise covariances and PID settings;
    /// default: the report's values.
    #[arg(long, value_name = "FILE")]
    pub design: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: DesignArgs) -> Result<(), Failure> {
    let params = crate::cli::plant::load_params(args.params.as_ref())?;
    let spec = match &args.design {
        Some(f) => DesignSpec::load(f).map_err(|e| load_failure(&e))?,
        None => DesignSpec::default(),
    };
    let designs = Designs::compute(&params, &spec).map_err(|e| e.to_string())?;
    let report = designs.report();
    if args.json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
        println!("{text}");
    } else {
        print!("{}", table(&report));
    }
    Ok(())
}

fn poles(p: &[[f64; 2]]) -> String {
    p.iter()
        .map(|[re, im]| {
            // A repeated real pole (Jordan block) comes back with a ~1e-8 imaginary part.
            if im.abs() < 5e-5 * re.abs().max(1.0) {
                format!("{re:.4}")
            } else {
                format!("{re:.4}{im:+.4}i")
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn gain(out: &mut String, name: &str, g: &GainReport) {
    let k =
        g.k.iter()
            .map(|v| format!("{v:.4}"))
            .collect::<Vec<_>>()
            .join(", ");
    let _ = writeln!(out, "{name:<16} K = [{k}]");
    let _ = writeln!(out, "{:<16} poles: {}", "", poles(&g.poles));
}

fn observer(out: &mut String, name: &str, o: &ObserverReport) {
    let _ = writeln!(out, "{name:<16} L =");
    for row in &o.l {
        let _ = writeln!(out, "{:<18}[{:>12.5e}, {:>12.5e}]", "", row[0], row[1]);
    }
    let _ = writeln!(out, "{:<16} poles: {}", "", poles(&o.poles));
}

fn pid(out: &mut String, name: &str, p: &PidReport) {
    let _ = writeln!(
        out,
        "{name:<16} Kp = {:.4}, Ki = {:.4}, Kd = {:.4}, N = {}: crossover {:.3} rad/s, phase margin {:.2} deg",
        p.kp, p.ki, p.kd, p.n, p.crossover_rad_s, p.phase_margin_deg
    );
    let _ = writeln!(
        out,
        "{:<16} dominant closed-loop poles: {}",
        "",
        poles(&p.dominant_poles)
    );
    let _ = writeln!(
        out,
        "{:<16} all closed-loop poles: {}",
        "",
        poles(&p.closed_loop_poles)
    );
}

fn table(r: &DesignReport) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "convention: {}", r.convention);
    let _ = writeln!(
        out,
        "open-loop poles (upright): {}",
        poles(&r.open_loop_poles_up)
    );
    let _ = writeln!(out, "\ncontinuous designs");
    gain(&mut out, "lqr", &r.lqr);
    gain(&mut out, "lqr_integral", &r.lqr_integral);
    gain(&mut out, "place", &r.place);
    gain(&mut out, "place_integral", &r.place_integral);
    observer(&mut out, "luenberger", &r.luenberger);
    observer(&mut out, "kalman", &r.kalman);
    let _ = writeln!(
        out,
        "\ndiscrete designs at Ts = {} s (z-plane poles, current-form gains)",
        r.discrete.ts
    );
    gain(&mut out, "dlqr", &r.discrete.lqr);
    observer(&mut out, "luenberger", &r.discrete.luenberger);
    observer(&mut out, "kalman", &r.discrete.kalman);
    let _ = writeln!(out, "\nPID position control of theta (IFB form)");
    pid(&mut out, "given gains", &r.pid);
    pid(&mut out, "Bode design", &r.pid_design);
    out
}
