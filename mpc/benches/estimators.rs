//! One step of each runtime estimator (the per-tick cost at 500 Hz): EKF (RK4 prediction
//! with exact Jacobian, covariance propagation, two-angle update), current-form linear
//! observer (Luenberger and Kalman share the code), filtered derivative.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector2;
use qube_mpc::design::Designs;
use qube_mpc::estimators::{Ekf, EkfSettings, Estimator};
use qube_mpc::spec::DesignSpec;
use qube_plant::{Params, State};
use std::f64::consts::PI;

/// A measurement sequence of a swinging pendulum, so the EKF works at varied angles.
fn measurements() -> Vec<Vector2<f64>> {
    (0..1000)
        .map(|i| {
            let t = i as f64 * 2e-3;
            Vector2::new(0.2 * (3.0 * t).sin(), PI - 0.5 * (6.0 * t).cos())
        })
        .collect()
}

fn bench_step(c: &mut Criterion, name: &str, est: &mut dyn Estimator) {
    let ys = measurements();
    est.reset(&State::new(0.0, PI - 0.5, 0.0, 0.0));
    let mut i = 0usize;
    c.bench_function(name, |b| {
        b.iter(|| {
            let y = &ys[i % ys.len()];
            i += 1;
            black_box(est.update(black_box(y), black_box(0.3)));
        })
    });
}

fn estimators(c: &mut Criterion) {
    let p = Params::default();
    let d = Designs::compute(&p, &DesignSpec::default()).unwrap();
    let mut ekf = d.ekf().unwrap();
    bench_step(c, "ekf_step_rk4x1", &mut ekf);
    let mut ekf2 = Ekf::new(
        &p,
        EkfSettings {
            substeps: 4,
            ..d.ekf_settings()
        },
    )
    .unwrap();
    bench_step(c, "ekf_step_rk4x4", &mut ekf2);
    bench_step(c, "kalman_step", &mut d.kalman_observer());
    bench_step(c, "luenberger_step", &mut d.luenberger_observer());
    bench_step(c, "filtered_derivative_step", &mut d.filtered_derivative());
}

criterion_group!(benches, estimators);
criterion_main!(benches);
