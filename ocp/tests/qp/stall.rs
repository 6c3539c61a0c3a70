//! Regression: three QPs captured by the LTV-MPC (soft |theta| <= 120 deg with an L1 penalty,
//! hard |V| <= 10) on which `RiccatiIpm` used to stop at its iteration limit away from the
//! optimum. Each must now solve, cold and (where the capture has one) warm, and agree with
//! Clarabel. The JSON is the `qp`/`warm` part of `qube_mpc::ltv::QpArtefact` (non-finite
//! numbers as the strings "inf", "-inf", "nan"), read here with `serde_json::Value` so that
//! qube-ocp does not depend on qube-mpc.

use nalgebra::SMatrix;
use qube_ocp::qp::{
    ClarabelSettings, ClarabelSolver, OcpQp, OcpSolution, QpSolver, QpStatus, RiccatiIpm,
    RiccatiSettings, SoftBounds, Stage, Terminal,
};
use serde_json::Value;

fn num(v: &Value) -> f64 {
    match v {
        Value::Number(n) => n.as_f64().unwrap(),
        Value::String(s) => match s.as_str() {
            "inf" => f64::INFINITY,
            "-inf" => f64::NEG_INFINITY,
            "nan" => f64::NAN,
            o => panic!("not a number: {o}"),
        },
        o => panic!("not a number: {o}"),
    }
}

fn mat<const R: usize, const C: usize>(v: &Value) -> SMatrix<f64, R, C> {
    let a = v.as_array().expect("array");
    assert_eq!(a.len(), R * C);
    SMatrix::from_iterator(a.iter().map(num))
}

fn soft(v: &Value) -> SoftBounds<4> {
    SoftBounds {
        lo: mat(&v["lo"]),
        hi: mat(&v["hi"]),
        l1: mat(&v["l1"]),
        l2: mat(&v["l2"]),
    }
}

fn load(text: &str) -> (OcpQp<4, 1>, Option<OcpSolution<4, 1>>) {
    let j: Value = serde_json::from_str(text).unwrap();
    let q = &j["qp"];
    let stages = q["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| Stage {
            a: mat(&s["a"]),
            b: mat(&s["b"]),
            c: mat(&s["c"]),
            q: mat(&s["q"]),
            s: mat(&s["s"]),
            r: mat(&s["r"]),
            qv: mat(&s["qv"]),
            rv: mat(&s["rv"]),
            u_lo: mat(&s["u_lo"]),
            u_hi: mat(&s["u_hi"]),
            x_lo: mat(&s["x_lo"]),
            x_hi: mat(&s["x_hi"]),
            soft: soft(&s["soft"]),
        })
        .collect();
    let t = &q["terminal"];
    let qp = OcpQp {
        x0: mat(&q["x0"]),
        stages,
        terminal: Terminal {
            q: mat(&t["q"]),
            qv: mat(&t["qv"]),
            x_lo: mat(&t["x_lo"]),
            x_hi: mat(&t["x_hi"]),
            soft: soft(&t["soft"]),
        },
    };
    let warm = j.get("warm").filter(|w| !w.is_null()).map(|w| {
        let list = |key: &str| w[key].as_array().unwrap().clone();
        OcpSolution::<4, 1> {
            x: list("x").iter().map(mat).collect(),
            u: list("u").iter().map(mat).collect(),
            lam: list("lam").iter().map(mat).collect(),
        }
    });
    (qp, warm)
}

const CASES: [(&str, &str); 3] = [
    (
        "soft_l1",
        include_str!("../data/riccati_soft_l1_stall.json"),
    ),
    (
        "soft_l1_l2",
        include_str!("../data/riccati_soft_l1_l2_stall.json"),
    ),
    ("warm", include_str!("../data/riccati_warm_stall.json")),
];

#[test]
fn captured_stalls_solve_and_match_clarabel() {
    for (name, text) in CASES {
        let (qp, warm) = load(text);
        let n = qp.horizon();
        let mut reference = OcpSolution::new(n);
        // A tight reference: these QPs have a nearly flat input direction (R = 2e-4), where
        // a 1e-8 gap still leaves trajectories 1e-6 apart.
        let mut clarabel = ClarabelSolver::new(ClarabelSettings {
            tol: 1e-11,
            ..ClarabelSettings::default()
        })
        .unwrap();
        let ic = clarabel.solve(&qp, None, &mut reference);
        assert_eq!(ic.status, QpStatus::Solved, "{name}: clarabel {ic:?}");
        let mut starts = vec![("cold", None)];
        if let Some(w) = &warm {
            starts.push(("warm", Some(w)));
        }
        for (how, ws) in starts {
            // Default settings: solved, objective and first input as the MPC needs them.
            let mut sol = OcpSolution::new(n);
            let info = RiccatiIpm::<4, 1>::new(n).solve(&qp, ws, &mut sol);
            let d = sol.primal_rel_diff(&reference);
            eprintln!(
                "{name} {how}: {:?} in {} it, obj {:.12e} (clarabel {:.12e}), primal rel diff {d:.2e}",
                info.status, info.iterations, info.objective, ic.objective
            );
            assert_eq!(info.status, QpStatus::Solved, "{name} {how}: {info:?}");
            assert!(
                (info.objective - ic.objective).abs() <= 1e-8 * ic.objective.abs().max(1.0),
                "{name} {how}: objective {} vs {}",
                info.objective,
                ic.objective
            );
            let du0 = (sol.u[0][0] - reference.u[0][0]).abs();
            assert!(du0 < 1e-5, "{name} {how}: u_0 differs by {du0:e}");
            // The whole trajectory to 1e-6: along the nearly flat input direction that needs
            // a total gap below 1e-9 (at 1e-8 the warm capture is 1.9e-6 away).
            let settings = RiccatiSettings::builder().tol(1e-9).build().unwrap();
            let info = RiccatiIpm::<4, 1>::with_settings(n, settings)
                .unwrap()
                .solve(&qp, ws, &mut sol);
            let d = sol.primal_rel_diff(&reference);
            eprintln!(
                "{name} {how} tol 1e-9: {:?} in {} it, primal rel diff {d:.2e}",
                info.status, info.iterations
            );
            assert_eq!(info.status, QpStatus::Solved, "{name} {how}: {info:?}");
            assert!(d < 1e-6, "{name} {how}: primal differs by {d:e}");
        }
    }
}
