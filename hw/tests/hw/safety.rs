//! Every rule of the driver's safety state machine, each triggered against a scripted device.

use qube_hw::safety::{FaultCause, SafeDevice, SafeState, SafetyConfig};
use qube_plant::device::{DeviceError, QubeIo, RawSample, SignMap};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Debug, Clone, PartialEq)]
enum Op {
    Write(f64, Option<[f32; 3]>),
    Enable(bool),
    Zero(bool, bool),
    SafeStop,
    Read,
}

#[derive(Default)]
struct Mock {
    sample: RawSample,
    /// Encoder-0 values to play back, one per read (then `sample.enc0` stays).
    enc0_script: Vec<i32>,
    fail_read: bool,
    ops: Vec<Op>,
    enabled: bool,
    v: f64,
}

#[derive(Clone, Default)]
struct Dev(Arc<Mutex<Mock>>);

impl Dev {
    fn m(&self) -> std::sync::MutexGuard<'_, Mock> {
        self.0.lock().unwrap()
    }
}

impl QubeIo for Dev {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        let mut m = self.m();
        m.ops.push(Op::Read);
        if m.fail_read {
            return Err(DeviceError::Read("link lost".into()));
        }
        if !m.enc0_script.is_empty() {
            m.sample.enc0 = m.enc0_script.remove(0);
        }
        Ok(m.sample)
    }
    fn write(&mut self, v: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        let mut m = self.m();
        m.v = v;
        m.ops.push(Op::Write(v, led));
        Ok(())
    }
    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        let mut m = self.m();
        m.enabled = on;
        m.ops.push(Op::Enable(on));
        Ok(())
    }
    fn zero_encoders(&mut self, a: bool, p: bool) -> Result<(), DeviceError> {
        self.m().ops.push(Op::Zero(a, p));
        Ok(())
    }
    fn safe_stop(&mut self) {
        let mut m = self.m();
        m.v = 0.0;
        m.enabled = false;
        m.ops.push(Op::SafeStop);
    }
    fn name(&self) -> &str {
        "mock"
    }
}

fn cfg() -> SafetyConfig {
    // The watchdog is tested on its own; elsewhere a slow CI machine must not trip it.
    SafetyConfig {
        host_watchdog: false,
        stable_window_s: 0.02,
        ..Default::default()
    }
}

fn armed(c: SafetyConfig) -> (SafeDevice<Dev>, Dev) {
    let d = Dev::default();
    let mut s = SafeDevice::new(d.clone(), c, SignMap::default()).unwrap();
    s.arm().unwrap();
    assert_eq!(s.state(), SafeState::Armed);
    (s, d)
}

#[test]
fn config_validation_never_above_15v() {
    for bad in [0.0, -1.0, 15.01, 24.0, f64::NAN] {
        let c = SafetyConfig { vsat: bad, ..cfg() };
        assert!(c.validate().is_err(), "{bad}");
        assert!(SafeDevice::new(Dev::default(), c, SignMap::default()).is_err());
    }
    assert!(SafetyConfig {
        vsat: 15.0,
        ..cfg()
    }
    .validate()
    .is_ok());
    assert!(SafetyConfig {
        theta_trip_deg: 0.0,
        ..cfg()
    }
    .validate()
    .is_err());
    assert!(SafetyConfig {
        watchdog_ticks: 0,
        ..cfg()
    }
    .validate()
    .is_err());
    assert!(SafetyConfig::default().validate().is_ok());
    let e = SafetyConfig {
        vsat: 20.0,
        ..cfg()
    }
    .validate()
    .unwrap_err();
    assert_eq!(e.key, "safety.vsat", "{e}");
}

#[test]
fn starts_disabled_with_zero_volts_and_red_led() {
    let d = Dev::default();
    let s = SafeDevice::new(d.clone(), cfg(), SignMap::default()).unwrap();
    assert_eq!(s.state(), SafeState::Disabled);
    let ops = d.m().ops.clone();
    assert_eq!(ops[0], Op::Write(0.0, Some([1.0, 0.0, 0.0])));
    assert_eq!(ops[1], Op::Enable(false));
}

#[test]
fn enable_only_after_zero_volts_and_clear_faults() {
    let (_s, d) = armed(cfg());
    let ops = d.m().ops.clone();
    let en = ops.iter().position(|o| *o == Op::Enable(true)).unwrap();
    let last_write_before = ops[..en].iter().rev().find_map(|o| {
        if let Op::Write(v, _) = o {
            Some(*v)
        } else {
            None
        }
    });
    assert_eq!(last_write_before, Some(0.0));
    assert!(
        ops[..en].contains(&Op::Read),
        "the fault inputs are read before enabling"
    );

    for (field, cause) in [
        ("amp", FaultCause::AmpFault),
        ("stall", FaultCause::StallError),
    ] {
        let d = Dev::default();
        if field == "amp" {
            d.m().sample.amp_fault = true;
        } else {
            d.m().sample.stall_error = true;
        }
        let mut s = SafeDevice::new(d.clone(), cfg(), SignMap::default()).unwrap();
        assert!(s.arm().is_err());
        assert_eq!(s.state(), SafeState::Fault);
        assert_eq!(s.fault(), Some(&cause));
        assert!(!d.m().enabled);
        assert!(!d.m().ops.contains(&Op::Enable(true)));
    }
}

