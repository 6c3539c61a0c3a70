//! Hardware devices for `qube run`: a scenario's `[device]` table (or `--device hil|spi
//! [--emulate]`) becomes a `qube_hw::SafeDevice` that the runtime's loop drives through
//! `qube_runtime::runner::run_scenario_on`.
//!
//! Dependencies point one way (DESIGN.md): `qube-runtime` knows nothing of `qube-hw`, so the
//! wiring lives here:
//! - the scenario file may carry a top-level `[device]` table (the `qube-hw` schema,
//!   `hw/README.md`); it is taken out before the runtime parses the rest, so the same file runs
//!   on the simulator (`qube run FILE`) and on the device (`qube run FILE --device hil`);
//! - the loop's sign map becomes the device's `[device.sign]` and the driver's period the
//!   scenario's `Ts` (a `[device.safety] period_s` that disagrees is an error);
//! - [`HwDevice`] wraps the `SafeDevice`: the supervisor's mode reaches the driver's state
//!   machine (SwingUp / Balance / Armed, hence the LED) through the LED colour the loop sends
//!   on every mode change ([`qube_runtime::rt::led_for`]), and a latched driver Fault (or a
//!   motor stop by the runtime's own safety layer) raises the stop flag so the run ends.

use crate::cli::exit::{read_failure, Code, Failure};
use qube_hw::{AnyDevice, DeviceConfig, DeviceKind, FaultCause, SafeDevice, SafeState};
use qube_plant::device::{DeviceError, QubeIo, RawSample};
use qube_runtime::rt::led_for;
use qube_runtime::scenario::{DeviceSpec, ScenarioFile};
use qube_runtime::types::Mode;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Command-line choices that override the scenario's `[device]` table.
#[derive(Debug, Clone, Default)]
pub struct DeviceOverrides {
    /// `--device hil|spi` (None: the scenario's `[device] kind`, if it has a table).
    pub kind: Option<DeviceKind>,
    /// `--emulate`: the emulated HIL library / the emulated SPI peer.
    pub emulate: bool,
    /// `--identifier`: the HIL board identifier (options of the emulator ride on it).
    pub identifier: Option<String>,
}

/// A scenario with the device it asks for.
pub struct HwScenario {
    /// The scenario as the runtime sees it (its `text` is the whole file, `[device]` included).
    pub sf: ScenarioFile,
    /// The device configuration, ready to open (None: run on the simulator).
    pub device: Option<DeviceConfig>,
    /// The run must use the real-time clock (a real device cannot run in simulated time).
    pub force_realtime: bool,
    /// What was adjusted and why (printed before the run).
    pub notes: Vec<String>,
}

/// A file that may carry a `[device]` table, read and split (`qube run`, `qube check`).
pub struct DeviceFile {
    /// The whole file as written.
    pub text: String,
    /// Its top-level table without `[device]`.
    pub rest: toml::Table,
    /// The `[device]` table, if there is one.
    pub device: Option<toml::Value>,
}

/// The one reader of a file's `[device]` table: read `path` ([`Code::Io`] when the operating
/// system refuses) and split off the table. A TOML syntax error names the file, the line and
/// the key ([`Code::BadInput`]).
pub fn read_device_file(path: &Path) -> Result<DeviceFile, Failure> {
    let text = qube_plant::files::read_text(path, qube_plant::files::TOML_LIMIT)
        .map_err(|e| read_failure(&e))?;
    let mut rest: toml::Table = toml::from_str(&text).map_err(|e| {
        Failure::new(
            Code::BadInput,
            format!(
                "{}: {}",
                path.display(),
                qube_plant::params::toml_error_line(&e)
            ),
        )
    })?;
    let device = rest.remove("device");
    Ok(DeviceFile { text, rest, device })
}

/// A file's `[device]` table as settings (not yet validated: the overrides come first); the
/// error names the file and the key inside it (`device.safety.vsat`).
pub fn device_table(v: &toml::Value, path: &Path) -> Result<DeviceConfig, String> {
    DeviceConfig::from_value(v).map_err(|e| format!("{}: {e}", path.display()))
}

/// Load `path`; take out its `[device]` table; apply the overrides. Without a `[device]`
/// table and without `--device`, the scenario runs on its simulator.
pub fn load(path: &Path, o: &DeviceOverrides, realtime: bool) -> Result<HwScenario, Failure> {
    let file = read_device_file(path)?;
    parse(path, file, o, realtime).map_err(|e| Failure::new(Code::BadInput, e))
}

