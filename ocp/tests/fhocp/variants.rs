//! The FHOCP's variants from both cold starts: other voltage and arm bounds, the cost on the
//! 2 ms grid, the terminal equality, and the plant's mass and motor constant 10 % off. Each
//! must converge to KKT tolerance with every bound holding on the 2 ms re-simulation (a
//! regression guard on the horizon continuation, whose short problem is a coarser and
//! looser version of each of these).

use qube_ocp::fhocp::{solve_default, Init, Problem};
use qube_ocp::nlp::{SqpSettings, SqpStatus};
use qube_plant::Params;

fn cases() -> Vec<(String, Problem, Params)> {
    let base = Problem::default();
    let mut cases = vec![];
    for v in [5.0, 8.0] {
        cases.push((
            format!("voltage_max {v}"),
            Problem {
                voltage_max: v,
                ..base.clone()
            },
            Params::default(),
        ));
    }
    for th in [30.0, 90.0] {
        cases.push((
            format!("theta_max_deg {th}"),
            Problem {
                theta_max_deg: th,
                ..base.clone()
            },
            Params::default(),
        ));
    }
    cases.push((
        "cost_on_substeps".into(),
        Problem {
            cost_on_substeps: true,
            ..base.clone()
        },
        Params::default(),
    ));
    for f in [0.9, 1.1] {
        let mut p = Params::default();
        p.mp *= f;
        cases.push((format!("mp x {f}"), base.clone(), p));
        let mut p = Params::default();
        p.Km *= f;
        cases.push((format!("Km x {f}"), base.clone(), p));
    }
    cases
}

#[test]
fn every_variant_converges_from_both_cold_starts_with_its_bounds_held() {
    for (name, p, params) in cases() {
        for init in [Init::Ramp, Init::Zero] {
            let tr = solve_default(&p, &params, &init, SqpSettings::default(), |_| {}).unwrap();
            let what = format!("{name} from {}", init.label());
            assert_eq!(tr.status, SqpStatus::Solved, "{what}: {:?}", tr.kkt);
            assert!(tr.kkt.max() <= 1e-6, "{what}: {:?}", tr.kkt);
            let th = tr.resim.max_abs_theta.to_degrees();
            assert!(th <= p.theta_max_deg + 1e-6, "{what}: max |theta| {th}");
            let v = tr.resim.max_abs_voltage;
            assert!(v <= p.voltage_max + 1e-9, "{what}: max |V| {v}");
            let end = tr.resim.x.last().unwrap();
            assert!(
                (end[1] - std::f64::consts::PI).abs() < 0.05,
                "{what}: {end:?}"
            );
        }
    }
}
