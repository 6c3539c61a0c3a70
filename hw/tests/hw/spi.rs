//! The SPI backend against the emulated SPI peer: start-up frames, ID checks, signs, both
//! latency options, and a closed-loop LQR balance through the safety layer.

use qube_hw::safety::{SafeDevice, SafeState, SafetyConfig};
use qube_hw::spi::emu::{EmuSpiPeer, PeerClock, PeerHandle};
use qube_hw::spi::{SpiBackend, SpiLatency};
use qube_plant::device::{QubeIo, SignMap};
use std::f64::consts::PI;

const TS: f64 = 0.002;

fn open(latency: SpiLatency) -> (SpiBackend<EmuSpiPeer>, PeerHandle) {
    let (peer, h) = EmuSpiPeer::new(EmuSpiPeer::default_config(), PeerClock::Stepped { dt: TS });
    (SpiBackend::open(peer, latency).unwrap(), h)
}

#[test]
fn open_probes_id_then_reset_frame() {
    let (b, h) = open(SpiLatency::OneFrame);
    let log = h.log();
    assert_eq!(log.id_probes, 1);
    assert_eq!(
        log.probe_bytes, 2,
        "the data sheet's mode-0 probe: 2 bytes, then chip select may go high"
    );
    assert_eq!(log.reset_frames, 1);
    assert_eq!(log.last_motor_word, 0x0000, "amplifier off after reset");
    assert_eq!(log.led, [999, 0, 0], "red LED");
    assert_eq!(b.frames(), 3);
    assert!(!h.plant().enabled());
}

#[test]
fn bad_device_id_fails_open_and_reads() {
    let (peer, h) = EmuSpiPeer::new(EmuSpiPeer::default_config(), PeerClock::Stepped { dt: TS });
    h.set_bad_id(Some(0xFFFF));
    let e = SpiBackend::open(peer, SpiLatency::OneFrame).err().unwrap();
    assert!(e.to_string().contains("777"), "{e}");
    // ID checked on every frame, not only at start-up.
    let (mut b, h) = open(SpiLatency::OneFrame);
    b.read().unwrap();
    h.set_bad_id(Some(0));
    let e = b.read().unwrap_err();
    assert!(e.to_string().contains("expected 777"), "{e}");
}

#[test]
fn enable_bit_duty_and_signs() {
    let (mut b, h) = open(SpiLatency::ReadThenWrite);
    b.set_enable(true).unwrap();
    assert_eq!(h.log().last_motor_word, 0x8000, "enabled with 0 duty");
    b.write(12.0, None).unwrap();
    assert_eq!(
        h.log().last_motor_word,
        0x81F4,
        "12 V = +500 = 0x81F4 with the enable bit"
    );
    assert!((h.plant().applied_voltage() - 12.0).abs() < 1e-12);
    b.write(2.0, Some([0.0, 1.0, 0.0])).unwrap();
    assert_eq!(h.log().led, [0, 999, 0]);
    for _ in 0..100 {
        b.read().unwrap();
        b.write(2.0, None).unwrap();
    }
    let s = b.read().unwrap();
    assert!(s.enc0 > 0, "+V_raw raises encoder 0: {}", s.enc0);
    assert!(s.tach0_cps.unwrap() > 0.0);
    assert!(h.plant().state()[0] < 0.0, "and theta (= -enc0) falls");
    b.safe_stop();
    assert_eq!(h.log().last_motor_word, 0x0000);
    assert!(!h.plant().enabled());
}

/// The tick at which the encoder first moves after a step command at tick 0.
fn first_motion(latency: SpiLatency) -> usize {
    let (mut b, _h) = open(latency);
    b.set_enable(true).unwrap();
    for k in 0..20 {
        let s = b.read().unwrap();
        if s.enc0 != 0 {
            return k;
        }
        b.write(15.0, None).unwrap();
    }
    panic!("no motion");
}

#[test]
fn latency_options_differ_by_one_sample() {
    let one = first_motion(SpiLatency::OneFrame);
    let two = first_motion(SpiLatency::ReadThenWrite);
    assert_eq!(
        one,
        two + 1,
        "one frame per tick delays the command by one period ({one} vs {two})"
    );
}

#[test]
fn zero_encoders_presets_both() {
    let (mut b, h) = open(SpiLatency::OneFrame);
    h.plant().set_state([0.5, 0.3, 0.0, 0.0]);
    let s = b.read().unwrap();
    assert_ne!((s.enc0, s.enc1), (0, 0));
    b.zero_encoders(true, false).unwrap();
    let s = b.read().unwrap();
    assert_eq!(s.enc0, 0);
    assert_ne!(s.enc1, 0);
    b.zero_encoders(false, true).unwrap();
    assert_eq!(b.read().unwrap().enc1, 0);
}

#[test]
fn stall_and_fault_bits_reach_the_sample() {
    let (mut b, h) = open(SpiLatency::ReadThenWrite);
    h.plant().set_amp_fault(true);
    assert!(b.read().unwrap().amp_fault);
    h.plant().set_amp_fault(false);
    b.set_enable(true).unwrap();
    // Drive into the 137 deg end stop and hold 8 V: stall detected, then stall error after ~3 s.
    // `det` = the start of the last uninterrupted stall (the swinging pendulum can nudge the
    // arm off the stop after impact, which restarts the 3 s).
    let (mut det, mut err, mut prev) = (None, None, false);
    for k in 0..2500 {
        let s = b.read().unwrap();
        if s.stall_detected && !prev {
            det = Some(k);
        }
        prev = s.stall_detected;
        if s.stall_error {
            err = Some(k);
            break;
        }
        b.write(8.0, None).unwrap();
    }
    let (det, err) = (det.unwrap(), err.unwrap());
    let dt = (err - det) as f64 * TS;
    assert!(
        (dt - 3.0).abs() < 0.01,
        "stall error {dt} s after stall detected"
    );
    assert_eq!(
        h.plant().applied_voltage(),
        0.0,
        "the QUBE disabled its amplifier"
    );
    // Disable then re-enable clears it.
    b.set_enable(false).unwrap();
    b.set_enable(true).unwrap();
    assert!(!b.read().unwrap().stall_error);
}

