//! `qube check --device hil|spi`: the mandatory sign check on a new QUBE
//! (`QUBE_HARDWARE.md` 3.3), guided in the terminal. Each step prints what it saw, PASS or
//! FAIL, and on FAIL the fix: which sign to flip in the `[device.sign]` config (never in
//! controller code).
//!
//! 0. Pendulum hanging still: the encoders must be still (< 2 counts over 0.5 s); zero them.
//! 1. Amplifier off, turn the arm by hand CCW seen from above: theta must increase.
//! 2. Swing the bob CCW in the front view (to the right): alpha must increase.
//! 3. Pendulum held: V_model = +0.5 V for 0.3 s: the arm must turn CCW (theta increasing); on
//!    HIL the tachometer must agree.
//! 4. Pendulum hanging at rest: a +2 V pulse must make alpha first go negative (the bob lags;
//!    M12 > 0), independent of the viewpoint.
//!
//! `--emulate` (or `QUBE_EMULATE=1`) runs it non-interactively against the emulator (the
//! emulated HIL library or the emulated SPI peer), whose "hands" move the arm and the bob.

use crate::cli::exit::{Code, Failure};
use clap::Args;
use qube_hw::spi::emu::PeerHandle;
use qube_hw::{AnyDevice, DeviceConfig, DeviceKind, SafeDevice, SafeState};
use qube_plant::device::{QubeIo, SignMap};
use std::io::{BufRead, Write};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Which backend: `hil` (USB) or `spi`.
    #[arg(long)]
    pub device: DeviceKind,
    /// A TOML file with a `[device]` table (a scenario file works) for the sign map and settings.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run against the emulator, non-interactively (also `QUBE_EMULATE=1`).
    #[arg(long)]
    pub emulate: bool,
    /// HIL board identifier (default from the config, else "0").
    #[arg(long)]
    pub identifier: Option<String>,
    /// HIL library path (else `$QUANSER_HIL_LIB` and the standard locations).
    #[arg(long)]
    pub library: Option<String>,
    /// spidev node.
    #[arg(long)]
    pub spi_path: Option<String>,
    /// Override `[device.sign] theta_sign` (1 or -1).
    #[arg(long, allow_hyphen_values = true)]
    pub theta_sign: Option<f64>,
    /// Override `[device.sign] alpha_sign` (1 or -1).
    #[arg(long, allow_hyphen_values = true)]
    pub alpha_sign: Option<f64>,
    /// Override `[device.sign] volt_sign` (1 or -1).
    #[arg(long, allow_hyphen_values = true)]
    pub volt_sign: Option<f64>,
}

/// What a "hand" does to the plant during one tick.
#[derive(Clone, Copy, PartialEq)]
enum Act {
    None,
    /// Turn the arm CCW from above at this rate [rad/s].
    Arm(f64),
    /// Push the bob CCW in the front view at this rate [rad/s].
    Bob(f64),
    /// Stop the arm where it is (the hand lets go after placing it).
    Place,
    /// Hold the pendulum hanging (alpha = 0, at rest).
    Hold,
}

/// The operator's hands: a person at the terminal, or the emulator's state override.
enum Hands {
    Human,
    Spi(PeerHandle),
    Hil(qube_hw::emu_hil::EmuHilHandle),
}

impl Hands {
    fn human(&self) -> bool {
        matches!(self, Hands::Human)
    }

    fn act(&mut self, a: Act) -> Result<(), String> {
        if a == Act::None {
            return Ok(());
        }
        let get = |x: [f64; 4]| {
            let mut x = x;
            match a {
                // The physics integrates the position; the hand sets the speed.
                Act::Arm(w) => x[2] = w,
                // The other hand keeps the arm still while pushing the bob.
                Act::Bob(w) => {
                    x[2] = 0.0;
                    x[3] = w;
                }
                Act::Place => x[2] = 0.0,
                Act::Hold => {
                    x[1] = 0.0;
                    x[3] = 0.0;
                }
                Act::None => {}
            }
            x
        };
        match self {
            Hands::Human => Ok(()),
            Hands::Spi(h) => {
                let mut p = h.plant();
                let x = get(p.state());
                p.set_state(x);
                Ok(())
            }
            Hands::Hil(h) => {
                let x = get(h.state().map_err(|e| e.to_string())?);
                h.set_state(x).map_err(|e| e.to_string())
            }
        }
    }
}

