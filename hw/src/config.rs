//! Device selection for scenarios: `[device]` in a scenario file, and opening what it says.
//!
//! ```toml
//! [device]
//! kind = "hil"            # or "spi"
//! emulate = false         # true: the emulated HIL library / the emulated SPI peer
//! [device.hil]
//! board = "qube_servo2_usb"
//! identifier = "0"
//! [device.spi]
//! path = "/dev/spidev0.0"
//! latency = "one_frame"   # or "read_then_write"
//! [device.sign]           # the raw<->model map (qube check tells which sign to flip)
//! theta_sign = -1.0
//! [device.safety]
//! vsat = 10.0           # the host's [safety] key; `v_limit` is read too (deprecated)
//! theta_trip_deg = 120.0
//! tach_check_deg = 30.0   # encoder/tachometer disagreement that trips (0 = off)
//! ```

use crate::emu_hil;
use crate::hil::{HilBackend, HilConfig};
use crate::safety::{SafeDevice, SafetyConfig};
use crate::spi::emu::{EmuSpiPeer, PeerClock, PeerHandle};
use crate::spi::{SpiBackend, SpiConfig};
use qube_plant::device::{DeviceError, QubeIo, RawSample, SignMap};
use qube_plant::files::{KeyError, TomlError};
use serde::{Deserialize, Serialize};

/// Which backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceKind {
    /// USB through Quanser's HIL library.
    #[default]
    Hil,
    /// SPI through the QFLEX 2 Embedded panel.
    Spi,
}

/// A device name that is neither `hil` nor `spi` (`--device`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown device `{0}` (expected hil or spi)")]
pub struct UnknownDevice(pub String);

impl std::str::FromStr for DeviceKind {
    type Err = UnknownDevice;
    fn from_str(s: &str) -> Result<Self, UnknownDevice> {
        match s {
            "hil" => Ok(Self::Hil),
            "spi" => Ok(Self::Spi),
            _ => Err(UnknownDevice(s.to_string())),
        }
    }
}

/// The `[device]` table of a scenario.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceConfig {
    /// Which backend (TOML `[device] kind`: `hil`, the default, or `spi`).
    pub kind: DeviceKind,
    /// Use the emulator instead of hardware (HIL: the emulated library, found next to the
    /// executable or in the workspace target dir unless `hil.library` names one; SPI: the
    /// emulated peer in simulated time, one period per tick).
    pub emulate: bool,
    /// The HIL backend's settings (TOML `[device.hil]`).
    pub hil: HilConfig,
    /// The SPI backend's settings (TOML `[device.spi]`).
    pub spi: SpiConfig,
    /// Raw-to-model conventions: encoder resolution and signs (TOML `[device.sign]`, default
    /// the QUBE-Servo 2's).
    pub sign: SignMap,
    /// The driver's safety limits (TOML `[device.safety]`).
    pub safety: SafetyConfig,
}

/// A `[device]` table that cannot be used; the message names the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A value out of range or inconsistent (the key is dotted within `[device]`:
    /// `safety.vsat`, `hil.board`).
    #[error(transparent)]
    Invalid(#[from] KeyError),
    /// The raw-to-model map `[device.sign]` is unusable.
    #[error("[device.sign] {0}")]
    Sign(#[source] KeyError),
    /// The table's TOML text does not deserialise (a wrong type, an unknown key): the line,
    /// the key and the parser's message.
    #[error("[device]: {0}")]
    Toml(#[source] TomlError),
    /// The table, already parsed as part of a file, does not deserialise: the key is the
    /// file's (`device.safety.vsat`).
    #[error("{0}")]
    Table(#[source] TomlError),
}

impl DeviceConfig {
    /// Check every field; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.hil.validate()?;
        self.spi.validate()?;
        self.sign.validate().map_err(ConfigError::Sign)?;
        Ok(self.safety.validate()?)
    }

    /// Parse a `[device]` table given as TOML text (the table's contents).
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        // The error names the line and the key (`[device]: line 3, column 11: key
        // `safety.vsat`: invalid type ...`).
        let c: Self = qube_plant::files::from_toml(text).map_err(ConfigError::Toml)?;
        c.validate()?;
        Ok(c)
    }

    /// The `[device]` table of a file already parsed (a scenario's, the config of `qube
    /// check`): the one reader of a device table in a file. Not validated: the command line's
    /// overrides come first, then [`DeviceConfig::validate`]. The error names the key as the
    /// file spells it (`device.safety.vsat`).
    pub fn from_value(v: &toml::Value) -> Result<Self, ConfigError> {
        serde_path_to_error::deserialize::<_, DeviceConfig>(v.clone()).map_err(|e| {
            let key = match e.path().to_string().as_str() {
                "." | "" => "device".to_string(),
                k => format!("device.{k}"),
            };
            ConfigError::Table(TomlError {
                line_col: None,
                key: Some(key),
                message: qube_plant::files::one_line(e.into_inner().message()),
            })
        })
    }

    /// The loop rate the safety period implies \[Hz\].
    pub fn rate_hz(&self) -> f64 {
        1.0 / self.safety.period_s
    }
}

/// Any backend, as one concrete type (so `SafeDevice<AnyDevice>` needs no boxing).
pub enum AnyDevice {
    /// USB through Quanser's HIL library (or its emulation).
    Hil(Box<HilBackend>),
    /// QFLEX 2 Embedded over spidev.
    #[cfg(target_os = "linux")]
    Spi(SpiBackend<crate::spi::SpidevTransport>),
    /// The SPI backend against the emulated peer (the handle reaches the emulated plant).
    SpiEmu(SpiBackend<EmuSpiPeer>, PeerHandle),
}

macro_rules! each {
    ($s:expr, $d:ident => $e:expr) => {
        match $s {
            AnyDevice::Hil($d) => $e,
            #[cfg(target_os = "linux")]
            AnyDevice::Spi($d) => $e,
            AnyDevice::SpiEmu($d, _) => $e,
        }
    };
}

impl QubeIo for AnyDevice {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        each!(self, d => d.read())
    }
    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        each!(self, d => d.write(v_raw, led))
    }
    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        each!(self, d => d.set_enable(on))
    }
    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        each!(self, d => d.zero_encoders(arm, pendulum))
    }
    fn safe_stop(&mut self) {
        each!(self, d => d.safe_stop())
    }
    fn paces_loop(&self) -> bool {
        each!(self, d => d.paces_loop())
    }
    fn name(&self) -> &str {
        each!(self, d => d.name())
    }
    fn true_state(&self) -> Option<[f64; 4]> {
        match self {
            AnyDevice::SpiEmu(_, h) => Some(h.plant().state()),
            _ => None,
        }
    }
    fn skipped_samples(&self) -> u64 {
        each!(self, d => d.skipped_samples())
    }
}

