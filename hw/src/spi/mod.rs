//! The QUBE-Servo 2 over SPI (QFLEX 2 Embedded panel) from an embedded Linux host.
//!
//! [`codec`] is the pure frame codec; [`SpiTransport`] is the one thing a bus has to do
//! (exchange bytes in one chip-select window: the 2-byte ID probe or a 17-byte frame); [`SpidevTransport`] is Linux spidev (mode 2, 1 MHz, 8 bits);
//! [`emu::EmuSpiPeer`] is an emulated QUBE behind the same trait; [`SpiBackend`] turns any
//! transport into a [`QubeIo`] device with either latency option of the spec (1.2.5).

pub mod codec;
pub mod emu;

use codec::{Command, FRAME_LEN};
use qube_plant::device::{DeviceError, QubeIo, RawSample};
use qube_plant::files::KeyError;
use serde::{Deserialize, Serialize};

/// A full-duplex bus that exchanges bytes inside one chip-select window.
pub trait SpiTransport: Send {
    /// Send `tx` on MOSI while filling `rx` (the same length) from MISO.
    fn transfer(&mut self, tx: &[u8], rx: &mut [u8]) -> Result<(), TransferError>;
}

/// Why an SPI exchange failed.
#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    /// The operating system's spidev refused.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// `tx` and `rx` differ in length.
    #[error("tx {tx} bytes, rx {rx} bytes")]
    Lengths {
        /// Bytes to send.
        tx: usize,
        /// Bytes to receive.
        rx: usize,
    },
    /// Neither the 2-byte ID probe nor a whole frame.
    #[error("a {0}-byte transfer: the QUBE takes the 2-byte ID probe or a {FRAME_LEN}-byte frame")]
    Size(usize),
    /// The emulated peer's state was poisoned by a panic in another thread.
    #[error("emulated peer poisoned")]
    Poisoned,
}

/// How commands and samples share frames (`QUBE_HARDWARE.md` 1.2.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpiLatency {
    /// (a) One 17-byte frame per tick: `read` exchanges the frame carrying the previous tick's
    /// command, so a command goes out one period after the sample it was computed from.
    #[default]
    OneFrame,
    /// (b) A read frame (mask 0x00) in `read`, then a write frame (mask 0x1F) in `write`: fresh
    /// data, two frames per tick. Needs the bench check that mask 0x00 changes nothing.
    ReadThenWrite,
}

/// SPI backend settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpiConfig {
    /// spidev device node.
    pub path: String,
    /// Bus clock \[Hz\] (Quanser's examples: 1 MHz).
    pub speed_hz: u32,
    /// Latency option.
    pub latency: SpiLatency,
}

impl Default for SpiConfig {
    fn default() -> Self {
        Self {
            path: "/dev/spidev0.0".into(),
            speed_hz: 1_000_000,
            latency: SpiLatency::OneFrame,
        }
    }
}

impl SpiConfig {
    /// Check the settings (a path, a known latency option; the message names the key).
    pub fn validate(&self) -> Result<(), KeyError> {
        if self.path.is_empty() {
            return Err(KeyError::new("spi.path", "must not be empty"));
        }
        if !(10_000..=20_000_000).contains(&self.speed_hz) {
            return Err(KeyError::new(
                "spi.speed_hz",
                format!("must be in 10 kHz..20 MHz, got {}", self.speed_hz),
            ));
        }
        Ok(())
    }
}

/// Linux spidev: mode 2 (CPOL=1, CPHA=0), MSB first, 8-bit words.
#[cfg(target_os = "linux")]
pub struct SpidevTransport {
    dev: spidev::Spidev,
}

#[cfg(target_os = "linux")]
impl SpidevTransport {
    /// Open and configure the device node.
    pub fn open(path: &str, speed_hz: u32) -> Result<Self, DeviceError> {
        use spidev::{SpiModeFlags, Spidev, SpidevOptions};
        let mut dev = Spidev::open(path).map_err(|e| DeviceError::Open(format!("{path}: {e}")))?;
        let opts = SpidevOptions::new()
            .bits_per_word(8)
            .max_speed_hz(speed_hz)
            .mode(SpiModeFlags::SPI_MODE_2)
            .lsb_first(false)
            .build();
        dev.configure(&opts)
            .map_err(|e| DeviceError::Open(format!("{path}: configure mode 2: {e}")))?;
        Ok(Self { dev })
    }
}

#[cfg(target_os = "linux")]
impl SpiTransport for SpidevTransport {
    fn transfer(&mut self, tx: &[u8], rx: &mut [u8]) -> Result<(), TransferError> {
        let mut t = spidev::SpidevTransfer::read_write(tx, rx);
        Ok(self.dev.transfer(&mut t)?)
    }
}

/// A QUBE over any [`SpiTransport`]. Every frame's device ID is checked.
pub struct SpiBackend<T: SpiTransport> {
    bus: T,
    latency: SpiLatency,
    enable: bool,
    duty: i16,
    led: [u16; 3],
    rx: [u8; FRAME_LEN],
    frames: u64,
    stopped: bool,
}

