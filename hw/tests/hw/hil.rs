//! The HIL backend against the emulated HIL library, loaded through the same dynamic-loading
//! path as Quanser's `libhil.so` (`HilConfig::library`). The library is built first by
//! `qube_hw::emu_hil::ensure_built` (`cargo build -p qube-emu-hil`).
//!
//! Each test uses its own board identifier, so the emulator's one-open-only rule does not make
//! parallel tests collide; options ride on the identifier (`?clock=fast` = simulated time).

use qube_hw::emu_hil::EmuStats;
use qube_hw::hil::ffi::{buffer_mode, qerr, HilLib};
use qube_hw::hil::{DigitalExpiration, HilBackend, HilConfig, WatchdogStatus};
use qube_hw::safety::{FaultCause, SafeDevice, SafeState, SafetyConfig};
use qube_plant::device::{QubeIo, SignMap};
use std::ffi::{c_char, c_int, c_void, CString};
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
        self.card_on("qube_servo2_usb", ident)
    }
    fn card_on(&self, board: &str, ident: &str) -> *mut c_void {
        let f: libloading::Symbol<
            unsafe extern "C" fn(*const c_char, *const c_char) -> *mut c_void,
        > = unsafe { self.lib.get(b"qube_emu_hil_card_by_ident\0").unwrap() };
        let (b, i) = (CString::new(board).unwrap(), CString::new(ident).unwrap());
        let c = unsafe { f(b.as_ptr(), i.as_ptr()) };
        assert!(!c.is_null(), "no open card {ident}");
        c
    }
    fn stats(&self, ident: &str) -> EmuStats {
        self.stats_on("qube_servo2_usb", ident)
    }
    fn stats_on(&self, board: &str, ident: &str) -> EmuStats {
        let f: libloading::Symbol<unsafe extern "C" fn(*mut c_void, *mut EmuStats) -> c_int> =
            unsafe { self.lib.get(b"qube_emu_hil_stats\0").unwrap() };
        let mut s = EmuStats::default();
        assert_eq!(unsafe { f(self.card_on(board, ident), &mut s) }, 0);
        s
    }
    /// The card-specific options the card received (one call per line).
    fn card_options(&self, board: &str, ident: &str) -> String {
        let f: libloading::Symbol<unsafe extern "C" fn(*mut c_void, *mut c_char, usize) -> c_int> =
            unsafe { self.lib.get(b"qube_emu_hil_card_options\0").unwrap() };
        let mut buf = [0 as c_char; 256];
        let n = unsafe { f(self.card_on(board, ident), buf.as_mut_ptr(), buf.len()) };
        assert!(n >= 0, "{n}");
        buf[..n as usize].iter().map(|&c| c as u8 as char).collect()
    }
    /// A `hil_*` entry point of the emulated library, for calls the backend never makes.
    fn sym<T: Copy>(&self, name: &str) -> T {
        let n = format!("{name}\0");
        unsafe { *self.lib.get::<T>(n.as_bytes()).unwrap() }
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

/// The board `id` opened with `opts` at 500 Hz behind the safety layer without the host
/// watchdog.
fn without_host_watchdog(id: &str, opts: &str) -> SafeDevice<HilBackend> {
    let b = HilBackend::open(&cfg(id, opts), 500.0).unwrap();
    SafeDevice::new(
        b,
        SafetyConfig {
            host_watchdog: false,
            ..Default::default()
        },
        SignMap::default(),
    )
    .unwrap()
}

fn cfg(id: &str, opts: &str) -> HilConfig {
    HilConfig {
        identifier: if opts.is_empty() {
            id.to_string()
        } else {
            format!("{id}?{opts}")
        },
        library: Some(lib_path().display().to_string()),
        // The fast clock is simulated time: nothing queues, and the catch-up's wall-clock
        // count must not make a descheduled test skip simulated samples.
        catch_up: !opts.contains("clock=fast"),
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
    assert_eq!(
        b.watchdog(),
        &WatchdogStatus::Supported(DigitalExpiration::Low)
    );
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
    assert!(
        e.contains("-1073 QERR_BOARD_ALREADY_OPEN") && e.contains("already open"),
        "{e}"
    );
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
    let mut d = without_host_watchdog(&id, "clock=fast&read_fail_at=50");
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
    let e = e.to_string();
    assert!(
        e.contains("device was disconnected") && e.contains("-1160 QERR_DEVICE_DISCONNECTED"),
        "error text from msg_get_error_messageA with the code's name: {e}"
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
        vsat: 15.0,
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
    let mut d = without_host_watchdog(&id, "clock=fast&amp_fault_at=0.5");
    d.arm().unwrap();
    for _ in 0..400 {
        d.read().unwrap();
        d.write(1.0, None).unwrap();
    }
    assert_eq!(d.state(), SafeState::Fault);
    assert_eq!(d.fault(), Some(&FaultCause::AmpFault));
    // The test-only symbol injects it too.
    let id2 = ident("amp2");
    let mut d = without_host_watchdog(&id2, "clock=fast");
    Emu::new().inject_amp_fault(&id2, true);
    assert!(d.arm().is_err(), "no enable with the fault input asserted");
    assert_eq!(Emu::new().stats(&id2).enabled, 0);
}

#[test]
fn watchdog_unsupported_is_probed_and_logged() {
    let b = HilBackend::open(&cfg(&ident("nowd"), "clock=fast&watchdog=0"), 500.0).unwrap();
    match b.watchdog() {
        WatchdogStatus::Unsupported(why) => assert!(
            why.contains("-591 QERR_HIL_WATCHDOG_SET_ANALOG_EXPIRATION_STATE_NOT_SUPPORTED"),
            "{why}"
        ),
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
        .args([
            "--ignored",
            "--exact",
            "hil::child_holds_board",
            "--nocapture",
        ])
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
    assert_eq!(
        b.watchdog(),
        &WatchdogStatus::Supported(DigitalExpiration::Low)
    );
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

// ---- issue 22: checked against Quanser's sources ----

/// The virtual QUBE of Quanser Interactive Labs (`<id>@tcpip://...`): the reader task runs in
/// SYNCHRONIZE mode (4) as Quanser's `pal/products/qube.py` sets it, the emulated virtual plant
/// waits for the reader (a read blocks until its sample exists; after a stall nothing was
/// overwritten or queued), and a hardware card refuses that mode.
#[test]
fn virtual_qube_reader_task_is_synchronized() {
    let emu = Emu::new();
    let name = format!("{}@tcpip://localhost:18921", ident("vq"));
    let mut c = cfg(&name, "nagle='off'&clock=realtime");
    assert!(c.is_virtual());
    let mut b = HilBackend::open(&c, 500.0).unwrap();
    assert_eq!(b.overflow_mode(), buffer_mode::SYNCHRONIZE);
    assert_eq!(emu.stats(&name).overflow_mode, 4);
    let t0 = Instant::now();
    let mut t_hw = 0.0;
    for _ in 0..10 {
        t_hw = b.read().unwrap().t_hw.unwrap();
    }
    assert!(t0.elapsed() >= Duration::from_millis(19), "reads block");
    std::thread::sleep(Duration::from_millis(100));
    let s = b.read().unwrap();
    assert!(
        (s.t_hw.unwrap() - t_hw - 0.002).abs() < 1e-12,
        "the next sample, not one 100 ms later: {:?} after {t_hw}",
        s.t_hw
    );
    let t1 = Instant::now();
    b.read().unwrap();
    assert!(
        t1.elapsed() >= Duration::from_millis(1),
        "after the stall the next read blocks again (nothing queued)"
    );
    let st = emu.stats(&name);
    assert_eq!((st.overflows, b.skipped_samples()), (0, 0));
    assert!((st.sim_time - 12.0 * 0.002).abs() < 1e-9, "{}", st.sim_time);
    drop(b);

    // A real QUBE behind a HIL proxy: `virtual_plant = false` keeps OVERWRITE.
    c.virtual_plant = Some(false);
    let b = HilBackend::open(&c, 500.0).unwrap();
    assert_eq!(b.overflow_mode(), buffer_mode::OVERWRITE_ON_OVERFLOW);
    assert_eq!(emu.stats(&name).overflow_mode, 1);
    drop(b);

    // Hardware cards do not support SYNCHRONIZE (hil.h): forcing it fails the open, naming it.
    let mut hw = cfg(&ident("vq-hw"), "clock=fast");
    hw.virtual_plant = Some(true);
    let e = HilBackend::open(&hw, 500.0).err().unwrap().to_string();
    assert!(
        e.contains("hil_task_set_buffer_overflow_mode(SYNCHRONIZE")
            && e.contains("-6 QERR_NOT_SUPPORTED"),
        "{e}"
    );
}

/// QUBE-Servo 3: `hil_set_card_specific_options("pwm_en=0")` right after `hil_open`, as
/// Quanser's library does; the QUBE-Servo 2 gets no options (and would refuse these).
#[test]
fn qube_servo3_gets_pwm_en_0_and_servo2_no_options() {
    let emu = Emu::new();
    let id3 = ident("qs3");
    let mut c3 = cfg(&id3, "clock=fast");
    c3.board = "qube_servo3_usb".into();
    let mut b3 = HilBackend::open(&c3, 500.0).unwrap();
    assert_eq!(b3.card_options(), Some("pwm_en=0"));
    assert_eq!(emu.card_options("qube_servo3_usb", &id3), "pwm_en=0");
    assert_eq!(emu.stats_on("qube_servo3_usb", &id3).options_calls, 1);
    // Analog output 0 drives the motor (pwm_en=0).
    b3.set_enable(true).unwrap();
    b3.read().unwrap();
    b3.write(2.0, None).unwrap();
    assert_eq!(emu.stats_on("qube_servo3_usb", &id3).ao0, 2.0);

    let id2 = ident("qs2");
    let b2 = HilBackend::open(&cfg(&id2, "clock=fast"), 500.0).unwrap();
    assert_eq!(b2.card_options(), None);
    assert_eq!(emu.card_options("qube_servo2_usb", &id2), "");
    assert_eq!(emu.stats(&id2).options_calls, 0);
    type SetOpts = unsafe extern "C" fn(*mut c_void, *const c_char, usize) -> c_int;
    let set: SetOpts = emu.sym("hil_set_card_specific_options");
    let o = CString::new("pwm_en=0").unwrap();
    assert_eq!(
        unsafe { set(emu.card(&id2), o.as_ptr(), 8) },
        qerr::CARD_SPECIFIC_OPTION_NOT_RECOGNIZED
    );
    // On the QS3, pwm_en=1 gives the motor to the PWM output: AO0 is refused (-133).
    let o = CString::new("pwm_en=1").unwrap();
    assert_eq!(
        unsafe { set(emu.card_on("qube_servo3_usb", &id3), o.as_ptr(), 8) },
        0
    );
    let e = b3.write(1.0, None).unwrap_err().to_string();
    assert!(e.contains("-133 QERR_INVALID_ANALOG_OUTPUT_CHANNEL"), "{e}");
}

/// A loop that stalls 100 ms at 500 Hz finds 50 samples queued in the OVERWRITE buffer;
/// `hil_task_read` would hand them back one by one without blocking. The backend reads them
/// all and returns the newest (its hardware time is "now"), counting the skipped ones; without
/// the catch-up the loop would get the sample 2 ms after the last one.
#[test]
fn stalled_loop_acts_on_the_newest_sample() {
    let emu = Emu::new();
    let run = |catch_up: bool, buffer: Option<u32>| {
        let id = ident(&format!("stall-{catch_up}-{buffer:?}"));
        let mut c = cfg(&id, "clock=realtime");
        c.catch_up = catch_up;
        c.samples_in_buffer = buffer;
        c.max_overflows = 1000;
        let mut b = HilBackend::open(&c, 500.0).unwrap();
        let mut before = 0.0;
        for _ in 0..25 {
            before = b.read().unwrap().t_hw.unwrap();
        }
        let t_before = Instant::now();
        let skipped0 = b.skipped_samples();
        std::thread::sleep(Duration::from_millis(100));
        let t = Instant::now();
        let s = b.read().unwrap();
        let took = t.elapsed();
        let st = emu.stats(&id);
        Stall {
            dt: s.t_hw.unwrap() - before,
            stalled: (t - t_before).as_secs_f64(),
            skipped: b.skipped_samples() - skipped0,
            lost: b.overflows(),
            took,
            lag: st.sim_time - s.t_hw.unwrap(),
        }
    };
    // Default buffer (one second): everything queued, nothing lost. The newest sample is within
    // a few samples of "now" (the count rounds down and the test thread may be descheduled
    // between the clock reading and the read; a sample left over goes on the next read).
    let r = run(true, None);
    println!("catch-up: {r:?}");
    assert!(r.stalled >= 0.1);
    assert!(
        r.dt > r.stalled - 0.008 && r.dt < r.stalled + r.took.as_secs_f64() + 0.004,
        "the newest sample: {r:?}"
    );
    assert!(r.skipped as f64 >= r.dt * 500.0 - 1.5, "{r:?}");
    assert_eq!(r.lost, 0);
    assert!(
        r.lag.abs() < 1e-9,
        "it is the last sample the task produced: {r:?}"
    );
    // A 20-sample buffer: the older samples were overwritten (counted as overflows), 20 queued.
    let r = run(true, Some(20));
    println!("catch-up, 20-sample buffer: {r:?}");
    assert!(
        r.dt > r.stalled - 0.008 && r.dt < r.stalled + r.took.as_secs_f64() + 0.004,
        "the newest sample: {r:?}"
    );
    assert!((19..=20).contains(&r.skipped), "{r:?}");
    assert!(r.lost >= 25, "{r:?}");
    // Without the catch-up: the stale sample right after the last one.
    let r = run(false, None);
    assert!((r.dt - 0.002).abs() < 1e-12 && r.skipped == 0, "{r:?}");
}

#[derive(Debug)]
#[allow(dead_code)]
struct Stall {
    /// Hardware time of the sample returned after the stall minus that of the one before [s].
    dt: f64,
    /// Wall-clock time from the last read before the stall to the read after it [s] (which
    /// itself `took`, the emulator being shared with the other tests of this binary).
    stalled: f64,
    skipped: u64,
    lost: u32,
    took: Duration,
    lag: f64,
}

/// The watchdog probe: AO0 = 0 V and DO0 = low; a board that answers -602
/// `QERR_DIGITAL_EXPIRATION_STATE_NOT_TRISTATE` is retried with tri-state; the status says which
/// expiration states are armed.
#[test]
fn watchdog_retries_tristate_after_602() {
    let emu = Emu::new();
    let id = ident("wd-low");
    let b = HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
    assert_eq!(
        b.watchdog(),
        &WatchdogStatus::Supported(DigitalExpiration::Low)
    );
    assert_eq!(emu.stats(&id).wd_digital_state, 0);
    assert!(b.watchdog().to_string().contains("AO0 = 0 V, DO0 = low"));

    let id = ident("wd-tri");
    let mut b = HilBackend::open(&cfg(&id, "clock=fast&watchdog=tristate"), 500.0).unwrap();
    assert_eq!(
        b.watchdog(),
        &WatchdogStatus::Supported(DigitalExpiration::Tristate)
    );
    assert_eq!(emu.stats(&id).wd_digital_state, 2, "DIGITAL_STATE_TRISTATE");
    assert!(
        b.watchdog()
            .to_string()
            .contains("AO0 = 0 V, DO0 = tri-state"),
        "{}",
        b.watchdog()
    );
    // The watchdog is used: started on enable, reloaded on every read.
    b.set_enable(true).unwrap();
    for _ in 0..10 {
        b.read().unwrap();
        b.write(1.0, None).unwrap();
    }
    assert_eq!(emu.stats(&id).ao0, 1.0);

    // What the tri-state board answers for low: -602, with Quanser's meaning.
    type SetDig = unsafe extern "C" fn(*mut c_void, *const u32, u32, *const c_int) -> c_int;
    let set: SetDig = emu.sym("hil_watchdog_set_digital_expiration_state");
    let r = unsafe { set(emu.card(&id), [0u32].as_ptr(), 1, [0].as_ptr()) };
    assert_eq!(r, qerr::DIGITAL_EXPIRATION_STATE_NOT_TRISTATE);
    let lib = HilLib::load(Some(&lib_path().display().to_string())).unwrap();
    let t = lib.error_text(r);
    assert!(
        t.contains("tri-state") && t.contains("-602 QERR_DIGITAL_EXPIRATION_STATE_NOT_TRISTATE"),
        "{t}"
    );
}

/// The emulated library fails like the real one: Quanser's codes (checked against
/// `quanser_errors.h`), and `msg_get_error_messageA` returns the number of characters copied,
/// the message's length for a NULL buffer and a negative code when there is no message.
#[test]
fn emulated_library_errs_with_quanser_codes_and_message_semantics() {
    let emu = Emu::new();
    let id = ident("codes");
    let _b = HilBackend::open(&cfg(&id, "clock=fast"), 500.0).unwrap();
    let card = emu.card(&id);
    type Msg = unsafe extern "C" fn(*const c_char, c_int, *mut c_char, usize) -> c_int;
    let msg: Msg = emu.sym("msg_get_error_messageA");
    let len = unsafe {
        msg(
            std::ptr::null(),
            qerr::BOARD_ALREADY_OPEN,
            std::ptr::null_mut(),
            4096,
        )
    };
    assert!(len > 20, "length for a NULL buffer: {len}");
    let mut buf = [0 as c_char; 512];
    let n = unsafe {
        msg(
            std::ptr::null(),
            qerr::BOARD_ALREADY_OPEN,
            buf.as_mut_ptr(),
            512,
        )
    };
    assert_eq!(n, len, "characters copied");
    assert_eq!(buf[n as usize], 0, "NUL-terminated");
    let n = unsafe {
        msg(
            std::ptr::null(),
            qerr::BOARD_ALREADY_OPEN,
            buf.as_mut_ptr(),
            10,
        )
    };
    assert_eq!((n, buf[9]), (9, 0), "truncated to the buffer");
    assert_eq!(
        unsafe { msg(std::ptr::null(), qerr::OUT_OF_MEMORY, buf.as_mut_ptr(), 512) },
        qerr::ERROR_MESSAGE_NOT_FOUND,
        "-1 is OUT_OF_MEMORY, which the emulator never returns"
    );

    type Open = unsafe extern "C" fn(*const c_char, *const c_char, *mut *mut c_void) -> c_int;
    type WriteF = unsafe extern "C" fn(*mut c_void, *const u32, u32, *const f64) -> c_int;
    type ReadI = unsafe extern "C" fn(*mut c_void, *const u32, u32, *mut i32) -> c_int;
    type Mode = unsafe extern "C" fn(*mut c_void, c_int) -> c_int;
    let open: Open = emu.sym("hil_open");
    let write_analog: WriteF = emu.sym("hil_write_analog");
    let write_other: WriteF = emu.sym("hil_write_other");
    let read_encoder: ReadI = emu.sym("hil_read_encoder");
    let set_mode: Mode = emu.sym("hil_task_set_buffer_overflow_mode");
    let s = |x: &str| CString::new(x).unwrap();
    let mut h: *mut c_void = std::ptr::null_mut();
    let (qs9, id9) = (s("qube_servo9_usb"), s(&ident("nine")));
    let bad = s(&format!("{}?colour=red", ident("opt")));
    let qs2 = s("qube_servo2_usb");
    let mut i32buf = [0i32; 1];
    let cases: [(&str, c_int, c_int); 10] = unsafe {
        [
            (
                "unknown board type",
                open(qs9.as_ptr(), id9.as_ptr(), &mut h),
                qerr::UNRECOGNIZED_BOARD_TYPE,
            ),
            (
                "NULL card type",
                open(std::ptr::null(), id9.as_ptr(), &mut h),
                qerr::CARD_TYPE_ARGUMENT_IS_NULL,
            ),
            (
                "unknown option",
                open(qs2.as_ptr(), bad.as_ptr(), &mut h),
                qerr::INVALID_BOARD_IDENTIFIER,
            ),
            (
                "AO channel 1",
                write_analog(card, [1u32].as_ptr(), 1, [0.0].as_ptr()),
                qerr::INVALID_ANALOG_OUTPUT_CHANNEL,
            ),
            (
                "AO values missing",
                write_analog(card, [0u32].as_ptr(), 1, std::ptr::null()),
                qerr::MISSING_ANALOG_OUTPUT_BUFFER,
            ),
            (
                "encoder 2",
                read_encoder(card, [2u32].as_ptr(), 1, i32buf.as_mut_ptr()),
                qerr::INVALID_ENCODER_INPUT_CHANNEL,
            ),
            (
                "other output 12000",
                write_other(card, [12000u32].as_ptr(), 1, [0.0].as_ptr()),
                qerr::INVALID_OTHER_OUTPUT_CHANNEL,
            ),
            (
                "bad card handle",
                write_analog(0xdead as *mut c_void, [0u32].as_ptr(), 1, [0.0].as_ptr()),
                qerr::INVALID_CARD_HANDLE,
            ),
            (
                "bad task handle",
                set_mode(0xdead as *mut c_void, 1),
                qerr::INVALID_TASK_HANDLE,
            ),
            (
                "buffer mode 7",
                set_mode((card as usize | 1 << 30) as *mut c_void, 7),
                qerr::INVALID_BUFFER_MODE,
            ),
        ]
    };
    for (what, got, want) in cases {
        assert_eq!(
            got,
            want,
            "{what}: {got} ({:?}) != {want} ({:?})",
            qerr::name(got),
            qerr::name(want)
        );
        let n = unsafe { msg(std::ptr::null(), got, std::ptr::null_mut(), 4096) };
        assert!(
            n > 0,
            "{what}: every code the emulator returns has a message"
        );
    }
}