impl AnyDevice {
    /// What the backend set up that the operator should see in the run summary: the HIL
    /// watchdog's expiration states (or why it is unsupported), the task's overflow mode and
    /// the card-specific options. None for SPI (no watchdog is documented there).
    pub fn setup_summary(&self) -> Option<String> {
        match self {
            AnyDevice::Hil(h) => Some(format!(
                "{}; task buffer {}{}",
                h.watchdog(),
                match h.overflow_mode() {
                    crate::hil::ffi::buffer_mode::SYNCHRONIZE => "SYNCHRONIZE (virtual QUBE)",
                    _ => "OVERWRITE",
                },
                h.card_options()
                    .map_or(String::new(), |o| format!("; card options \"{o}\""))
            )),
            _ => None,
        }
    }

    /// Task buffer overflows (samples lost before they were read), HIL only.
    pub fn overflows(&self) -> Option<u32> {
        match self {
            AnyDevice::Hil(h) => Some(h.overflows()),
            _ => None,
        }
    }
}

/// Open the configured backend (no safety layer).
pub fn open(cfg: &DeviceConfig) -> Result<AnyDevice, DeviceError> {
    cfg.validate()
        .map_err(|e| DeviceError::Open(e.to_string()))?;
    match (cfg.kind, cfg.emulate) {
        (DeviceKind::Hil, emulate) => {
            let mut h = cfg.hil.clone();
            if emulate && h.library.is_none() {
                let p = emu_hil::locate().ok_or_else(|| {
                    DeviceError::Open(format!(
                        "emulated HIL library {} not found (build it with `cargo build -p qube-emu-hil`); looked in: {}",
                        emu_hil::LIB_NAME,
                        emu_hil::candidates().iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
                    ))
                })?;
                h.library = Some(p.display().to_string());
            }
            Ok(AnyDevice::Hil(Box::new(HilBackend::open(
                &h,
                cfg.rate_hz(),
            )?)))
        }
        (DeviceKind::Spi, true) => {
            let (peer, handle) = EmuSpiPeer::new(
                EmuSpiPeer::default_config(),
                PeerClock::Stepped {
                    dt: cfg.safety.period_s,
                },
            );
            Ok(AnyDevice::SpiEmu(
                SpiBackend::open(peer, cfg.spi.latency)?,
                handle,
            ))
        }
        #[cfg(target_os = "linux")]
        (DeviceKind::Spi, false) => {
            let t = crate::spi::SpidevTransport::open(&cfg.spi.path, cfg.spi.speed_hz)?;
            Ok(AnyDevice::Spi(SpiBackend::open(t, cfg.spi.latency)?))
        }
        #[cfg(not(target_os = "linux"))]
        (DeviceKind::Spi, false) => Err(DeviceError::Open("spidev is Linux only".into())),
    }
}