impl<T: SpiTransport> SpiBackend<T> {
    /// Start-up: probe the ID (the data sheet's 2-byte mode-0 exchange), then Quanser's reset frame (mask 0x7F: LEDs off,
    /// encoders preset to 0, motor word 0x0000 = amplifier off, which clears a stall error),
    /// then a normal frame with the amplifier still off and the LED red.
    pub fn open(bus: T, latency: SpiLatency) -> Result<Self, DeviceError> {
        let mut b = Self {
            bus,
            latency,
            enable: false,
            duty: 0,
            led: [999, 0, 0],
            rx: [0; FRAME_LEN],
            frames: 0,
            stopped: false,
        };
        let mut id_rx = [0u8; 2];
        b.frames += 1;
        b.bus
            .transfer(&codec::ID_PROBE, &mut id_rx)
            .map_err(|e| DeviceError::Check(format!("SPI ID probe: {e}")))?;
        let id = codec::reply_id(&id_rx);
        if id != codec::DEVICE_ID {
            return Err(DeviceError::Check(codec::FrameError::BadId(id).to_string()));
        }
        b.exchange(&Command::reset())
            .map_err(|e| DeviceError::Open(e.to_string()))?;
        b.exchange(&Command::normal(false, 0, b.led))
            .map_err(|e| DeviceError::Open(e.to_string()))?;
        Ok(b)
    }

    fn xfer(&mut self, c: &Command) -> Result<(), DeviceError> {
        let tx = codec::encode(c);
        self.frames += 1;
        self.bus
            .transfer(&tx, &mut self.rx)
            .map_err(|e| DeviceError::Read(format!("SPI transfer: {e}")))
    }

    /// Exchange a frame and decode the reply (ID check).
    fn exchange(&mut self, c: &Command) -> Result<codec::Reply, DeviceError> {
        self.xfer(c)?;
        codec::decode(&self.rx).map_err(|e| DeviceError::Read(e.to_string()))
    }

    fn normal(&self) -> Command {
        Command::normal(
            self.enable,
            if self.enable { self.duty } else { 0 },
            self.led,
        )
    }

    fn to_sample(r: &codec::Reply) -> RawSample {
        RawSample {
            enc0: r.enc0,
            enc1: r.enc1,
            tach0_cps: Some(r.tach_cps),
            current_a: r.current_a,
            amp_fault: r.status.amp_fault,
            stall_detected: r.status.stall_detected,
            stall_error: r.status.stall_error,
            t_hw: None,
        }
    }

    /// Frames exchanged so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The latency option in use.
    pub fn latency(&self) -> SpiLatency {
        self.latency
    }

    /// The transport (tests: reach the emulated peer).
    pub fn transport(&self) -> &T {
        &self.bus
    }

    /// The transport, mutable.
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.bus
    }
}

impl<T: SpiTransport> QubeIo for SpiBackend<T> {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        let c = match self.latency {
            SpiLatency::OneFrame => self.normal(),
            SpiLatency::ReadThenWrite => Command::read(),
        };
        let r = self.exchange(&c)?;
        Ok(Self::to_sample(&r))
    }

    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        if !v_raw.is_finite() {
            self.duty = 0;
            let _ = self.exchange(&self.normal());
            return Err(DeviceError::Write(format!(
                "non-finite command {v_raw}; 0 V sent"
            )));
        }
        self.duty = codec::volts_to_duty(v_raw);
        if let Some(l) = led {
            self.led = l.map(codec::led_word);
        }
        self.stopped = false;
        match self.latency {
            SpiLatency::OneFrame => Ok(()),
            SpiLatency::ReadThenWrite => {
                let c = self.normal();
                self.exchange(&c)
                    .map(|_| ())
                    .map_err(|e| DeviceError::Write(e.to_string()))
            }
        }
    }

    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        if on {
            // 0 V goes out with (in fact before) the enable bit.
            self.duty = 0;
        }
        self.enable = on;
        let c = Command {
            mask: codec::mask::MOTOR | codec::mask::ENABLE,
            ..Command::normal(on, 0, self.led)
        };
        self.exchange(&c)
            .map(|_| ())
            .map_err(|e| DeviceError::Write(e.to_string()))
    }

    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        let m =
            if arm { codec::mask::ENC0 } else { 0 } | if pendulum { codec::mask::ENC1 } else { 0 };
        if m == 0 {
            return Ok(());
        }
        let c = Command {
            mask: m,
            ..Command::normal(self.enable, self.duty, self.led)
        };
        self.exchange(&c)
            .map(|_| ())
            .map_err(|e| DeviceError::Write(e.to_string()))
    }

    fn safe_stop(&mut self) {
        self.duty = 0;
        self.enable = false;
        self.led = [999, 0, 0];
        // Twice: a single frame could be lost to a glitch, and the call must be idempotent anyway.
        for _ in 0..2 {
            let _ = self.xfer(&Command::normal(false, 0, self.led));
        }
        self.stopped = true;
    }

    fn name(&self) -> &str {
        "spi"
    }
}

impl<T: SpiTransport> Drop for SpiBackend<T> {
    fn drop(&mut self) {
        if !self.stopped {
            self.safe_stop();
        }
    }
}
