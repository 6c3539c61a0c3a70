//! One full tick of the loop (estimate -> supervisor/controller -> safety -> telemetry), with
//! the Kalman filter + LQR and with the EKF + LQR, against a simulated sample. Also the tick
//! including the simulator's own step (what a simulated-time run costs per sample).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use qube_plant::device::QubeIo;
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::Telemetry;
use std::path::Path;
use std::time::Instant;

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

criterion_group!(benches, bench);
criterion_main!(benches);
