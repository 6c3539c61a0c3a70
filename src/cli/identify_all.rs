//! `qube identify all LOG... [--params CURRENT.toml] [--out NEW.toml] [--plot FIG.png]`: run
//! every identification method on the logs it is given, compare the estimates with each other
//! and with the current parameters, and write the combined parameter file.
//!
//! Each log is recognised by the scenario name the runtime stored in it (`ident_friction`,
//! `ident_stiffness`, `ident_motor`, `ident_pendulum`, `ident_arm`, `ident_sine_sawtooth`,
//! `ident_chirp` and the `*_planned` files of `qube identify plan`); a log of another
//! experiment is an error naming it. An estimate that is not positive, or more than 3x away
//! from the current value, is reported as implausible and left out of the combination (a
//! by-hand formula applied to the wrong experiment gives such numbers, e.g. a negative
//! stiffness). Combination, in the report's order: `tau_s` from the friction ramp
//! (extrapolated breakaway), then the SEM's values where a SEM log was given, otherwise the
//! by-hand ones (`Ks` from the both-sides stiffness, else the arm step, else the stiffness
//! step; `Jtot`, `Br` from the arm step; `Jp`, `Bp` from the free pendulum); `Jm` from the
//! motor step.

use crate::cli::exit::{load_failure, Code, Failure};
use crate::cli::identify::AllArgs;
use qube_ident::byhand::{self, RES};
use qube_ident::log::read_experiment;
use qube_ident::sem::{sem, simulate, InitialState, SemSettings};
use qube_ident::Record;
use qube_plant::{Method, Params};
use serde::Serialize;
use std::path::Path;

/// Which experiment a log holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
enum Experiment {
    Friction,
    StiffnessBoth,
    Stiffness,
    Motor,
    Pendulum,
    Arm,
    Sem,
}