/// [`load`] after the read: the file's content (every error names the file and the key).
fn parse(
    path: &Path,
    file: DeviceFile,
    o: &DeviceOverrides,
    realtime: bool,
) -> Result<HwScenario, String> {
    let DeviceFile {
        text,
        rest: table,
        device: dev_table,
    } = file;
    let mut sf = match &dev_table {
        None => ScenarioFile::from_str(&text, path).map_err(|e| e.to_string())?,
        Some(_) => {
            let rest = toml::to_string(&table).map_err(|e| format!("{}: {e}", path.display()))?;
            let mut sf = ScenarioFile::from_str(&rest, path).map_err(|e| e.to_string())?;
            // The log's metadata keeps the file as written.
            sf.text = text.clone();
            sf
        }
    };
    if dev_table.is_none() && o.kind.is_none() {
        if o.emulate || o.identifier.is_some() {
            return Err(
                "--emulate and --identifier need --device hil|spi (or a [device] table)".into(),
            );
        }
        return Ok(HwScenario {
            sf,
            device: None,
            force_realtime: false,
            notes: vec![],
        });
    }
    let mut cfg = match &dev_table {
        Some(v) => device_table(v, path)?,
        None => DeviceConfig::default(),
    };
    let explicit = |section: &str, key: &str| {
        dev_table
            .as_ref()
            .and_then(|d| d.get(section))
            .and_then(|s| s.get(key))
            .is_some()
    };
    let mut notes = Vec::new();
    if let Some(k) = o.kind {
        cfg.kind = k;
    }
    cfg.emulate |= o.emulate;
    if let Some(i) = &o.identifier {
        cfg.hil.identifier = i.clone();
    }
    let ts = sf.design.Ts;
    if explicit("safety", "period_s") && (cfg.safety.period_s - ts).abs() > 1e-12 {
        return Err(format!(
            "{}: key `device.safety.period_s`: {} s disagrees with the scenario's Ts = {ts} s (the device runs at the loop's rate)",
            path.display(),
            cfg.safety.period_s
        ));
    }
    cfg.safety.period_s = ts;
    let simulated = !realtime && matches!(sf.clock(false), qube_runtime::rt::Clock::Simulated);
    let force_realtime = !cfg.emulate && simulated;
    if force_realtime {
        notes.push(format!(
            "a real {} device runs on the real-time clock (the scenario says simulated)",
            kind_name(cfg.kind)
        ));
    }
    let simulated = simulated && cfg.emulate;
    if cfg.emulate && cfg.kind == DeviceKind::Hil {
        if cfg.hil.identifier == "0" {
            // Own board name: the emulator allows one open per board across processes.
            cfg.hil.identifier = format!("run-{}", std::process::id());
        }
        if !cfg.hil.identifier.contains("clock=") {
            let sep = if cfg.hil.identifier.contains('?') {
                '&'
            } else {
                '?'
            };
            let clock = if simulated { "fast" } else { "realtime" };
            cfg.hil.identifier = format!("{}{sep}clock={clock}", cfg.hil.identifier);
        }
        if cfg.hil.identifier.contains("clock=fast") {
            // Simulated time: nothing queues behind the reader, so no catch-up after a stall
            // (the catch-up counts samples on the wall clock).
            cfg.hil.catch_up = false;
        }
    }
    if simulated && cfg.safety.host_watchdog && !explicit("safety", "host_watchdog") {
        // The host watchdog watches the wall clock; in simulated time a scheduler hiccup of
        // a few ms is no missed command. The emulator's own watchdog runs on simulated time.
        cfg.safety.host_watchdog = false;
        notes.push("simulated time: host watchdog off (it watches the wall clock)".into());
    }
    cfg.validate()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    // One sign map for the loop and the driver (the driver's arm-travel trip uses it too).
    let DeviceSpec::Sim(sim) = &mut sf.scenario.plant.device;
    sim.sign_map = cfg.sign;
    Ok(HwScenario {
        sf,
        device: Some(cfg),
        force_realtime,
        notes,
    })
}

fn kind_name(k: DeviceKind) -> &'static str {
    match k {
        DeviceKind::Hil => "HIL",
        DeviceKind::Spi => "SPI",
    }
}

/// Open the device behind the safety state machine and calibrate it (encoders still, then
/// zeroed). The loop arms it (`set_enable(true)` after writing 0 V).
pub fn open(cfg: &DeviceConfig, stop: Arc<AtomicBool>) -> Result<HwDevice, String> {
    let mut dev = qube_hw::open_safe(cfg).map_err(|e| e.to_string())?;
    dev.calibrate().map_err(|e| format!("calibration: {e}"))?;
    Ok(HwDevice::new(dev, stop))
}

