//! The hardware backends against their emulators (HIL library, SPI peer) and every rule of
//! the driver's safety state machine against a scripted device. One test binary for all of
//! them (linking is what a test binary costs).

mod hil;
mod safety;
mod spi;