fn classify(path: &Path, scenario_toml: Option<&str>) -> Result<Experiment, String> {
    let name = scenario_toml
        .and_then(|t| toml::from_str::<toml::Table>(t).ok())
        .and_then(|t| t.get("name").and_then(|n| n.as_str()).map(String::from))
        .or_else(|| path.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .unwrap_or_default();
    let n = name.to_ascii_lowercase();
    let kinds = [
        ("friction", Experiment::Friction),
        ("stiffness_both", Experiment::StiffnessBoth),
        ("stiffness", Experiment::Stiffness),
        ("motor", Experiment::Motor),
        ("pendulum", Experiment::Pendulum),
        ("arm", Experiment::Arm),
        ("sine_sawtooth", Experiment::Sem),
        ("chirp", Experiment::Sem),
    ];
    kinds
        .iter()
        .find(|(k, _)| n.starts_with("ident_") && n.contains(k))
        .map(|(_, e)| *e)
        .ok_or_else(|| {
            format!(
                "{}: scenario `{name}` is not an identification experiment (run one of scenarios/ident_*.toml)",
                path.display()
            )
        })
}

/// One estimate of one parameter.
#[derive(Debug, Clone, Serialize)]
struct Estimate {
    param: &'static str,
    method: &'static str,
    value: f64,
    /// 95 % half-width, when the method gives one.
    ci95: Option<f64>,
    current: f64,
    /// Left out of the combination, and why.
    rejected: Option<String>,
}

fn current(p: &Params, key: &str) -> f64 {
    match key {
        "tau_s" => p.tau_s,
        "Ks" => p.Ks,
        "Jtot" => p.jtot(),
        "Br" => p.Br,
        "Jp" => p.Jp,
        "Bp" => p.Bp,
        "Jm + Jh" => p.Jm + p.Jh,
        "Km" => p.Km,
        _ => f64::NAN,
    }
}

fn push(
    out: &mut Vec<Estimate>,
    p: &Params,
    param: &'static str,
    method: &'static str,
    v: f64,
    ci: Option<f64>,
) {
    let cur = current(p, param);
    let rejected = if !(v > 0.0 && v.is_finite()) {
        Some(format!(
            "not positive ({v:.4e}): not this experiment, or it did not work"
        ))
    } else if cur > 0.0 && !(v / cur > 1.0 / 3.0 && v / cur < 3.0) {
        Some(format!(
            "{:.3}x the current value: implausible, check the log",
            v / cur
        ))
    } else {
        None
    };
    out.push(Estimate {
        param,
        method,
        value: v,
        ci95: ci,
        current: cur,
        rejected,
    });
}

/// The first accepted estimate of `param` among `methods` (in that order of preference).
fn pick(est: &[Estimate], param: &str, methods: &[&str]) -> Option<f64> {
    methods.iter().find_map(|m| {
        est.iter()
            .find(|e| e.param == param && e.method == *m && e.rejected.is_none())
            .map(|e| e.value)
    })
}

pub fn run(a: AllArgs) -> Result<(), Failure> {
    let p = crate::cli::plant::load_params(a.files.params.as_ref())?;
    let mut logs: Vec<(Experiment, Record, std::path::PathBuf)> = vec![];
    for path in &a.logs {
        let exp = read_experiment(path).map_err(|e| load_failure(&e))?;
        let kind =
            classify(path, exp.scenario_toml()).map_err(|e| Failure::new(Code::BadInput, e))?;
        logs.push((kind, exp.record, path.clone()));
    }
    logs.sort_by_key(|(k, _, _)| *k as u8);
    let mut est: Vec<Estimate> = vec![];
    let mut notes: Vec<String> = vec![];
    let mut tau_s = p.tau_s;
    let mut sem_fit = None;
    for (kind, rec, path) in &logs {
        let ctx = |e: qube_ident::IdentError| format!("{}: {e}", path.display());
        match kind {
            Experiment::Friction => {
                let r = byhand::static_friction(rec, &p, 2.0 * RES, 30.0 * RES).map_err(ctx)?;
                push(
                    &mut est,
                    &p,
                    "tau_s",
                    "friction (first motion)",
                    r.tau_s,
                    None,
                );
                if let Some(t) = r.tau_s_extrapolated {
                    push(&mut est, &p, "tau_s", "friction (extrapolated)", t, None);
                }
                if let Some(t) = pick(
                    &est,
                    "tau_s",
                    &["friction (extrapolated)", "friction (first motion)"],
                ) {
                    tau_s = t;
                }
            }
            Experiment::StiffnessBoth => {
                let r = byhand::cable_stiffness_both_sides(rec, &p, 3.0).map_err(ctx)?;
                push(&mut est, &p, "Ks", "stiffness both sides", r.ks, None);
                push(&mut est, &p, "tau_s", "stiffness both sides", r.tau_s, None);
            }
            Experiment::Stiffness => {
                let r = byhand::cable_stiffness(rec, &p, tau_s, 2.0).map_err(ctx)?;
                push(&mut est, &p, "Ks", "stiffness step", r.ks, None);
            }
            Experiment::Motor => {
                let r = byhand::motor_step(rec, &p, 0.0, 3).map_err(ctx)?;
                push(&mut est, &p, "Jm + Jh", "motor step", r.jmh, None);
                notes.push(format!(
                    "motor step: Br {:.4e} of the bare motor (a difference of two large terms; not combined)",
                    r.br
                ));
            }
            Experiment::Pendulum => {
                let r = byhand::pendulum_free_response(rec, &p, 8.0 * RES).map_err(ctx)?;
                push(&mut est, &p, "Jp", "pendulum free response", r.jp, None);
                push(&mut est, &p, "Bp", "pendulum free response", r.bp, None);
            }
            Experiment::Arm => {
                let r = byhand::arm_step(rec, &p, None, 2.0).map_err(ctx)?;
                push(&mut est, &p, "Ks", "arm step", r.ks, None);
                push(&mut est, &p, "Jtot", "arm step", r.jtot, None);
                push(&mut est, &p, "Br", "arm step", r.br, None);
            }
            Experiment::Sem => {
                let r = sem(rec, &p, &SemSettings::default()).map_err(ctx)?;
                for f in &r.fitted {
                    push(
                        &mut est,
                        &p,
                        f.param.key(),
                        "SEM",
                        f.value,
                        Some(1.96 * f.std),
                    );
                }
                for w in &r.warnings {
                    notes.push(format!("SEM ({}): {w}", path.display()));
                }
                sem_fit = Some((r, rec.clone(), path.clone()));
            }
        }
    }
    // Combine.
    let mut new = p;
    new.tau_s = tau_s;
    if let Some(v) = pick(
        &est,
        "Ks",
        &["SEM", "stiffness both sides", "arm step", "stiffness step"],
    ) {
        new.Ks = v;
    }
    if let Some(v) = pick(&est, "Jtot", &["SEM", "arm step"]) {
        new.Jtot = Some(v);
    }
    if let Some(v) = pick(&est, "Br", &["SEM", "arm step"]) {
        new.Br = v;
    }
    if let Some(v) = pick(&est, "Jp", &["SEM", "pendulum free response"]) {
        new.Jp = v;
    }
    if let Some(v) = pick(&est, "Bp", &["SEM", "pendulum free response"]) {
        new.Bp = v;
    }
    if let Some(v) = pick(&est, "Jm + Jh", &["motor step"]) {
        new.Jm = (v - p.Jh).max(0.0);
    }
    for e in est.iter().filter(|e| e.rejected.is_some()) {
        notes.push(format!(
            "{} from the {}: {}",
            e.param,
            e.method,
            e.rejected.as_deref().unwrap_or_default()
        ));
    }
    let mut text = String::from("parameter  method                        estimate     (95 %)      current      vs current  vs chosen\n");
    for e in &est {
        let chosen = current(&new, e.param);
        text += &format!(
            "{:<10} {:<29} {:.5e} {:>10} {:.5e} {:>+9.2} % {:>+8.2} %{}\n",
            e.param,
            e.method,
            e.value,
            e.ci95
                .map(|c| format!("+-{:.2}%", 100.0 * c / e.value.abs()))
                .unwrap_or_default(),
            e.current,
            100.0 * (e.value / e.current - 1.0),
            100.0 * (e.value / chosen - 1.0),
            if e.rejected.is_some() {
                "  REJECTED"
            } else {
                ""
            }
        );
    }
    for n in &notes {
        text += &format!("note: {n}\n");
    }
    if let Some(out) = &a.files.out {
        new.validate(Path::new("combined parameters"))
            .map_err(|e| e.to_string())?;
        new.save(out).map_err(|e| e.to_string())?;
        text += &format!("wrote {}\n", out.display());
    }
    if let Some(fig) = &a.plot {
        let (r, rec, path) = sem_fit.as_ref().ok_or(
            "--plot draws the SEM log's fit: give an ident_sine_sawtooth or ident_chirp log",
        )?;
        let xs = simulate(rec, &new, Method::Rk2, InitialState::Given(r.x0));
        let th: Vec<f64> = xs.iter().map(|x| x[0]).collect();
        let al: Vec<f64> = xs.iter().map(|x| x[1]).collect();
        crate::figures::ident::plot_fit(
            fig,
            &format!("{}: measured vs the combined model", path.display()),
            &rec.t,
            &[
                crate::figures::ident::FitPanel {
                    label: "theta",
                    measured: &rec.theta,
                    model: &th,
                },
                crate::figures::ident::FitPanel {
                    label: "alpha",
                    measured: &rec.alpha,
                    model: &al,
                },
            ],
        )?;
        text += &format!("wrote {}\n", fig.display());
    }
    if a.files.json {
        let v = serde_json::json!({
            "estimates": est,
            "notes": notes,
            "params": new,
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?
        );
    } else {
        print!("{text}");
    }
    Ok(())
}
