//! The runtime estimators do not allocate per step (counting global allocator).

use nalgebra::Vector2;
use qube_mpc::design::Designs;
use qube_mpc::estimators::Estimator;
use qube_mpc::spec::DesignSpec;
use qube_plant::{Params, State};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn steps_without_allocating(est: &mut dyn Estimator) -> usize {
    est.reset(&State::new(0.0, 3.0, 0.0, 0.0));
    let before = ALLOCS.load(Ordering::SeqCst);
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
    ALLOCS.load(Ordering::SeqCst) - before
}

// One test only: the counter is global and tests run on parallel threads.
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
    let before = ALLOCS.load(Ordering::SeqCst);
    let v: Vec<u8> = std::iter::repeat_n(1u8, 10).collect();
    assert!(ALLOCS.load(Ordering::SeqCst) > before && v.len() == 10);
}
