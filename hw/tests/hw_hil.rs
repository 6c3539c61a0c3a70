//! The HIL backend against the emulated HIL library, loaded through the same dynamic-loading
//! path as Quanser's `libhil.so` (`HilConfig::library`). The library is built first by
//! `qube_hw::emu_hil::ensure_built` (`cargo build -p qube-emu-hil`).
//!
//! Each test uses its own board identifier, so the emulator's one-open-only rule does not make
//! parallel tests collide; options ride on the identifier (`?clock=fast` = simulated time).

use qube_hw::hil::{HilBackend, HilConfig, WatchdogStatus};
use qube_hw::safety::{FaultCause, SafeDevice, SafeState, SafetyConfig};
use qube_plant::device::{QubeIo, SignMap};
use std::ffi::{c_char, c_int, c_void, CString};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
struct EmuStats {
    stale_pid: i32,
    stale_ao0: f64,
    stale_enabled: u8,
    first_ao0: f64,
    first_ao0_before_enable: u8,
    ao_writes: u64,
    max_abs_applied_v: f64,
    samples: u64,
    sim_time: f64,
    enabled: u8,
    ao0: f64,
    overflows: i32,
}

fn lib_path() -> PathBuf {
    // The kill test's child gets the path from its parent (no second cargo run).
    if let Some(p) = std::env::var_os("QUBE_HW_CHILD_LIB") {
        return PathBuf::from(p);
    }
    qube_hw::emu_hil::ensure_built().expect("build the emulated HIL library")
}

/// The test-only symbols of the emulator (the same loaded image as the backend's: dlopen of one
/// path returns one handle).
struct Emu {
    lib: libloading::Library,
}

impl Emu {
    fn new() -> Self {
        Self {
            lib: unsafe { libloading::Library::new(lib_path()).unwrap() },
        }
    }
    fn card(&self, ident: &str) -> *mut c_void {
        let f: libloading::Symbol<
            unsafe extern "C" fn(*const c_char, *const c_char) -> *mut c_void,
        > = unsafe { self.lib.get(b"qube_emu_hil_card_by_ident\0").unwrap() };
        let (b, i) = (
            CString::new("qube_servo2_usb").unwrap(),
            CString::new(ident).unwrap(),
        );
        let c = unsafe { f(b.as_ptr(), i.as_ptr()) };
        assert!(!c.is_null(), "no open card {ident}");
        c
    }
    fn stats(&self, ident: &str) -> EmuStats {
        let f: libloading::Symbol<unsafe extern "C" fn(*mut c_void, *mut EmuStats) -> c_int> =
            unsafe { self.lib.get(b"qube_emu_hil_stats\0").unwrap() };
        let mut s = EmuStats::default();
        assert_eq!(unsafe { f(self.card(ident), &mut s) }, 0);
        s
    }
    fn state(&self, ident: &str) -> [f64; 4] {
        let f: libloading::Symbol<unsafe extern "C" fn(*mut c_void, *mut f64) -> c_int> =
            unsafe { self.lib.get(b"qube_emu_hil_state\0").unwrap() };
        let mut x = [0.0; 4];
        assert_eq!(unsafe { f(self.card(ident), x.as_mut_ptr()) }, 0);
        x
    }
    fn inject_amp_fault(&self, ident: &str, on: bool) {
        let f: libloading::Symbol<unsafe extern "C" fn(*mut c_void, c_int, u8) -> c_int> =
            unsafe { self.lib.get(b"qube_emu_hil_inject\0").unwrap() };
        assert_eq!(unsafe { f(self.card(ident), 0, on as u8) }, 0);
    }
}

fn ident(name: &str) -> String {
    format!("{name}-{}", std::process::id())
}

fn cfg(id: &str, opts: &str) -> HilConfig {
    HilConfig {
        identifier: if opts.is_empty() {
            id.to_string()
        } else {
            format!("{id}?{opts}")
        },
        library: Some(lib_path().display().to_string()),
        ..Default::default()
    }
}

