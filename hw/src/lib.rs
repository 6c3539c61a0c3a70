//! `qube-hw`: the real QUBE-Servo 2 behind [`qube_plant::device::QubeIo`].
//!
//! - [`hil`]: USB through Quanser's HIL library, loaded at run time (`libloading`).
//! - [`spi`]: the QFLEX 2 Embedded SPI frame codec, a spidev transport, an emulated SPI peer
//!   and the SPI backend (both latency options of the spec).
//! - [`safety`]: the driver's safety state machine, [`SafeDevice`], wrapping any backend.
//! - [`config`]: the scenario's `[device]` table ([`DeviceConfig`]) and [`open`] / [`open_safe`].
//! - [`emu`]: the raw-convention emulated plant behind the SPI peer and the emulated HIL
//!   library (`hw/emu-hil`); [`emu_hil`] finds or builds that library.
//!
//! Facts and their evidence: `../shared/hardware/QUBE_HARDWARE.md`.

#![warn(missing_docs)]
pub mod config;
pub mod emu;
pub mod emu_hil;
pub mod hil;
pub mod safety;
pub mod spi;

pub use config::{open, open_safe, AnyDevice, DeviceConfig, DeviceKind, UnknownDevice};
pub use hil::{HilBackend, HilConfig};
pub use safety::{FaultCause, SafeDevice, SafeState, SafetyConfig};
pub use spi::{SpiBackend, SpiConfig, SpiLatency};