/// LQR balance through `SafeDevice<SpiBackend<EmuSpiPeer>>` from 0.1 rad off upright.
/// K is the CARE gain of the upright model (Q = diag(1/45, 0.5, 0.01, 1/3), R = 1), a fixture.
fn balance(latency: SpiLatency) {
    const K: [f64; 4] = [-1.1002, 18.5731, -0.3100, 1.4081];
    let (b, h) = open(latency);
    let sign = SignMap::default();
    let cfg = SafetyConfig {
        host_watchdog: false,
        ..Default::default()
    };
    let mut d = SafeDevice::new(b, cfg, sign).unwrap();
    // Encoders were zeroed hanging (reset frame); now hold the pendulum near upright.
    h.plant().set_state([0.0, PI + 0.1, 0.0, 0.0]);
    d.arm().unwrap();
    d.set_mode(SafeState::Balance).unwrap();
    // Velocities: Tustin form of A s/(s + A) (PAL's ddt filter), A = 100 rad/s.
    let a = 100.0;
    let ddt =
        |u: f64, u0: f64, y0: f64| (2.0 * a * (u - u0) - (a * TS - 2.0) * y0) / (a * TS + 2.0);
    let (mut th0, mut al0, mut thd, mut ald) = (None::<f64>, None::<f64>, 0.0, 0.0);
    let (mut max_v, mut max_th, mut max_err_late) = (0.0f64, 0.0f64, 0.0f64);
    let n = (6.0 / TS) as usize;
    for k in 0..n {
        let s = d.read().unwrap();
        let m = sign.to_model(&s);
        if let (Some(t0), Some(a0)) = (th0, al0) {
            thd = ddt(m.theta, t0, thd);
            ald = ddt(m.alpha, a0, ald);
        }
        th0 = Some(m.theta);
        al0 = Some(m.alpha);
        let x = [m.theta, m.alpha - PI, thd, ald];
        let u: f64 = -K.iter().zip(x).map(|(k, x)| k * x).sum::<f64>();
        d.write(sign.volts_to_raw(u), None).unwrap();
        max_v = max_v.max(d.last_applied().abs());
        let t = h.plant().state();
        max_th = max_th.max(t[0].abs());
        if k > n - 500 {
            max_err_late = max_err_late.max((t[1] - PI).abs());
        }
    }
    assert_eq!(d.state(), SafeState::Balance, "{:?}", d.fault());
    // Static friction and 2048-count quantisation leave a small limit cycle (~2 deg).
    assert!(
        max_err_late < 0.06,
        "|alpha - pi| in the last second: {max_err_late}"
    );
    assert!(
        max_th < 1.0,
        "max |theta| {max_th} (the 120 deg trip would have faulted)"
    );
    assert!(max_v <= 10.0 && max_v > 0.5, "max |V| {max_v}");
    eprintln!("{latency:?}: late |alpha - pi| {max_err_late:.4} rad, max |theta| {max_th:.3} rad, max |V| {max_v:.2} V");
}

#[test]
fn lqr_balances_through_spi_one_frame() {
    balance(SpiLatency::OneFrame);
}

#[test]
fn lqr_balances_through_spi_read_then_write() {
    balance(SpiLatency::ReadThenWrite);
}

#[test]
fn host_watchdog_over_spi_cuts_the_motor_word() {
    let (b, h) = open(SpiLatency::ReadThenWrite);
    let mut d = SafeDevice::new(b, SafetyConfig::default(), SignMap::default()).unwrap();
    d.arm().unwrap();
    d.write(3.0, None).unwrap();
    assert_eq!(h.log().last_motor_word & 0x8000, 0x8000);
    std::thread::sleep(std::time::Duration::from_millis(60));
    assert_eq!(
        h.log().last_motor_word,
        0x0000,
        "watchdog sent amplifier-off"
    );
    assert!(!h.plant().enabled());
    let _ = d.read();
    assert_eq!(d.state(), SafeState::Fault);
}

/// The peer answers the data sheet's 2-byte mode-0 probe with the device ID 777 (0x0309) and
/// refuses transfers that are neither the probe nor a 17-byte frame.
#[test]
fn peer_answers_the_two_byte_id_probe() {
    use qube_hw::spi::{codec, SpiTransport};
    let (mut peer, h) =
        EmuSpiPeer::new(EmuSpiPeer::default_config(), PeerClock::Stepped { dt: TS });
    let mut rx = [0u8; 2];
    peer.transfer(&codec::ID_PROBE, &mut rx).unwrap();
    assert_eq!(rx, [0x03, 0x09]);
    assert_eq!(codec::reply_id(&rx), 777);
    assert_eq!((h.log().id_probes, h.log().probe_bytes), (1, 2));
    let mut rx5 = [0u8; 5];
    assert!(peer.transfer(&[0u8; 5], &mut rx5).is_err());
    let mut rx2 = [0u8; 2];
    assert!(
        peer.transfer(&[0x01, 0x00], &mut rx2).is_err(),
        "2 bytes in mode 1 are no probe"
    );
}