#[test]
fn missing_library_lists_every_place_tried() {
    let c = HilConfig {
        library: Some("/nonexistent/libhil.so".into()),
        ..Default::default()
    };
    let e = HilBackend::open(&c, 500.0).err().unwrap().to_string();
    for p in [
        "/nonexistent/libhil.so",
        "libhil.so",
        "/opt/quanser/lib/libhil.so",
        "/opt/quanser/hil_sdk/lib/libhil.so",
    ] {
        assert!(e.contains(p), "{p} missing from: {e}");
    }
    assert!(e.contains("QUANSER_HIL_LIB"), "{e}");
}

#[test]
fn open_read_write_signs_and_close_sequence() {
    let id = ident("rw");
    let emu = Emu::new();
    let mut b = HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
    assert!(b.paces_loop());
    assert_eq!(b.watchdog(), &WatchdogStatus::Supported);
    let st = emu.stats(&id);
    assert_eq!(st.first_ao0, 0.0);
    assert_eq!(st.first_ao0_before_enable, 1);
    assert_eq!(
        st.enabled, 0,
        "open leaves the amplifier off until the fault inputs are checked"
    );
    let s = b.read().unwrap();
    assert_eq!((s.enc0, s.enc1), (0, 0));
    assert!((s.t_hw.unwrap() - 0.002).abs() < 1e-12);
    b.set_enable(true).unwrap();
    for _ in 0..100 {
        b.read().unwrap();
        b.write(3.0, None).unwrap();
    }
    let s = b.read().unwrap();
    assert!(s.enc0 > 0, "+V_raw raises enc0: {}", s.enc0);
    assert!(s.tach0_cps.unwrap() > 0.0);
    assert!(s.current_a.abs() > 0.0);
    assert!(emu.state(&id)[0] < 0.0, "theta = -enc0");
    let m = SignMap::default().to_model(&s);
    assert!((m.theta - emu.state(&id)[0]).abs() < 2.0 * SignMap::default().rad_per_count());
    let st = emu.stats(&id);
    assert!(
        (st.sim_time - 0.204).abs() < 1e-9,
        "fast clock: one period per read ({})",
        st.sim_time
    );
    assert_eq!(st.enabled, 1);
    b.write(40.0, None).unwrap();
    assert_eq!(
        emu.stats(&id).ao0,
        15.0,
        "clamped to the amplifier's +-15 V"
    );
    assert!(b.write(f64::NAN, None).is_err());
    assert_eq!(emu.stats(&id).ao0, 0.0);
    b.safe_stop();
    let st = emu.stats(&id);
    assert_eq!((st.enabled, st.ao0), (0, 0.0));
    drop(b);
    // Closed: the lock is gone, a new open succeeds at once.
    let b = HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
    assert_eq!(
        emu.stats(&id).stale_pid,
        0,
        "a clean close leaves no stale lock"
    );
    drop(b);
}

#[test]
fn board_already_open() {
    let id = ident("busy");
    let a = HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
    let e = HilBackend::open(&cfg(&id, "clock=fast"), 500.0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("-1073") && e.contains("already open"), "{e}");
    drop(a);
    HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
}

#[test]
fn unknown_board_and_bad_config() {
    let mut c = cfg(&ident("bad"), "");
    c.board = "qube_servo9_usb".into();
    assert!(HilBackend::open(&c, 500.0)
        .err()
        .unwrap()
        .to_string()
        .contains("hil.board"));
    assert!(HilBackend::open(&cfg(&ident("bad2"), ""), 0.0).is_err());
}