/// The driver state the supervisor's mode asks for, decoded from the LED colour the loop
/// sends with the first write of a new mode.
fn wanted_state(led: [f32; 3]) -> Option<SafeState> {
    [
        (Mode::SwingUp, SafeState::SwingUp),
        (Mode::Catch, SafeState::Balance),
        (Mode::Balance, SafeState::Balance),
        (Mode::Track, SafeState::Balance),
        (Mode::Idle, SafeState::Armed),
        (Mode::Fall, SafeState::Armed),
    ]
    .into_iter()
    .find(|(m, _)| led_for(*m) == led)
    .map(|(_, s)| s)
}

/// The `SafeDevice` as the loop sees it. See the module docs.
pub struct HwDevice {
    dev: SafeDevice<AnyDevice>,
    stop: Arc<AtomicBool>,
    /// The state the supervisor's mode asks for (applied once the driver is armed).
    want: Option<SafeState>,
    /// `set_enable(true)` succeeded: the run is live, so a motor stop ends it.
    armed: bool,
    reads: u64,
    fault_tick: Option<u64>,
    mode_changes: u64,
}

impl HwDevice {
    pub fn new(dev: SafeDevice<AnyDevice>, stop: Arc<AtomicBool>) -> Self {
        Self {
            dev,
            stop,
            want: None,
            armed: false,
            reads: 0,
            fault_tick: None,
            mode_changes: 0,
        }
    }

    /// The driver's state now.
    pub fn state(&self) -> SafeState {
        self.dev.state()
    }

    /// The driver's latched fault and the read (tick) on which it was first seen.
    pub fn fault(&self) -> Option<(u64, &FaultCause)> {
        self.dev.fault().map(|f| (self.fault_tick.unwrap_or(0), f))
    }

    /// Driver mode changes made on the supervisor's behalf.
    pub fn mode_changes(&self) -> u64 {
        self.mode_changes
    }

    /// What the backend set up (HIL: the watchdog's expiration states, the task's buffer mode,
    /// card-specific options), for the run summary.
    pub fn setup_summary(&self) -> Option<String> {
        self.dev.with_device(|d| d.setup_summary())
    }

    /// HIL task buffer overflows (samples lost before they were read).
    pub fn overflows(&self) -> Option<u32> {
        self.dev.with_device(|d| d.overflows())
    }

    fn apply_mode(&mut self) {
        if let Some(w) = self.want {
            let s = self.dev.state();
            if s.enabled() && s != w && self.dev.set_mode(w).is_ok() {
                self.mode_changes += 1;
            }
        }
    }
}

impl QubeIo for HwDevice {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        let r = self.dev.read();
        self.reads += 1;
        if self.dev.state() == SafeState::Fault && self.fault_tick.is_none() {
            // The sample is still returned (and logged); the run ends after this tick.
            self.fault_tick = Some(self.reads - 1);
            self.stop.store(true, Ordering::Relaxed);
        }
        r
    }

    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        if let Some(s) = led.and_then(wanted_state) {
            self.want = Some(s);
        }
        self.apply_mode();
        self.dev.write(v_raw, None)
    }

    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        self.dev.set_enable(on)?;
        self.armed = on;
        if on {
            self.apply_mode();
        }
        Ok(())
    }

    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        self.dev.zero_encoders(arm, pendulum)
    }

    fn safe_stop(&mut self) {
        self.dev.safe_stop();
        if self.armed {
            // A stop during the run (the runtime's safety layer latched a fault): end it.
            self.armed = false;
            self.stop.store(true, Ordering::Relaxed);
        }
    }

    fn paces_loop(&self) -> bool {
        self.dev.paces_loop()
    }

    fn name(&self) -> &str {
        self.dev.name()
    }

    fn true_state(&self) -> Option<[f64; 4]> {
        self.dev.true_state()
    }

    fn skipped_samples(&self) -> u64 {
        self.dev.skipped_samples()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mode_maps_to_one_driver_state() {
        assert_eq!(
            wanted_state(led_for(Mode::SwingUp)),
            Some(SafeState::SwingUp)
        );
        assert_eq!(
            wanted_state(led_for(Mode::Balance)),
            Some(SafeState::Balance)
        );
        assert_eq!(wanted_state(led_for(Mode::Catch)), Some(SafeState::Balance));
        assert_eq!(wanted_state(led_for(Mode::Idle)), Some(SafeState::Armed));
        assert_eq!(wanted_state(led_for(Mode::Fault)), None);
    }
}
