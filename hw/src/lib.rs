//! `qube-hw`: the real QUBE-Servo 2 behind [`qube_plant::device::QubeIo`].
//!
//! - [`spi`]: the QFLEX 2 Embedded SPI frame codec, a spidev transport, an emulated SPI peer
//!   and the SPI backend (both latency options of the spec).
//! - [`emu`]: the raw-convention emulated plant the SPI peer and the emulated HIL library share.
//!
//! Facts and their evidence: `../shared/hardware/QUBE_HARDWARE.md`.

pub mod emu;
pub mod spi;