#[test]
fn voltage_clamp_default_and_configured() {
    let (mut s, d) = armed(cfg());
    s.write(14.0, None).unwrap();
    assert_eq!(d.m().v, 10.0);
    s.write(-30.0, None).unwrap();
    assert_eq!(d.m().v, -10.0);
    s.write(3.5, None).unwrap();
    assert_eq!(d.m().v, 3.5);
    let (mut s, d) = armed(SafetyConfig { vsat: 5.0, ..cfg() });
    s.write(7.0, None).unwrap();
    assert_eq!(d.m().v, 5.0);
    assert_eq!(s.last_applied(), 5.0);
}

#[test]
fn disabled_states_send_zero() {
    let d = Dev::default();
    let mut s = SafeDevice::new(d.clone(), cfg(), SignMap::default()).unwrap();
    s.write(4.0, None).unwrap();
    assert_eq!(d.m().v, 0.0);
    assert!(
        s.set_mode(SafeState::Balance).is_err(),
        "no controller modes before arming"
    );
}

#[test]
fn non_finite_command_zero_volts_and_fault() {
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let (mut s, d) = armed(cfg());
        s.write(2.0, None).unwrap();
        assert!(s.write(bad, None).is_err());
        assert_eq!(d.m().v, 0.0);
        assert!(!d.m().enabled);
        assert_eq!(s.state(), SafeState::Fault);
        assert!(matches!(s.fault(), Some(FaultCause::NonFiniteCommand(_))));
    }
}

#[test]
fn arm_travel_trip() {
    let sign = SignMap::default();
    let counts = |deg: f64| (deg.to_radians() / sign.rad_per_count()).round() as i32;
    let (mut s, d) = armed(cfg());
    // theta = -enc0: +119 deg is fine, then -121 deg (enc0 = +121 deg of counts) trips.
    d.m().sample.enc0 = -counts(119.0);
    s.read().unwrap();
    s.write(3.0, None).unwrap();
    assert_eq!(s.state(), SafeState::Armed);
    assert_eq!(d.m().v, 3.0);
    d.m().sample.enc0 = counts(121.0);
    s.read().unwrap();
    assert_eq!(s.state(), SafeState::Fault);
    match s.fault() {
        Some(FaultCause::ArmTravel {
            theta_deg,
            limit_deg,
        }) => {
            assert!((theta_deg + 121.0).abs() < 0.2, "{theta_deg}");
            assert_eq!(*limit_deg, 120.0);
        }
        f => panic!("{f:?}"),
    }
    assert_eq!(d.m().v, 0.0);
    assert!(!d.m().enabled);
    s.write(3.0, None).unwrap();
    assert_eq!(d.m().v, 0.0, "no command passes in Fault");
}

#[test]
fn stall_detected_cuts_command_and_warns() {
    let (mut s, d) = armed(cfg());
    d.m().sample.stall_detected = true;
    s.read().unwrap();
    s.write(6.0, None).unwrap();
    assert_eq!(d.m().v, 0.0);
    assert_eq!(s.stall_warnings(), 1);
    assert_eq!(
        s.state(),
        SafeState::Armed,
        "a stall warning is not a fault"
    );
    s.read().unwrap();
    assert_eq!(s.stall_warnings(), 1, "one warning per rising edge");
    d.m().sample.stall_detected = false;
    s.read().unwrap();
    s.write(6.0, None).unwrap();
    assert_eq!(d.m().v, 6.0);
}

#[test]
fn stall_error_and_amp_fault_latch_fault() {
    for amp in [false, true] {
        let (mut s, d) = armed(cfg());
        s.write(4.0, None).unwrap();
        if amp {
            d.m().sample.amp_fault = true;
        } else {
            d.m().sample.stall_error = true;
        }
        s.read().unwrap();
        assert_eq!(s.state(), SafeState::Fault);
        assert_eq!(
            s.fault(),
            Some(&if amp {
                FaultCause::AmpFault
            } else {
                FaultCause::StallError
            })
        );
        assert_eq!(d.m().v, 0.0);
        assert!(!d.m().enabled);
    }
}

