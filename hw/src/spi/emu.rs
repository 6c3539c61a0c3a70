//! An emulated QUBE-Servo 2 Embedded behind [`SpiTransport`]: it decodes each MOSI frame the
//! way the data sheet describes (mode, write mask, LEDs, encoder presets, motor word), drives
//! an [`EmuPlant`] in raw conventions (duty x 24 mV, raw counts, status bits) and answers with
//! the MISO frame of the same exchange.
//!
//! Time: with [`PeerClock::Stepped`] the plant advances by `dt` on every frame that writes the
//! motor (mask bit 0), i.e. once per control tick with either latency option, so closed-loop
//! tests run in simulated time, deterministically. [`PeerClock::RealTime`] advances by the
//! wall-clock time between frames. The reply is sampled *before* the frame's command takes
//! effect (on the wire the MISO encoder bytes leave before the motor bytes arrive).

use super::codec::{self, Command, Mode, Status, FRAME_LEN};
use super::{SpiTransport, TransferError};
use crate::emu::{EmuPlant, EmuPlantConfig};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

/// How the emulated plant's time advances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PeerClock {
    /// `dt` seconds per motor-writing frame.
    Stepped {
        /// Time step per frame \[s\].
        dt: f64,
    },
    /// Wall-clock time between frames (capped at 0.1 s per frame).
    RealTime,
}

/// What the peer saw, for assertions.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PeerLog {
    /// Frames exchanged.
    pub frames: u64,
    /// Mode-0 ID probes.
    pub id_probes: u64,
    /// Bytes in the last ID probe (the data sheet's probe is 2).
    pub probe_bytes: usize,
    /// Frames with the reset write mask.
    pub reset_frames: u64,
    /// Largest |raw volts| the amplifier applied.
    pub max_abs_applied_v: f64,
    /// Last motor word received (with mask bit 0 or 1 set).
    pub last_motor_word: u16,
    /// Last LED words written.
    pub led: [u16; 3],
}

/// Shared view of the emulated device (the test keeps one, the backend owns the peer).
#[derive(Clone)]
pub struct PeerHandle {
    plant: Arc<Mutex<EmuPlant>>,
    log: Arc<Mutex<PeerLog>>,
    bad_id: Arc<Mutex<Option<u16>>>,
}

impl PeerHandle {
    /// The emulated plant (state, fault injection).
    pub fn plant(&self) -> MutexGuard<'_, EmuPlant> {
        self.plant.lock().unwrap_or_else(|p| p.into_inner())
    }
    /// What the peer saw so far.
    pub fn log(&self) -> PeerLog {
        *self.log.lock().unwrap_or_else(|p| p.into_inner())
    }
    /// Make the peer answer with this device ID (None = the real 777): a wiring fault.
    pub fn set_bad_id(&self, id: Option<u16>) {
        *self.bad_id.lock().unwrap_or_else(|p| p.into_inner()) = id;
    }
}

/// The emulated QUBE on the SPI bus.
pub struct EmuSpiPeer {
    h: PeerHandle,
    clock: PeerClock,
    last: Option<Instant>,
}

impl EmuSpiPeer {
    /// A peer with a 24 V amplifier (the SPI duty cycle reaches the supply) unless `cfg` says otherwise.
    pub fn new(cfg: EmuPlantConfig, clock: PeerClock) -> (Self, PeerHandle) {
        let h = PeerHandle {
            plant: Arc::new(Mutex::new(EmuPlant::new(cfg))),
            log: Arc::new(Mutex::new(PeerLog::default())),
            bad_id: Arc::new(Mutex::new(None)),
        };
        (
            Self {
                h: h.clone(),
                clock,
                last: None,
            },
            h,
        )
    }

    /// The default SPI plant: like HIL but saturating at the 24 V supply.
    pub fn default_config() -> EmuPlantConfig {
        EmuPlantConfig {
            v_max: 24.0,
            ..Default::default()
        }
    }

    /// A handle on the emulated device (clone it before the backend takes the peer).
    pub fn handle(&self) -> PeerHandle {
        self.h.clone()
    }
}

impl SpiTransport for EmuSpiPeer {
    /// A 2-byte mode-0 exchange is the ID probe; anything else must be a 17-byte frame (whose
    /// mode 0 also answers only the ID, as the data sheet's chip may raise chip select after
    /// byte 1).
    fn transfer(&mut self, tx: &[u8], rx: &mut [u8]) -> Result<(), TransferError> {
        if tx.len() != rx.len() {
            return Err(TransferError::Lengths {
                tx: tx.len(),
                rx: rx.len(),
            });
        }
        let frame: &[u8; FRAME_LEN] = match tx.len() {
            2 if tx[0] == codec::Mode::ReadId as u8 => &[0; FRAME_LEN],
            FRAME_LEN => tx.try_into().map_err(|_| TransferError::Size(tx.len()))?,
            n => return Err(TransferError::Size(n)),
        };
        let c: Command = codec::decode_command(frame);
        let mut plant = self.h.plant.lock().map_err(|_| TransferError::Poisoned)?;
        let mut log = self.h.log.lock().map_err(|_| TransferError::Poisoned)?;
        log.frames += 1;
        let bad = *self.h.bad_id.lock().map_err(|_| TransferError::Poisoned)?;
        if c.mode == Mode::ReadId {
            log.id_probes += 1;
            log.probe_bytes = tx.len();
            rx.fill(0);
            let id = bad.unwrap_or(codec::DEVICE_ID);
            rx[0] = (id >> 8) as u8;
            rx[1] = id as u8;
            return Ok(());
        }
        if c.mask == codec::mask::RESET {
            log.reset_frames += 1;
        }
        // Sample first: the MISO bytes leave before the command bytes arrive.
        let s = plant.sample();
        let st = Status {
            amp_fault: s.amp_fault,
            stall_detected: s.stall_detected,
            stall_error: s.stall_error,
        };
        rx.copy_from_slice(&codec::encode_reply(
            s.enc0,
            s.enc1,
            codec::cps_to_tach(s.tach0_cps.unwrap_or(0.0)),
            st,
            codec::amps_to_current(s.current_a),
        ));
        if let Some(id) = bad {
            rx[0] = (id >> 8) as u8;
            rx[1] = id as u8;
        }
        use codec::mask as m;
        if c.mask & (m::MOTOR | m::ENABLE) != 0 {
            log.last_motor_word = codec::motor_word(c.enable, c.duty);
        }
        if c.mask & m::ENABLE != 0 {
            plant.set_enable(c.enable);
        }
        if c.mask & m::MOTOR != 0 {
            plant.set_voltage(codec::duty_to_volts(c.duty));
        }
        for (i, bit) in [m::RED, m::GREEN, m::BLUE].into_iter().enumerate() {
            if c.mask & bit != 0 {
                log.led[i] = c.led[i];
            }
        }
        plant.preset_encoders(
            (c.mask & m::ENC0 != 0).then_some(c.enc_preset[0]),
            (c.mask & m::ENC1 != 0).then_some(c.enc_preset[1]),
        );
        let dt = match self.clock {
            PeerClock::Stepped { dt } => {
                if c.mask & m::MOTOR != 0 {
                    dt
                } else {
                    0.0
                }
            }
            PeerClock::RealTime => {
                let now = Instant::now();
                let dt = self.last.map_or(0.0, |l| (now - l).as_secs_f64().min(0.1));
                self.last = Some(now);
                dt
            }
        };
        plant.advance(dt);
        log.max_abs_applied_v = log.max_abs_applied_v.max(plant.applied_voltage().abs());
        Ok(())
    }
}