/// Open the configured backend behind the safety state machine (state Disabled).
pub fn open_safe(cfg: &DeviceConfig) -> Result<SafeDevice<AnyDevice>, DeviceError> {
    let d = open(cfg)?;
    SafeDevice::new(d, cfg.safety, cfg.sign)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spi::SpiLatency;

    /// `--device` takes the two names and refuses others with the names it takes.
    #[test]
    fn device_names_parse_and_others_are_refused() {
        assert_eq!("hil".parse::<DeviceKind>(), Ok(DeviceKind::Hil));
        assert_eq!("spi".parse::<DeviceKind>(), Ok(DeviceKind::Spi));
        assert_eq!(
            "usb".parse::<DeviceKind>().unwrap_err().to_string(),
            "unknown device `usb` (expected hil or spi)"
        );
    }

    /// Issue 15: `[device]: invalid type ...` did not say which key; the file's key is named
    /// (as written: the deprecated `v_limit` too).
    #[test]
    fn wrong_types_name_the_key() {
        let table = |file: &str| toml::from_str::<toml::Table>(file).unwrap()["device"].clone();
        let file = "name = \"x\"\n[device]\nkind = \"hil\"\n[device.safety]\nv_limit = \"ten\"\n";
        let e = DeviceConfig::from_value(&table(file)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "key `device.safety.v_limit`: invalid type: string \"ten\", expected f64"
        );
        assert!(
            matches!(&e, ConfigError::Table(t) if t.key.as_deref() == Some("device.safety.v_limit"))
        );
        let file = "[device]\nkind = \"hil\"\n[device.hil]\nboard = 5\n";
        assert_eq!(
            DeviceConfig::from_value(&table(file))
                .unwrap_err()
                .to_string(),
            "key `device.hil.board`: invalid type: integer `5`, expected a string"
        );
        let ok = DeviceConfig::from_value(&table("[device]\nkind = \"spi\"\n")).unwrap();
        assert_eq!(ok.kind, DeviceKind::Spi);
    }

    /// One schema with the host's `[safety]`: `vsat`; the driver's former `v_limit` still
    /// loads, and both at once is an error.
    #[test]
    fn vsat_is_the_key_and_v_limit_an_alias() {
        let c = DeviceConfig::from_toml_str("[safety]\nvsat = 7.0\n").unwrap();
        assert_eq!(c.safety.vsat, 7.0);
        let c = DeviceConfig::from_toml_str("[safety]\nv_limit = 6.0\n").unwrap();
        assert_eq!(c.safety.vsat, 6.0);
        assert!(DeviceConfig::from_toml_str("[safety]\nvsat = 7.0\nv_limit = 6.0\n").is_err());
        let e = DeviceConfig::from_toml_str("[safety]\nvsat = 16.0\n").unwrap_err();
        assert_eq!(
            e,
            ConfigError::Invalid(KeyError::new("safety.vsat", "must be in (0, 15] V, got 16"))
        );
        assert_eq!(
            e.to_string(),
            "key `safety.vsat`: must be in (0, 15] V, got 16"
        );
    }

    #[test]
    fn toml_table_round_trip_and_defaults() {
        let c = DeviceConfig::from_toml_str(
            r#"
            kind = "spi"
            emulate = true
            [spi]
            latency = "read_then_write"
            [sign]
            alpha_sign = -1.0
            [safety]
            vsat = 8.0
            "#,
        )
        .unwrap();
        assert_eq!(c.kind, DeviceKind::Spi);
        assert_eq!(c.spi.latency, SpiLatency::ReadThenWrite);
        assert_eq!(c.spi.speed_hz, 1_000_000);
        assert_eq!(c.sign.alpha_sign, -1.0);
        assert_eq!(c.sign.theta_sign, -1.0, "spec default kept");
        assert_eq!(c.safety.vsat, 8.0);
        assert_eq!(c.hil.board, "qube_servo2_usb");
        assert!((c.rate_hz() - 500.0).abs() < 1e-9);
        let back: DeviceConfig = toml::from_str(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn bad_tables_name_the_key() {
        for (text, key) in [
            ("[safety]\nv_limit = 16.0", "vsat"),
            ("[hil]\nboard = \"qube_servo1\"", "hil.board"),
            ("[sign]\ntheta_sign = 2.0", "theta_sign"),
            ("[spi]\nspeed_hz = 1", "spi.speed_hz"),
            ("kind = \"usb\"", "kind"),
            ("colour = 1", "colour"),
        ] {
            let e = DeviceConfig::from_toml_str(text).unwrap_err().to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn open_safe_emulated_spi() {
        let c = DeviceConfig {
            kind: DeviceKind::Spi,
            emulate: true,
            ..Default::default()
        };
        let mut d = open_safe(&c).unwrap();
        assert_eq!(d.name(), "safe(spi)");
        assert!(!d.paces_loop());
        assert!(d.true_state().is_some());
        d.read().unwrap();
        d.arm().unwrap();
        d.write(1.0, None).unwrap();
        assert_eq!(d.last_applied(), 1.0);
    }
}