#[test]
fn read_error_is_a_fault() {
    let (mut s, d) = armed(cfg());
    d.m().fail_read = true;
    assert!(s.read().is_err());
    assert_eq!(s.state(), SafeState::Fault);
    assert!(matches!(s.fault(), Some(FaultCause::Device(m)) if m.contains("link lost")));
    assert!(!d.m().enabled);
}

#[test]
fn fault_latches_until_reset() {
    let (mut s, d) = armed(cfg());
    d.m().sample.amp_fault = true;
    s.read().unwrap();
    assert_eq!(s.state(), SafeState::Fault);
    d.m().sample.amp_fault = false;
    s.read().unwrap();
    assert_eq!(
        s.state(),
        SafeState::Fault,
        "clear inputs do not clear the latch"
    );
    let e = s.arm().unwrap_err();
    assert!(e.to_string().contains("reset"), "{e}");
    assert!(s.set_mode(SafeState::Balance).is_err());
    s.write(5.0, None).unwrap();
    assert_eq!(d.m().v, 0.0);
    s.reset().unwrap();
    assert_eq!(s.state(), SafeState::Disabled);
    assert!(s.fault().is_none());
    s.arm().unwrap();
    s.write(5.0, None).unwrap();
    assert_eq!(d.m().v, 5.0);
}

#[test]
fn led_colours_and_fault_blink() {
    let (mut s, d) = armed(cfg());
    let led = |d: &Dev| match d.m().ops.iter().rev().find(|o| matches!(o, Op::Write(..))) {
        Some(Op::Write(_, l)) => l.unwrap(),
        _ => panic!(),
    };
    s.write(0.0, Some([0.3, 0.3, 0.3])).unwrap();
    assert_eq!(
        led(&d),
        [1.0, 0.5, 0.0],
        "Armed = amber, whatever the caller asks"
    );
    s.set_mode(SafeState::SwingUp).unwrap();
    s.write(0.0, None).unwrap();
    assert_eq!(led(&d), [0.0, 0.0, 1.0]);
    s.set_mode(SafeState::Balance).unwrap();
    s.write(0.0, None).unwrap();
    assert_eq!(led(&d), [0.0, 1.0, 0.0]);
    d.m().sample.amp_fault = true;
    s.read().unwrap();
    d.m().sample.amp_fault = false;
    // 2 Hz blink at 2 ms ticks: 125 ticks on, 125 off.
    let mut pattern = Vec::new();
    for _ in 0..500 {
        s.read().unwrap();
        s.write(1.0, None).unwrap();
        pattern.push(led(&d)[0]);
    }
    assert!(pattern.iter().all(|&r| r == 1.0 || r == 0.0));
    // Runs between edges are exactly 0.25 s = 125 ticks (2 Hz: 0.25 s on, 0.25 s off).
    let edges: Vec<usize> = pattern
        .windows(2)
        .enumerate()
        .filter(|(_, w)| w[0] != w[1])
        .map(|(i, _)| i)
        .collect();
    assert!((3..=4).contains(&edges.len()), "{edges:?}");
    for w in edges.windows(2) {
        assert_eq!(w[1] - w[0], 125, "{edges:?}");
    }
    let on = pattern.iter().filter(|&&r| r == 1.0).count();
    assert!((245..=255).contains(&on), "{on}");
}

#[test]
fn host_watchdog_stops_the_motor() {
    let c = SafetyConfig {
        host_watchdog: true,
        ..cfg()
    };
    let (mut s, d) = armed(c);
    s.write(3.0, None).unwrap();
    assert_eq!(d.m().v, 3.0);
    // No write for 50 ms >> 5 ticks x 2 ms.
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(d.m().v, 0.0, "the watchdog thread ran safe_stop");
    assert!(!d.m().enabled);
    assert!(d.m().ops.contains(&Op::SafeStop));
    s.write(3.0, None).unwrap();
    assert_eq!(s.state(), SafeState::Fault);
    assert!(matches!(s.fault(), Some(FaultCause::Watchdog(ms)) if (*ms - 10.0).abs() < 1e-9));
    assert_eq!(d.m().v, 0.0);
}

#[test]
fn host_watchdog_quiet_while_disabled() {
    let c = SafetyConfig {
        host_watchdog: true,
        ..cfg()
    };
    let d = Dev::default();
    let mut s = SafeDevice::new(d.clone(), c, SignMap::default()).unwrap();
    std::thread::sleep(Duration::from_millis(40));
    assert!(!d.m().ops.contains(&Op::SafeStop));
    s.write(0.0, None).unwrap();
    assert_eq!(s.state(), SafeState::Disabled);
}