#[test]
fn read_failure_latches_fault_with_library_text() {
    let id = ident("rdfail");
    let b = HilBackend::open(&cfg(&id, "clock=fast&read_fail_at=50"), 500.0).unwrap();
    let mut d = SafeDevice::new(
        b,
        SafetyConfig {
            host_watchdog: false,
            ..Default::default()
        },
        SignMap::default(),
    )
    .unwrap();
    d.arm().unwrap();
    let mut n = 0;
    let e = loop {
        match d.read() {
            Ok(_) => {
                d.write(-1.0, None).unwrap();
                n += 1;
            }
            Err(e) => break e,
        }
    };
    assert_eq!(
        n, 48,
        "the arm() read plus 48 loop reads succeed; the 50th fails"
    );
    assert!(
        e.to_string()
            .contains("Communication with the board failed"),
        "error text from msg_get_error_messageA: {e}"
    );
    assert_eq!(d.state(), SafeState::Fault);
    let emu = Emu::new();
    let st = emu.stats(&id);
    assert_eq!((st.enabled, st.ao0), (0, 0.0), "motor off");
}

#[test]
fn stall_error_after_three_seconds_and_clear_by_disable() {
    let id = ident("stall");
    // End stops at +-20 deg: the motor stalls against one.
    let mut b = HilBackend::open(&cfg(&id, "clock=fast&end_stop_deg=20"), 500.0).unwrap();
    b.set_enable(true).unwrap();
    let (mut start, mut err, mut prev) = (None, None, false);
    for k in 0..3000 {
        let s = b.read().unwrap();
        if s.stall_detected && !prev {
            start = Some(k);
        }
        prev = s.stall_detected;
        if s.stall_error {
            err = Some(k);
            break;
        }
        b.write(8.0, None).unwrap();
    }
    let dt = (err.expect("stall error") - start.expect("stall detected")) as f64 * 0.002;
    assert!((dt - 3.0).abs() < 0.01, "{dt}");
    // Through the safety layer, a stall error is a Fault.
    drop(b);
    let b = HilBackend::open(&cfg(&id, "clock=fast&end_stop_deg=20"), 500.0).unwrap();
    let c = SafetyConfig {
        host_watchdog: false,
        v_limit: 15.0,
        ..Default::default()
    };
    let mut d = SafeDevice::new(b, c, SignMap::default()).unwrap();
    d.arm().unwrap();
    let mut warned_at = None;
    for k in 0..3000 {
        d.read().unwrap();
        if d.stall_warnings() > 0 && warned_at.is_none() {
            warned_at = Some(k);
        }
        d.write(8.0, None).unwrap();
    }
    assert!(warned_at.is_some(), "stall detected was reported");
    assert_eq!(
        d.state(),
        SafeState::Armed,
        "cutting the command on stall-detected prevents the stall error"
    );
}

#[test]
fn amplifier_fault_is_a_fault() {
    let id = ident("amp");
    let b = HilBackend::open(&cfg(&id, "clock=fast&amp_fault_at=0.5"), 500.0).unwrap();
    let mut d = SafeDevice::new(
        b,
        SafetyConfig {
            host_watchdog: false,
            ..Default::default()
        },
        SignMap::default(),
    )
    .unwrap();
    d.arm().unwrap();
    for _ in 0..400 {
        d.read().unwrap();
        d.write(1.0, None).unwrap();
    }
    assert_eq!(d.state(), SafeState::Fault);
    assert_eq!(d.fault(), Some(&FaultCause::AmpFault));
    // The test-only symbol injects it too.
    let id2 = ident("amp2");
    let b = HilBackend::open(&cfg(&id2, "clock=fast"), 500.0).unwrap();
    let mut d = SafeDevice::new(
        b,
        SafetyConfig {
            host_watchdog: false,
            ..Default::default()
        },
        SignMap::default(),
    )
    .unwrap();
    Emu::new().inject_amp_fault(&id2, true);
    assert!(d.arm().is_err(), "no enable with the fault input asserted");
    assert_eq!(Emu::new().stats(&id2).enabled, 0);
}

#[test]
fn watchdog_unsupported_is_probed_and_logged() {
    let b = HilBackend::open(&cfg(&ident("nowd"), "clock=fast&watchdog=0"), 500.0).unwrap();
    match b.watchdog() {
        WatchdogStatus::Unsupported(why) => assert!(why.contains("-94"), "{why}"),
        s => panic!("{s:?}"),
    }
}

