//! The simulator's stepping path must not allocate (it is the device inside the real-time
//! loop). A counting global allocator proves it for every effect switched on. Only the
//! allocations of the measuring thread count (the test harness's own threads allocate too).

use qube_plant::device::QubeIo;
use qube_plant::sim::{Disturbance, FrictionModel, SimConfig, SimDevice, Simulator};
use qube_plant::{Params, State};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Const-initialised: reading it never allocates.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn note() {
    if COUNTING.with(|c| c.get()) {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

struct Wind;

impl Disturbance for Wind {
    fn voltage(&mut self, t: f64, _x: &State) -> f64 {
        0.1 * t.sin()
    }
    fn torque(&mut self, _t: f64, x: &State) -> [f64; 2] {
        [1e-5 * x[2], -1e-6 * x[3]]
    }
}

#[test]
fn stepping_does_not_allocate() {
    // The counter itself works: a deliberate allocation on this thread is seen.
    let before = ALLOCS.load(Ordering::SeqCst);
    COUNTING.with(|c| c.set(true));
    let probe: Vec<u8> = std::hint::black_box(Vec::with_capacity(16));
    COUNTING.with(|c| c.set(false));
    drop(probe);
    assert_eq!(ALLOCS.load(Ordering::SeqCst) - before, 1);
    for friction in [
        FrictionModel::None,
        FrictionModel::DeadZone,
        FrictionModel::Coulomb,
    ] {
        let cfg = SimConfig {
            friction,
            noise_std: [1e-3, 1e-3],
            dropout_prob: 0.05,
            delay_samples: 3,
            x0: [0.0, 0.5, 0.0, 0.0],
            ..SimConfig::default()
        };
        let mut sim = Simulator::new(&Params::default(), &cfg).unwrap();
        sim.set_disturbance(Box::new(Wind));
        let mut dev = SimDevice::new(sim);
        dev.set_enable(true).unwrap();
        let before = ALLOCS.load(Ordering::SeqCst);
        COUNTING.with(|c| c.set(true));
        let mut acc = 0i64;
        for k in 0..5000 {
            let s = dev.read().unwrap();
            acc += s.enc0 as i64;
            dev.write(
                if k % 500 < 250 { 3.0 } else { -3.0 },
                Some([0.0, 1.0, 0.0]),
            )
            .unwrap();
            if k == 2500 {
                dev.zero_encoders(true, false).unwrap();
            }
        }
        COUNTING.with(|c| c.set(false));
        let after = ALLOCS.load(Ordering::SeqCst);
        assert_eq!(
            after - before,
            0,
            "{friction:?}: {} allocations",
            after - before
        );
        assert!(acc != 0);
    }
}
