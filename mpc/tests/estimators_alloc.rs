//! The runtime estimators do not allocate per step (counting global allocator).

use nalgebra::Vector2;
use qube_mpc::design::Designs;
use qube_mpc::estimators::Estimator;
use qube_mpc::spec::DesignSpec;
use qube_plant::{Params, State};

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

fn steps_without_allocating(est: &mut dyn Estimator) -> usize {
    est.reset(&State::new(0.0, 3.0, 0.0, 0.0));
    let before = qube_testkit::thread_allocations();
    let mut acc = 0.0;
    for i in 0..1000 {
        let t = i as f64 * 2e-3;
        let x = est.update(
            &Vector2::new(0.1 * t.sin(), 3.0 + 0.2 * (5.0 * t).cos()),
            0.5 * t.cos(),
        );
        acc += x[3];
    }
    assert!(acc.is_finite());
    qube_testkit::thread_allocations() - before
}

// The count is per thread (qube_testkit), so tests could run in parallel; one test suffices.
#[test]
fn estimator_steps_do_not_allocate() {
    let d = Designs::compute(&Params::default(), &DesignSpec::default()).unwrap();
    let mut fd = d.filtered_derivative();
    let mut lu = d.luenberger_observer();
    let mut kf = d.kalman_observer();
    let mut ekf = d.ekf().unwrap();
    assert_eq!(steps_without_allocating(&mut fd), 0, "filtered derivative");
    assert_eq!(steps_without_allocating(&mut lu), 0, "luenberger");
    assert_eq!(steps_without_allocating(&mut kf), 0, "kalman");
    assert_eq!(steps_without_allocating(&mut ekf), 0, "ekf");
    // Sanity: the counter does count.
    let before = qube_testkit::thread_allocations();
    let v: Vec<u8> = std::iter::repeat_n(1u8, 10).collect();
    assert!(qube_testkit::thread_allocations() > before && v.len() == 10);
}