#[test]
fn hardware_clock_paces_and_overflows_count() {
    let id = ident("rt");
    let mut c = cfg(&id, "clock=realtime");
    // 25 samples = 50 ms of slack: a loaded test machine must not overflow in the first phase.
    c.samples_in_buffer = Some(25);
    c.max_overflows = 10;
    let mut b = HilBackend::open(&c, 500.0).unwrap();
    let t0 = Instant::now();
    for _ in 0..50 {
        b.read().unwrap();
    }
    let el = t0.elapsed().as_secs_f64();
    assert!(
        el >= 0.099,
        "50 samples at 500 Hz take 0.1 s, the read blocks: {el}"
    );
    let before = b.overflows();
    // Stall the loop for 200 ms = 100 periods with a 25-sample buffer: ~75 samples lost.
    std::thread::sleep(Duration::from_millis(200));
    let e = b.read().unwrap_err().to_string();
    assert!(
        b.overflows() >= before + 70,
        "{} -> {}",
        before,
        b.overflows()
    );
    assert!(e.contains("samples missed"), "{e}");
}

/// Child side of the kill test: hold the board with 3 V commanded until killed.
#[test]
#[ignore = "run by kill_mid_run_next_open_succeeds_and_motor_commanded_zero as a child process"]
fn child_holds_board() {
    let Ok(id) = std::env::var("QUBE_HW_CHILD_IDENT") else {
        return;
    };
    let mut b = HilBackend::open(&cfg(&id, "clock=realtime"), 500.0).unwrap();
    b.set_enable(true).unwrap();
    loop {
        b.read().unwrap();
        b.write(3.0, None).unwrap();
    }
}

