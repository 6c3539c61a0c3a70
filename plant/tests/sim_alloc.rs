//! The simulator's stepping path must not allocate (it is the device inside the real-time
//! loop). A counting global allocator proves it for every effect switched on. Only the
//! allocations of the measuring thread count (the test harness's own threads allocate too).

use qube_plant::device::QubeIo;
use qube_plant::sim::{Disturbance, FrictionModel, SimConfig, SimDevice, Simulator};
use qube_plant::{Params, State};

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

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
    let before = qube_testkit::thread_allocations();
    let probe: Vec<u8> = std::hint::black_box(Vec::with_capacity(16));
    drop(probe);
    assert_eq!(qube_testkit::thread_allocations() - before, 1);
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
        let before = qube_testkit::thread_allocations();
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
        let after = qube_testkit::thread_allocations();
        assert_eq!(
            after - before,
            0,
            "{friction:?}: {} allocations",
            after - before
        );
        assert!(acc != 0);
    }
}
