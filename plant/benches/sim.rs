//! Simulator step cost (one sample period Ts = 2 ms, default 4 RK4 substeps) and the linear
//! analysis behind `qube analyze`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use qube_plant::device::QubeIo;
use qube_plant::lti::{LinearModel, Output};
use qube_plant::sim::{FrictionModel, SimConfig, SimDevice, Simulator};
use qube_plant::{Model, Params};

fn bench_sim(c: &mut Criterion) {
    let p = Params::default();
    let mut sim = Simulator::new(&p, &SimConfig::default()).unwrap();
    let mut k = 0u64;
    c.bench_function("sim_step_default_4x_rk4", |b| {
        b.iter(|| {
            k += 1;
            let v = if k % 1000 < 500 { 3.0 } else { -3.0 };
            sim.step(black_box(v))
        })
    });
    let cfg = SimConfig {
        friction: FrictionModel::Coulomb,
        noise_std: [1e-3, 1e-3],
        dropout_prob: 0.01,
        delay_samples: 2,
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    c.bench_function("sim_step_all_effects", |b| {
        b.iter(|| {
            k += 1;
            let v = if k % 1000 < 500 { 3.0 } else { -3.0 };
            sim.step(black_box(v))
        })
    });
    let mut dev = SimDevice::new(Simulator::new(&p, &SimConfig::default()).unwrap());
    dev.set_enable(true).unwrap();
    c.bench_function("sim_device_read_write", |b| {
        b.iter(|| {
            k += 1;
            let s = dev.read().unwrap();
            dev.write(if k % 1000 < 500 { -3.0 } else { 3.0 }, None)
                .unwrap();
            black_box(s)
        })
    });
    let m = Model::new(&p);
    c.bench_function("linear_analysis_down_poles_zeros", |b| {
        b.iter(|| {
            let lm = LinearModel::down(black_box(&m));
            (
                lm.poles().unwrap(),
                lm.zeros(Output::Theta).unwrap(),
                lm.zeros(Output::Alpha).unwrap(),
            )
        })
    });
}

criterion_group!(benches, bench_sim);
criterion_main!(benches);