fn prompt(hands: &Hands, text: &str) -> Result<(), String> {
    println!("  -> {text}");
    if hands.human() {
        print!("     press Enter when ready (you have 3 s after that) ");
        std::io::stdout().flush().ok();
        let mut l = String::new();
        std::io::stdin()
            .lock()
            .read_line(&mut l)
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn load_config(a: &CheckArgs) -> Result<DeviceConfig, Failure> {
    let mut c = match &a.config {
        Some(p) => match crate::cli::device::read_device_file(p)?.device {
            Some(d) => crate::cli::device::device_table(&d, p)
                .map_err(|m| Failure::new(Code::BadInput, m))?,
            None => {
                return Err(Failure::new(
                    Code::BadInput,
                    format!("{}: no [device] table", p.display()),
                ))
            }
        },
        None => DeviceConfig::default(),
    };
    c.kind = a.device;
    c.emulate |= a.emulate || std::env::var("QUBE_EMULATE").is_ok_and(|v| v == "1");
    if let Some(i) = &a.identifier {
        c.hil.identifier = i.clone();
    } else if c.emulate && c.kind == DeviceKind::Hil && c.hil.identifier == "0" {
        // Own board name and simulated time for the emulated library.
        c.hil.identifier = format!("check-{}?clock=fast", std::process::id());
    }
    if c.emulate && c.hil.identifier.contains("clock=fast") {
        // Simulated time: nothing queues behind the reader, so no catch-up after a stall.
        c.hil.catch_up = false;
    }
    if a.library.is_some() {
        c.hil.library = a.library.clone();
    }
    if let Some(p) = &a.spi_path {
        c.spi.path = p.clone();
    }
    if let Some(s) = a.theta_sign {
        c.sign.theta_sign = s;
    }
    if let Some(s) = a.alpha_sign {
        c.sign.alpha_sign = s;
    }
    if let Some(s) = a.volt_sign {
        c.sign.volt_sign = s;
    }
    // A flag's value or the file's: one general class (as before the error was typed).
    c.validate().map_err(|e| Failure::from(e.to_string()))?;
    Ok(c)
}

struct Run<'a> {
    dev: SafeDevice<AnyDevice>,
    hands: Hands,
    sign: SignMap,
    dt: f64,
    paces: bool,
    _cfg: &'a DeviceConfig,
}

/// What one recorded window saw.
struct Seen {
    enc0: Vec<i32>,
    enc1: Vec<i32>,
    tach: Vec<Option<f64>>,
}

impl Run<'_> {
    /// Run `n` ticks: read, let the hands act, write `v_model` for the first `pulse` ticks.
    fn record(
        &mut self,
        n: usize,
        pulse: usize,
        v_model: f64,
        act: impl Fn(usize) -> Act,
    ) -> Result<Seen, String> {
        let mut s = Seen {
            enc0: Vec::with_capacity(n),
            enc1: Vec::with_capacity(n),
            tach: Vec::with_capacity(n),
        };
        for k in 0..n {
            let r = self.dev.read().map_err(|e| e.to_string())?;
            s.enc0.push(r.enc0);
            s.enc1.push(r.enc1);
            s.tach.push(r.tach0_cps);
            self.hands.act(act(k))?;
            let v = if k < pulse {
                self.sign.volts_to_raw(v_model)
            } else {
                0.0
            };
            self.dev.write(v, None).map_err(|e| e.to_string())?;
            if !self.paces {
                std::thread::sleep(std::time::Duration::from_secs_f64(self.dt));
            }
        }
        if self.dev.state() == SafeState::Fault {
            return Err(format!(
                "the safety layer tripped: {}",
                self.dev.fault().map(|f| f.to_string()).unwrap_or_default()
            ));
        }
        Ok(s)
    }
}

/// The excursion from the first value with the largest magnitude.
fn excursion(v: &[i32]) -> i32 {
    let v0 = v.first().copied().unwrap_or(0);
    v.iter()
        .map(|&x| x - v0)
        .max_by_key(|d| d.abs())
        .unwrap_or(0)
}

