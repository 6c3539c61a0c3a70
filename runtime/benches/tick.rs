//! One full tick of the loop (estimate -> supervisor/controller -> safety -> telemetry), with
//! the Kalman filter + LQR and with the EKF + LQR, against a simulated sample. Also the tick
//! including the simulator's own step (what a simulated-time run costs per sample).
//!
//! And the LTV-MPC in the loop (EKF + set-point balance MPC, N = 50 x 2 ms, the runtime's
//! default solver chain), its two phases timed apart on the same ticks: `read_to_write` is
//! `Engine::tick` (estimate, MPC feedback = QP solve, safety), what the input waits for;
//! `after_write` is `Engine::after_write` (the MPC's preparation of the next sample). The
//! plant is simulated between ticks (not timed) so every tick is a real balancing tick.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use qube_plant::device::QubeIo;
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::Telemetry;
use std::path::Path;
use std::time::Instant;

mod common;

fn scenario(estimator: &str) -> ScenarioFile {
    let text = format!(
        r#"
duration_s = 1000.0
[plant.device]
kind = "sim"
x0 = [0.0, 3.0368729, 0.0, 0.0]
[controller.estimator]
kind = "{estimator}"
[controller.stabiliser]
kind = "lqr"
[supervisor]
start = "balance"
"#
    );
    ScenarioFile::from_str(&text, Path::new("bench.toml")).unwrap()
}

fn bench(c: &mut Criterion) {
    for est in ["kalman", "ekf"] {
        let sf = scenario(est);
        let mut dev = sf.build_sim().unwrap();
        let mut eng = sf.build_engine(Telemetry::disabled(), false).unwrap();
        // Warm up into balance so the measured tick is the balancing one.
        let mut k = 0u64;
        for _ in 0..1000 {
            let t = Instant::now();
            let raw = dev.read();
            let out = eng.tick(k, raw, None, t, 0, 0);
            let _ = dev.write(out.v_raw, None);
            eng.finish_tick(true, 0, 0, false);
            k += 1;
        }
        let raw = dev.read().unwrap();
        c.bench_function(&format!("tick_{est}_lqr"), |b| {
            b.iter(|| {
                let t = Instant::now();
                let out = eng.tick(k, Ok(black_box(raw)), None, t, 0, 0);
                eng.finish_tick(true, 0, 0, false);
                k += 1;
                black_box(out)
            })
        });
        c.bench_function(&format!("tick_{est}_lqr_with_sim_step"), |b| {
            b.iter(|| {
                let t = Instant::now();
                let raw = dev.read();
                let out = eng.tick(k, raw, None, t, 0, 0);
                let _ = dev.write(out.v_raw, None);
                eng.finish_tick(true, 0, 0, false);
                k += 1;
                black_box(out)
            })
        });
    }
}

fn mpc_scenario() -> ScenarioFile {
    let text = r#"
duration_s = 1000.0
[plant.device]
kind = "sim"
friction = "dead_zone"
x0 = [0.0, 3.0368729, 0.0, 0.0]
[controller.estimator]
kind = "ekf"
[controller.stabiliser]
kind = "lqr"
q = [2.0, 1.0, 0.2, 0.3]
r = 1.0
[controller.balance]
kind = "mpc"
[controller.balance.settings]
horizon = 50
realtime = false
[supervisor]
start = "balance"
[reference]
kind = "square"
amplitude = 0.2617994
offset = 0.2617994
period_s = 4.0
t0 = -3.0
"#;
    ScenarioFile::from_str(text, Path::new("bench_mpc.toml")).unwrap()
}

fn bench_mpc(c: &mut Criterion) {
    let sf = mpc_scenario();
    let (mut dev, mut eng) = common::sim_and_engine(&sf);
    let mut k = 0u64;
    let mut tick = |dev: &mut qube_plant::sim::SimDevice, eng: &mut qube_runtime::rt::Engine| {
        let t = common::tick(dev, eng, k, false);
        k += 1;
        t
    };
    // Into balance (the MPC engages 0.5 s after the catch).
    for _ in 0..1000 {
        tick(&mut dev, &mut eng);
    }
    assert_eq!(
        eng.supervisor.mode(),
        qube_runtime::Mode::Balance,
        "{:?}",
        eng.supervisor.transitions()
    );
    let mut g = c.benchmark_group("tick_ekf_mpc_balance_n50");
    g.bench_function("read_to_write", |b| {
        b.iter_custom(|iters| {
            let mut d = std::time::Duration::ZERO;
            for _ in 0..iters {
                d += tick(&mut dev, &mut eng).read_to_write;
            }
            d
        })
    });
    g.bench_function("after_write", |b| {
        b.iter_custom(|iters| {
            let mut d = std::time::Duration::ZERO;
            for _ in 0..iters {
                d += tick(&mut dev, &mut eng).after_write;
            }
            d
        })
    });
    g.finish();
    assert_eq!(eng.supervisor.mode(), qube_runtime::Mode::Balance);
    assert!(
        eng.supervisor
            .transitions()
            .iter()
            .all(|t| !matches!(t.reason, qube_runtime::Reason::ControllerFailed(_))),
        "the MPC fell back: {:?}",
        eng.supervisor.transitions()
    );
}

criterion_group!(benches, bench, bench_mpc);
criterion_main!(benches);
