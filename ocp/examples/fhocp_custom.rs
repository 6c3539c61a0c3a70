//! An FHOCP of one's own, solved and written out: a shorter horizon (3 s, 150 intervals),
//! a tighter voltage bound (8 V) and arm bound (90 deg), more weight on the voltage, and a
//! heavier pendulum (`mp` +10 %), solved by the same multiple-shooting SQP as `qube fhocp`
//! (native Riccati QP with Clarabel fallback, horizon continuation from the alpha ramp).
//!
//! `cargo run --release -p qube-ocp --example fhocp_custom [OUT.json]` prints the status,
//! cost, KKT residuals and the bounds the re-simulated voltage sequence keeps, and writes the
//! trajectory file (`qube run` replays it with `[controller.swingup] kind = "replay"`).

use qube_ocp::fhocp::{self, Init, Problem};
use qube_ocp::nlp::{SqpSettings, SqpStatus};
use qube_plant::Params;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).unwrap_or_else(|| {
        std::env::temp_dir()
            .join("fhocp_custom.json")
            .display()
            .to_string()
    });
    let mut problem = Problem {
        horizon: 3.0,
        intervals: 150,
        voltage_max: 8.0,
        theta_max_deg: 90.0,
        ..Problem::default()
    };
    problem.weights.voltage *= 2.0;
    problem.validate(std::path::Path::new("fhocp_custom"))?;
    let params = Params {
        mp: Params::default().mp * 1.1,
        ..Params::default()
    };
    let tr = fhocp::solve_default(
        &problem,
        &params,
        &Init::Ramp,
        SqpSettings::default(),
        |_| {},
    )?;
    println!(
        "status      {:?} after {} iterations, {:.3} s",
        tr.status, tr.iterations, tr.solve_time_s
    );
    println!("cost        {:.4}", tr.cost);
    println!(
        "kkt         stationarity {:.1e}  feasibility {:.1e}  complementarity {:.1e}",
        tr.kkt.stationarity, tr.kkt.feasibility, tr.kkt.complementarity
    );
    let alpha_end = tr.resim.x.last().map_or(0.0, |x| x[1]);
    println!(
        "resim       max |V| {:.3} V  max |theta| {:.1} deg  alpha(T) {:.1} deg",
        tr.resim.max_abs_voltage,
        tr.resim.max_abs_theta.to_degrees(),
        alpha_end.to_degrees()
    );
    assert_eq!(tr.status, SqpStatus::Solved);
    assert!(tr.resim.max_abs_voltage <= 8.0 + 1e-6);
    assert!(tr.resim.max_abs_theta.to_degrees() <= 90.0 + 0.5);
    assert!(
        (alpha_end - std::f64::consts::PI).abs().to_degrees() < 10.0,
        "ends near upright"
    );
    tr.save(&out)?;
    println!("trajectory  {out}");
    Ok(())
}
