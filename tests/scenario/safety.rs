//! The safety layer inside the running loop: a device whose writes start failing trips the
//! host watchdog after 5 ticks and the motor is stopped; a theta trip latches the fault and
//! the motor stays off for the rest of the run.

use qube_plant::device::{DeviceError, QubeIo, RawSample};
use qube_plant::sim::SimDevice;
use qube_runtime::rt::{run, Clock, Engine};
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::Telemetry;
use qube_runtime::{Fault, Mode};
use std::path::Path;
use std::sync::atomic::AtomicBool;

struct Flaky {
    inner: SimDevice,
    fail_from: u64,
    writes: u64,
    stops: u64,
}

impl QubeIo for Flaky {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        self.inner.read()
    }
    fn write(&mut self, v: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        self.writes += 1;
        if self.writes > self.fail_from {
            return Err(DeviceError::Write("bus gone".into()));
        }
        self.inner.write(v, led)
    }
    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        self.inner.set_enable(on)
    }
    fn zero_encoders(&mut self, a: bool, p: bool) -> Result<(), DeviceError> {
        self.inner.zero_encoders(a, p)
    }
    fn safe_stop(&mut self) {
        self.stops += 1;
        self.inner.safe_stop()
    }
    fn name(&self) -> &str {
        "flaky"
    }
    fn true_state(&self) -> Option<[f64; 4]> {
        self.inner.true_state()
    }
}

fn sf(extra: &str) -> ScenarioFile {
    let text = format!(
        "duration_s = 2.0\n[plant.device]\nkind = \"sim\"\n[controller.estimator]\nkind = \"fd\"\n[controller.swingup]\nkind = \"energy\"\n[controller.stabiliser]\nkind = \"lqr\"\n{extra}"
    );
    ScenarioFile::from_str(&text, Path::new("safety.toml")).unwrap()
}

/// The scenario's engine run to its end on `dev` in simulated time.
fn run_simulated(s: &ScenarioFile, dev: &mut impl QubeIo) -> Engine {
    let mut eng = s.build_engine(Telemetry::disabled(), false).unwrap();
    run(
        dev,
        &mut eng,
        s.n_ticks(),
        Clock::Simulated,
        &AtomicBool::new(false),
    )
    .unwrap();
    eng
}

#[test]
fn failing_writes_trip_the_watchdog() {
    let s = sf("");
    let mut dev = Flaky {
        inner: s.build_sim().unwrap(),
        fail_from: 100,
        writes: 0,
        stops: 0,
    };
    let eng = run_simulated(&s, &mut dev);
    let (t, f) = eng.faults()[0];
    assert_eq!(f, Fault::Watchdog);
    // Write 1 is the initial 0 V; the loop's write k+1 fails from tick 99 on, 5 failures later
    // the watchdog trips at tick 104.
    assert!((t - 104.0 * 0.002).abs() < 1e-9, "tripped at {t}");
    assert!(dev.stops >= 1);
    assert_eq!(eng.supervisor.mode(), Mode::Fault);
    assert!(eng
        .trace()
        .iter()
        .filter(|r| r.t > t)
        .all(|r| r.v_applied == 0.0));
}

#[test]
fn theta_trip_latches_and_keeps_the_motor_off() {
    // A tiny trip angle: the swing-up's first kick moves the arm past it.
    let s = sf("[safety]\ntheta_trip_deg = 5.0\n");
    let mut dev = s.build_sim().unwrap();
    let eng = run_simulated(&s, &mut dev);
    assert_eq!(eng.faults().len(), 1, "{:?}", eng.faults());
    let (t, f) = eng.faults()[0];
    assert_eq!(f, Fault::ThetaLimit);
    let after: Vec<_> = eng.trace().iter().filter(|r| r.t >= t).collect();
    assert!(after
        .iter()
        .all(|r| r.v_applied == 0.0 && r.mode == Mode::Fault));
    assert!(!dev.enabled(), "amplifier must be off after the trip");
}