#[test]
fn encoders_must_be_still_before_zeroing() {
    // 0.02 s window at 2 ms = 10 samples.
    let d = Dev::default();
    d.m().enc0_script = vec![0, 1, 0, 1, 2, 1, 0, 0, 1, 0];
    let mut s = SafeDevice::new(d.clone(), cfg(), SignMap::default()).unwrap();
    let e = s.calibrate().unwrap_err();
    assert!(e.to_string().contains("not still"), "{e}");
    assert!(!d.m().ops.iter().any(|o| matches!(o, Op::Zero(..))));
    assert_eq!(s.state(), SafeState::Disabled);
    // Within 1 count: zeroed.
    d.m().enc0_script = vec![5, 5, 6, 5, 5, 6, 6, 5, 5, 5];
    let cal = s.calibrate().unwrap();
    assert_eq!(cal.arm_spread, 1);
    assert_eq!(cal.samples, 10);
    assert!(d.m().ops.contains(&Op::Zero(true, true)));
    assert!(
        d.m().ops.contains(&Op::Write(0.0, Some([1.0, 1.0, 1.0]))),
        "white LED while calibrating"
    );
    // Not while enabled.
    s.arm().unwrap();
    assert!(s.calibrate().is_err());
    assert!(s.zero_encoders(true, true).is_err());
}

#[test]
fn safe_stop_and_disarm() {
    let (mut s, d) = armed(cfg());
    s.write(2.0, None).unwrap();
    s.safe_stop();
    s.safe_stop();
    assert_eq!(s.state(), SafeState::Disabled);
    assert_eq!(d.m().v, 0.0);
    s.arm().unwrap();
    s.disarm().unwrap();
    assert_eq!(s.state(), SafeState::Disabled);
    assert!(!d.m().enabled);
}

/// Raw tachometer counts/s and encoder counts of an arm at model angle `theta` moving at
/// `omega` (the default sign map: theta = -enc0, tach has enc0's sign).
fn raw_arm(theta: f64, omega: f64) -> (i32, f64) {
    let k = SignMap::default().rad_per_count();
    ((-theta / k).round() as i32, -omega / k)
}

#[test]
fn frozen_arm_encoder_trips_on_tachometer_disagreement() {
    let (mut s, d) = armed(cfg());
    // The arm turns at 5 rad/s by the tachometer while the encoder stays at 0.
    let (_, tach) = raw_arm(0.0, 5.0);
    d.m().sample.tach0_cps = Some(tach);
    let mut ticks = 0;
    while s.state() != SafeState::Fault && ticks < 1000 {
        s.read().unwrap();
        s.write(4.0, None).unwrap();
        ticks += 1;
    }
    // 30 deg at 5 rad/s is 0.105 s = 53 ticks (the 0.5 s leak adds a few).
    assert!((50..=60).contains(&ticks), "tripped after {ticks} ticks");
    match s.fault() {
        Some(FaultCause::EncoderTachMismatch {
            disagreement_deg,
            limit_deg,
        }) => {
            assert!(*disagreement_deg > 30.0 && *disagreement_deg < 32.0);
            assert_eq!(*limit_deg, 30.0);
        }
        f => panic!("{f:?}"),
    }
    assert_eq!(d.m().v, 0.0);
    assert!(!d.m().enabled);
}

#[test]
fn consistent_encoder_and_tachometer_never_trip() {
    let (mut s, d) = armed(cfg());
    // A 110 deg, 1.5 Hz arm swing for 3 s: encoder quantised, tachometer exact.
    let (amp, w) = (110f64.to_radians(), 1.5 * std::f64::consts::TAU);
    for i in 0..1500 {
        let t = i as f64 * 0.002;
        let (enc, tach) = raw_arm(amp * (w * t).sin(), amp * w * (w * t).cos());
        {
            let mut m = d.m();
            m.sample.enc0 = enc;
            m.sample.tach0_cps = Some(tach);
        }
        s.read().unwrap();
        s.write(1.0, None).unwrap();
        assert_eq!(s.state(), SafeState::Armed, "tick {i}: {:?}", s.fault());
    }
}

#[test]
fn tachometer_check_off_or_without_tachometer() {
    let (_, tach) = raw_arm(0.0, 5.0);
    let off = SafetyConfig {
        tach_check_deg: 0.0,
        ..cfg()
    };
    let (mut s, d) = armed(off);
    d.m().sample.tach0_cps = Some(tach);
    for _ in 0..500 {
        s.read().unwrap();
    }
    assert_eq!(s.state(), SafeState::Armed);
    // A device without a tachometer (None) is not checked.
    let (mut s, d) = armed(cfg());
    d.m().sample.tach0_cps = None;
    for _ in 0..500 {
        s.read().unwrap();
    }
    assert_eq!(s.state(), SafeState::Armed);
    let bad = SafetyConfig {
        tach_check_deg: -1.0,
        ..cfg()
    };
    let e = SafeDevice::new(Dev::default(), bad, SignMap::default())
        .err()
        .unwrap();
    assert!(e.to_string().contains("safety.tach_check_deg"), "{e}");
}
