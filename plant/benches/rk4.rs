use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector4;
use qube_plant::{integrate, Method, Model, Params};

fn bench_rk4(c: &mut Criterion) {
    let m = Model::new(&Params::default());
    let x = Vector4::new(0.3, 2.2, -1.5, 6.0);
    c.bench_function("rk4_step_2ms", |b| {
        b.iter(|| {
            integrate::step(
                black_box(&m),
                Method::Rk4,
                black_box(&x),
                black_box(3.0),
                2e-3,
            )
        })
    });
    c.bench_function("rk4_step_sens_2ms", |b| {
        b.iter(|| {
            integrate::step_sens(
                black_box(&m),
                Method::Rk4,
                black_box(&x),
                black_box(3.0),
                2e-3,
            )
        })
    });
    // The report's RK2 (Heun), used by the identification and by cheap shooting grids.
    c.bench_function("rk2_step_2ms", |b| {
        b.iter(|| {
            integrate::step(
                black_box(&m),
                Method::Rk2,
                black_box(&x),
                black_box(3.0),
                2e-3,
            )
        })
    });
    c.bench_function("rk2_step_sens_2ms", |b| {
        b.iter(|| {
            integrate::step_sens(
                black_box(&m),
                Method::Rk2,
                black_box(&x),
                black_box(3.0),
                2e-3,
            )
        })
    });
    c.bench_function("rk4_interval_10x2ms_sens", |b| {
        b.iter(|| {
            integrate::steps_sens(
                black_box(&m),
                Method::Rk4,
                black_box(&x),
                black_box(3.0),
                2e-3,
                10,
            )
        })
    });
}

criterion_group!(benches, bench_rk4);
criterion_main!(benches);