#[test]
fn kill_mid_run_next_open_succeeds_and_motor_commanded_zero() {
    let id = ident("kill");
    let lock = std::env::temp_dir().join(format!("qube-emu-hil-qube_servo2_usb-{id}.lock"));
    let lib = lib_path();
    let child = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "child_holds_board", "--nocapture"])
        .env("QUBE_HW_CHILD_IDENT", &id)
        .env("QUBE_HW_CHILD_LIB", &lib)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill the child whatever happens below (a failed assertion must not leave it running).
    struct Reap(std::process::Child);
    impl Drop for Reap {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = Reap(child);
    // Wait until the child runs with 3 V on an enabled amplifier.
    let t0 = Instant::now();
    loop {
        let s = std::fs::read_to_string(&lock).unwrap_or_default();
        if s.contains("enabled=1") && s.contains("ao0=3.0") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "child never ran: {s:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // While it lives, the board is taken (across processes).
    let e = HilBackend::open(&cfg(&id, "clock=fast"), 500.0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("-1073"), "{e}");
    child.0.kill().unwrap();
    child.0.wait().unwrap();
    assert!(lock.exists(), "killed without hil_close: the lock is stale");
    let b = HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
    let st = Emu::new().stats(&id);
    assert_eq!(st.stale_pid, child.0.id() as i32);
    assert_eq!(st.stale_enabled, 1);
    assert!(
        (st.stale_ao0 - 3.0).abs() < 1e-9,
        "the dead session left 3 V: {}",
        st.stale_ao0
    );
    assert_eq!(st.first_ao0, 0.0, "the new open commanded 0 V");
    assert_eq!(st.first_ao0_before_enable, 1);
    drop(b);
    assert!(!lock.exists());
}

/// LQR balance through `SafeDevice<HilBackend>` over the emulated library (simulated time),
/// from 0.1 rad off upright. K: CARE gain of the upright model, a test fixture.
#[test]
fn lqr_balances_through_emulated_hil() {
    use qube_hw::emu_hil::EmuHilHandle;
    use std::f64::consts::PI;
    const K: [f64; 4] = [-1.1002, 18.5731, -0.3100, 1.4081];
    const TS: f64 = 0.002;
    let id = ident("lqr");
    let c = cfg(&id, "clock=fast");
    let b = HilBackend::open(&c, 1.0 / TS).unwrap();
    let emu = EmuHilHandle::attach(&lib_path(), &c.board, &id).unwrap();
    let sign = SignMap::default();
    let mut d = SafeDevice::new(
        b,
        SafetyConfig {
            host_watchdog: false,
            ..Default::default()
        },
        sign,
    )
    .unwrap();
    // Zeroed hanging at open; now hold the bob near upright.
    emu.set_state([0.0, PI + 0.1, 0.0, 0.0]).unwrap();
    d.arm().unwrap();
    d.set_mode(SafeState::Balance).unwrap();
    let a = 100.0;
    let ddt =
        |u: f64, u0: f64, y0: f64| (2.0 * a * (u - u0) - (a * TS - 2.0) * y0) / (a * TS + 2.0);
    let (mut prev, mut thd, mut ald) = (None::<(f64, f64)>, 0.0, 0.0);
    let (mut max_v, mut late) = (0.0f64, 0.0f64);
    let n = 3000;
    for k in 0..n {
        let m = sign.to_model(&d.read().unwrap());
        if let Some((t0, a0)) = prev {
            thd = ddt(m.theta, t0, thd);
            ald = ddt(m.alpha, a0, ald);
        }
        prev = Some((m.theta, m.alpha));
        let x = [m.theta, m.alpha - PI, thd, ald];
        let u: f64 = -K.iter().zip(x).map(|(k, x)| k * x).sum::<f64>();
        d.write(sign.volts_to_raw(u), None).unwrap();
        max_v = max_v.max(d.last_applied().abs());
        if k > n - 500 {
            late = late.max((emu.state().unwrap()[1] - PI).abs());
        }
    }
    assert_eq!(d.state(), SafeState::Balance, "{:?}", d.fault());
    assert!(late < 0.06, "|alpha - pi| in the last second {late}");
    assert!(max_v > 0.5 && max_v <= 10.0, "{max_v}");
    let st = emu.stats().unwrap();
    assert!(
        (st.sim_time - (n + 1) as f64 * TS).abs() < 1e-6,
        "one period per read: {}",
        st.sim_time
    );
}

/// The HIL watchdog (where the board supports it): started on enable, reloaded each read; a
/// host that stops reading for longer than the timeout finds the board expired (AO0 = 0,
/// DO0 = 0 set by the board itself) and `read` fails.
#[test]
fn hil_watchdog_expires_when_the_loop_stalls() {
    let id = ident("wdexp");
    let mut c = cfg(&id, "clock=realtime");
    // Generous against a loaded test machine; the stall below is 2.5x longer.
    c.watchdog_timeout_s = 0.2;
    let mut b = HilBackend::open(&c, 500.0).unwrap();
    assert_eq!(b.watchdog(), &WatchdogStatus::Supported);
    b.set_enable(true).unwrap();
    for _ in 0..10 {
        b.read().unwrap();
        b.write(2.0, None).unwrap();
    }
    let emu = qube_hw::emu_hil::EmuHilHandle::attach(&lib_path(), &c.board, &id).unwrap();
    assert_eq!(emu.stats().unwrap().enabled, 1);
    std::thread::sleep(Duration::from_millis(500));
    let e = b.read().unwrap_err().to_string();
    assert!(e.contains("watchdog expired"), "{e}");
    let st = emu.stats().unwrap();
    assert_eq!(
        (st.enabled, st.ao0),
        (0, 0.0),
        "the board's expiration states: 0 V, amplifier off"
    );
    // Disable and re-enable clears it (hil_watchdog_clear) and the loop can go on.
    b.set_enable(false).unwrap();
    b.set_enable(true).unwrap();
    b.read().unwrap();
    b.write(1.0, None).unwrap();
    assert_eq!(emu.stats().unwrap().ao0, 1.0);
}