fn verdict(ok: bool, fix: &str) -> String {
    if ok {
        "PASS".into()
    } else {
        format!("FAIL. Fix: {fix}")
    }
}

pub fn run(a: CheckArgs) -> Result<(), Failure> {
    let cfg = load_config(&a)?;
    let mut dev = qube_hw::open_safe(&cfg).map_err(|e| e.to_string())?;
    let hands = if !cfg.emulate {
        Hands::Human
    } else {
        match cfg.kind {
            DeviceKind::Spi => match dev.with_device(|d| {
                if let AnyDevice::SpiEmu(_, h) = d {
                    Some(h.clone())
                } else {
                    None
                }
            }) {
                Some(h) => Hands::Spi(h),
                None => return Err("emulated SPI peer missing".into()),
            },
            DeviceKind::Hil => {
                let path = dev.with_device(|d| {
                    if let AnyDevice::Hil(h) = d {
                        Some(h.library_path().to_path_buf())
                    } else {
                        None
                    }
                });
                let path = path.ok_or("emulated HIL backend missing")?;
                Hands::Hil(
                    qube_hw::emu_hil::EmuHilHandle::attach(
                        &path,
                        &cfg.hil.board,
                        &cfg.hil.identifier,
                    )
                    .map_err(|e| Failure::from(e.to_string()))?,
                )
            }
        }
    };
    let s = cfg.sign;
    println!(
        "qube check: {}{}; sign map theta_sign = {}, alpha_sign = {}, volt_sign = {}",
        dev.name(),
        if cfg.emulate { " (emulated)" } else { "" },
        s.theta_sign,
        s.alpha_sign,
        s.volt_sign
    );
    if let Some(setup) = dev.with_device(|d| d.setup_summary()) {
        // Which watchdog protects the run (and its expiration states), the task mode, options.
        println!("device setup: {setup}");
    }
    let k_deg = s.rad_per_count().to_degrees();
    // The emulators run in simulated time: no host pacing needed.
    let paces = dev.paces_loop() || cfg.emulate;
    let dt = cfg.safety.period_s;
    let n = |secs: f64| (secs / dt).round() as usize;

    println!("step 0: zero the encoders with the pendulum hanging still");
    prompt(
        &hands,
        "let the pendulum hang still and keep hands off the arm",
    )?;
    let cal = dev.calibrate().map_err(|e| format!("step 0: {e}"))?;
    println!(
        "  saw: arm moved {} counts, pendulum {} counts over {} s -> zeroed. PASS",
        cal.arm_spread, cal.pendulum_spread, cfg.safety.stable_window_s
    );
    let mut run = Run {
        dev,
        hands,
        sign: s,
        dt,
        paces,
        _cfg: &cfg,
    };
    let flip = |key: &str, now: f64| format!("set `{key} = {}` in [device.sign] (now {now})", -now);
    let mut failed = 0;

    println!("step 1: amplifier off; turn the arm by hand CCW seen from above (about 30 deg)");
    prompt(
        &run.hands,
        "turn the arm CCW (seen from above) by about 30 degrees, then let go",
    )?;
    let w = 30f64.to_radians() / 0.5;
    let seen = run.record(
        n(if run.hands.human() { 3.0 } else { 1.0 }),
        0,
        0.0,
        |k| match k {
            k if k < n(0.5) => Act::Arm(w),
            k if k == n(0.5) => Act::Place,
            _ => Act::None,
        },
    )?;
    let d0 = excursion(&seen.enc0);
    let dth = s.theta_sign * d0 as f64 * k_deg;
    let ok1 = dth > 5.0;
    println!(
        "  saw: enc0 {d0:+} counts -> theta {dth:+.1} deg (must increase). {}",
        if d0.abs() < 10 {
            "FAIL: no arm motion seen; repeat the step".to_string()
        } else {
            verdict(ok1, &flip("theta_sign", s.theta_sign))
        }
    );
    failed += !ok1 as u32;

    println!("step 2: pendulum hanging, front view: swing the bob CCW (to the right)");
    prompt(
        &run.hands,
        "push the bob to the right (CCW seen from the front) by about 30 degrees, then let go",
    )?;
    let seen = run.record(n(if run.hands.human() { 3.0 } else { 1.0 }), 0, 0.0, |k| {
        if k < n(0.5) {
            Act::Bob(w)
        } else {
            Act::None
        }
    })?;
    let d1 = excursion(&seen.enc1);
    let dal = s.alpha_sign * d1 as f64 * k_deg;
    let ok2 = dal > 5.0;
    println!(
        "  saw: enc1 {d1:+} counts -> alpha {dal:+.1} deg (must increase). {}",
        if d1.abs() < 10 {
            "FAIL: no pendulum motion seen; repeat the step".to_string()
        } else {
            verdict(ok2, &flip("alpha_sign", s.alpha_sign))
        }
    );
    failed += !ok2 as u32;

    println!("step 3: amplifier on, V_model = +0.5 V for 0.3 s (pendulum removed or held)");
    prompt(
        &run.hands,
        "hold the pendulum (or remove it); the arm will turn a little",
    )?;
    // Let the bob settle (the emulator's hand holds it) before enabling.
    run.record(n(0.2), 0, 0.0, |_| Act::Hold)?;
    run.dev.arm().map_err(|e| format!("step 3: {e}"))?;
    let seen = run.record(n(0.5), n(0.3), 0.5, |_| Act::Hold)?;
    run.dev.disarm().map_err(|e| e.to_string())?;
    let d0 = excursion(&seen.enc0);
    let dth = s.theta_sign * d0 as f64 * k_deg;
    let ok3 = dth > 0.5;
    let tach: Vec<f64> = seen.tach.iter().take(n(0.3)).flatten().copied().collect();
    let tach_mean = if tach.is_empty() {
        None
    } else {
        Some(tach.iter().sum::<f64>() / tach.len() as f64)
    };
    print!(
        "  saw: enc0 {d0:+} counts -> theta {dth:+.1} deg (must increase). {}",
        if d0 == 0 {
            "FAIL: the arm did not move; is the amplifier powered?".to_string()
        } else {
            verdict(ok3, &flip("volt_sign", s.volt_sign))
        }
    );
    let mut tach_ok = true;
    if let (Some(t), DeviceKind::Hil) = (tach_mean, cfg.kind) {
        tach_ok = t.signum() == (d0 as f64).signum();
        print!(
            "; tach mean {t:+.0} counts/s {}",
            if tach_ok {
                "agrees with enc0".to_string()
            } else {
                "DISAGREES with enc0: do not use the tachometer for control (report it; no config sign exists for it)".into()
            }
        );
    }
    println!();
    failed += !ok3 as u32 + !tach_ok as u32;

    println!("step 4: pendulum hanging at rest; a +2 V pulse must make alpha first go negative");
    prompt(
        &run.hands,
        "let the pendulum hang still and let go of everything",
    )?;
    run.record(n(0.3), 0, 0.0, |k| {
        if k < n(0.2) {
            Act::Hold
        } else {
            Act::None
        }
    })?;
    run.dev.arm().map_err(|e| format!("step 4: {e}"))?;
    let seen = run.record(n(0.3), n(0.05), 2.0, |_| Act::None)?;
    run.dev.disarm().map_err(|e| e.to_string())?;
    let e0 = seen.enc1[0];
    let first = seen
        .enc1
        .iter()
        .map(|&e| e - e0)
        .find(|d| d.abs() >= 2)
        .unwrap_or(0);
    let al = s.alpha_sign * first as f64 * k_deg;
    let ok4 = al < 0.0;
    println!(
        "  saw: alpha first moved {al:+.2} deg (must be negative). {}",
        if first == 0 {
            "FAIL: the pendulum did not move".to_string()
        } else {
            verdict(ok4, &flip("alpha_sign", s.alpha_sign))
        }
    );
    failed += !ok4 as u32;
    run.dev.safe_stop();

    if failed == 0 {
        println!("all steps passed: the sign map is right for this QUBE");
        Ok(())
    } else {
        println!(
            "fix the earliest failing step first: later steps assume the earlier signs are right"
        );
        Err(format!("sign check failed in {failed} check(s); apply the fixes printed above and run it again").into())
    }
}
