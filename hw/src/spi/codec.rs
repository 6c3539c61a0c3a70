//! The QFLEX 2 Embedded 17-byte SPI frame, as pure functions (`QUBE_HARDWARE.md` 1.2.3-1.2.4).
//!
//! Host -> QUBE (MOSI): mode, padding, write mask, three big-endian LED words (0..999), two
//! 24-bit encoder presets, the motor word (bit 15 = amplifier enable, bits 14..0 = 15-bit
//! two's-complement duty x10 in -999..999). QUBE -> host (MISO): device ID 777, two 24-bit
//! signed encoders, the tachometer (bit 23 = direction, bits 22..0 = 40 MHz period), the
//! status byte and the current sense word. Nothing here does I/O, so every field is unit-tested
//! against the data sheet's tables without hardware.

/// Bytes in one full-duplex frame.
pub const FRAME_LEN: usize = 17;
/// The identification probe: mode 0 and the padding byte. The data sheet: in mode 0 only
/// bytes 0-1 are exchanged (the device ID comes back in them) and chip select may then go
/// high (`QUBE_HARDWARE.md` 1.2.3).
pub const ID_PROBE: [u8; 2] = [Mode::ReadId as u8, 0x00];
/// The device ID the QUBE returns in MISO bytes 0-1 (0x0309).
pub const DEVICE_ID: u16 = 777;
/// Largest duty magnitude (x10 percent) the motor word accepts.
pub const DUTY_MAX: i16 = 999;
/// Volts per duty unit: Quanser converts with `cmd = (int)(V * 625 / 15)`, so one unit is 24 mV
/// (full scale 999 ~ the 24 V supply, 625 = 15 V).
pub const VOLTS_PER_DUTY: f64 = 15.0 / 625.0;
/// Tachometer clock: 40 MHz; four encoder counts per channel-A period.
pub const TACH_COUNTS_PER_S_TIMES_PERIOD: f64 = 4.0 * 40.0e6;
/// The tachometer period field at (or near) zero speed.
pub const TACH_STOPPED: u32 = 0x7F_FFFF;
/// Offset of the current-sense word (offset binary).
pub const CURRENT_OFFSET: f64 = 8190.0;
/// Current-sense counts per ampere (data sheet; the value it gives is amperes, not mA).
pub const CURRENT_COUNTS_PER_A: f64 = 9828.0;

/// Write-mask bits (MOSI byte 2).
pub mod mask {
    /// Write the motor command (duty).
    pub const MOTOR: u8 = 0x01;
    /// Write the amplifier-enable bit.
    pub const ENABLE: u8 = 0x02;
    /// Write the red LED.
    pub const RED: u8 = 0x04;
    /// Write the green LED.
    pub const GREEN: u8 = 0x08;
    /// Write the blue LED.
    pub const BLUE: u8 = 0x10;
    /// Preset encoder 0.
    pub const ENC0: u8 = 0x20;
    /// Preset encoder 1.
    pub const ENC1: u8 = 0x40;
    /// All LEDs.
    pub const LEDS: u8 = RED | GREEN | BLUE;
    /// Quanser's normal frame: motor, enable and LEDs.
    pub const NORMAL: u8 = 0x1F;
    /// Quanser's reset frame: everything, encoders included.
    pub const RESET: u8 = 0x7F;
    /// A pure read: nothing is overwritten (data-sheet inference, `QUBE_HARDWARE.md` 1.2.3).
    pub const READ: u8 = 0x00;
}

/// MOSI byte 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// 0x00: only the device ID comes back; no setting changes.
    ReadId = 0x00,
    /// 0x01: full command packet.
    Full = 0x01,
}

/// Everything the host sends in one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Command {
    /// Read the ID only, or a full command.
    pub mode: Mode,
    /// Write mask (bit 7 is always sent as 0).
    pub mask: u8,
    /// Red, green, blue, each 0..999 (larger values are clamped when encoding).
    pub led: [u16; 3],
    /// Encoder presets (24-bit two's complement), applied only when the mask bit is set.
    pub enc_preset: [i32; 2],
    /// Amplifier enable (motor word bit 15).
    pub enable: bool,
    /// Duty x10 in -999..999 (clamped when encoding).
    pub duty: i16,
}

impl Command {
    /// Quanser's reset frame: mask 0x7F, LEDs 0, encoders preset to 0, motor word 0x0000
    /// (amplifier disabled, which also clears a stall error).
    pub fn reset() -> Self {
        Self {
            mode: Mode::Full,
            mask: mask::RESET,
            led: [0; 3],
            enc_preset: [0; 2],
            enable: false,
            duty: 0,
        }
    }
    /// A normal frame (mask 0x1F) with this enable, duty and LED.
    pub fn normal(enable: bool, duty: i16, led: [u16; 3]) -> Self {
        Self {
            mode: Mode::Full,
            mask: mask::NORMAL,
            led,
            enc_preset: [0; 2],
            enable,
            duty,
        }
    }
    /// A pure read frame (mask 0x00).
    pub fn read() -> Self {
        Self {
            mode: Mode::Full,
            mask: mask::READ,
            led: [0; 3],
            enc_preset: [0; 2],
            enable: false,
            duty: 0,
        }
    }
    /// The ID probe (mode 0).
    pub fn read_id() -> Self {
        Self {
            mode: Mode::ReadId,
            ..Self::read()
        }
    }
}

/// Status byte (MISO byte 11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Status {
    /// The amplifier reports a fault (over-temperature).
    pub amp_fault: bool,
    /// A stall is being detected (stalled with more than 5 V).
    pub stall_detected: bool,
    /// The stall lasted ~3 s: the QUBE disabled its amplifier.
    pub stall_error: bool,
}

impl Status {
    /// Decode the status byte.
    pub fn from_byte(b: u8) -> Self {
        Self {
            amp_fault: b & 0x01 != 0,
            stall_detected: b & 0x02 != 0,
            stall_error: b & 0x04 != 0,
        }
    }
    /// Encode the status byte.
    pub fn to_byte(self) -> u8 {
        self.amp_fault as u8 | (self.stall_detected as u8) << 1 | (self.stall_error as u8) << 2
    }
}

/// Everything the QUBE returns in one frame, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    /// Device ID (the QUBE-Servo 2's is checked on open).
    pub device_id: u16,
    /// Arm encoder, counts (sign-extended from 24 bits).
    pub enc0: i32,
    /// Pendulum encoder, counts.
    pub enc1: i32,
    /// The raw 24-bit tachometer word.
    pub tach_raw: u32,
    /// Tachometer in counts/s (0 when stopped).
    pub tach_cps: f64,
    /// Fault bits.
    pub status: Status,
    /// The raw current-sense word.
    pub current_raw: u16,
    /// Current in amperes, raw sign.
    pub current_a: f64,
}

/// Why a received frame is not usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The ID bytes are not 777: wiring, logic level, chip select or SPI mode is wrong.
    #[error(
        "SPI device ID is {0} (0x{0:04X}), expected 777: check wiring, logic level (pin 1), mode 2"
    )]
    BadId(u16),
}

/// Volts (device sign) to duty x10 the way Quanser does it: `(int)(V * 625/15)` (truncation
/// toward zero), then clamped to +-999. Non-finite input gives 0.
pub fn volts_to_duty(v: f64) -> i16 {
    if !v.is_finite() {
        return 0;
    }
    let d = (v * 625.0 / 15.0).trunc();
    d.clamp(-(DUTY_MAX as f64), DUTY_MAX as f64) as i16
}

/// Duty x10 to the (open-loop) volts it produces from the 24 V supply.
pub fn duty_to_volts(d: i16) -> f64 {
    d as f64 * VOLTS_PER_DUTY
}

/// The motor word: `((duty as u16) & 0x7FFF) | enable << 15`, duty clamped to +-999.
pub fn motor_word(enable: bool, duty: i16) -> u16 {
    let d = duty.clamp(-DUTY_MAX, DUTY_MAX);
    ((d as u16) & 0x7FFF) | ((enable as u16) << 15)
}

/// Inverse of [`motor_word`]: (enable, duty), sign-extending the 15-bit field.
pub fn decode_motor_word(w: u16) -> (bool, i16) {
    let enable = w & 0x8000 != 0;
    let mut d = (w & 0x7FFF) as i32;
    if d & 0x4000 != 0 {
        d -= 0x8000;
    }
    (enable, d as i16)
}

/// An LED intensity 0..1 as the 0..999 word (non-finite -> 0).
pub fn led_word(x: f32) -> u16 {
    if !x.is_finite() {
        return 0;
    }
    (x.clamp(0.0, 1.0) * 999.0).round() as u16
}

/// Sign-extend a 24-bit two's-complement value.
pub fn sign_extend_24(v: u32) -> i32 {
    let v = (v & 0xFF_FFFF) as i32;
    if v & 0x80_0000 != 0 {
        v - (1 << 24)
    } else {
        v
    }
}

/// Tachometer word to counts/s. Bit 23 = direction (0 = the data sheet's "counter-clockwise",
/// which is decreasing encoder-0 counts under the spec's sign analysis; bit 23 = 1 is taken as
/// positive, like the third-party library; confirm with `qube check`), bits 22..0 = period in
/// 25 ns ticks; a period of 0 or 0x7FFFFF means stopped.
pub fn tach_to_cps(raw: u32) -> f64 {
    let period = raw & TACH_STOPPED;
    if period == 0 || period == TACH_STOPPED {
        return 0.0;
    }
    let mag = TACH_COUNTS_PER_S_TIMES_PERIOD / period as f64;
    if raw & 0x80_0000 != 0 {
        mag
    } else {
        -mag
    }
}

/// Counts/s to the tachometer word (for the emulated peer): the inverse of [`tach_to_cps`] up
/// to period rounding; speeds below what the 23-bit period can express read as stopped.
pub fn cps_to_tach(cps: f64) -> u32 {
    if !cps.is_finite() || cps == 0.0 {
        return TACH_STOPPED;
    }
    let period = (TACH_COUNTS_PER_S_TIMES_PERIOD / cps.abs()).round();
    if period >= TACH_STOPPED as f64 {
        return TACH_STOPPED;
    }
    let period = (period as u32).max(1);
    if cps > 0.0 {
        period | 0x80_0000
    } else {
        period
    }
}

/// Current word to amperes: `(raw - 8190) / 9828`.
pub fn current_to_amps(raw: u16) -> f64 {
    (raw as f64 - CURRENT_OFFSET) / CURRENT_COUNTS_PER_A
}

/// Amperes to the current word (for the emulated peer), saturating at the word's range.
pub fn amps_to_current(a: f64) -> u16 {
    if !a.is_finite() {
        return CURRENT_OFFSET as u16;
    }
    (a * CURRENT_COUNTS_PER_A + CURRENT_OFFSET)
        .round()
        .clamp(0.0, u16::MAX as f64) as u16
}

fn put24(b: &mut [u8], v: i32) {
    let u = (v as u32) & 0xFF_FFFF;
    b[0] = (u >> 16) as u8;
    b[1] = (u >> 8) as u8;
    b[2] = u as u8;
}

fn get24(b: &[u8]) -> u32 {
    (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32
}

/// Encode the MOSI frame.
pub fn encode(c: &Command) -> [u8; FRAME_LEN] {
    let mut f = [0u8; FRAME_LEN];
    f[0] = c.mode as u8;
    f[1] = 0;
    f[2] = c.mask & 0x7F;
    for (i, &l) in c.led.iter().enumerate() {
        let l = l.min(999);
        f[3 + 2 * i] = (l >> 8) as u8;
        f[4 + 2 * i] = l as u8;
    }
    put24(&mut f[9..12], c.enc_preset[0]);
    put24(&mut f[12..15], c.enc_preset[1]);
    let w = motor_word(c.enable, c.duty);
    f[15] = (w >> 8) as u8;
    f[16] = w as u8;
    f
}

/// Decode a MOSI frame (what the emulated peer does).
pub fn decode_command(f: &[u8; FRAME_LEN]) -> Command {
    let w = (f[15] as u16) << 8 | f[16] as u16;
    let (enable, duty) = decode_motor_word(w);
    Command {
        mode: if f[0] == 0 { Mode::ReadId } else { Mode::Full },
        mask: f[2] & 0x7F,
        led: [
            (f[3] as u16) << 8 | f[4] as u16,
            (f[5] as u16) << 8 | f[6] as u16,
            (f[7] as u16) << 8 | f[8] as u16,
        ],
        enc_preset: [
            sign_extend_24(get24(&f[9..12])),
            sign_extend_24(get24(&f[12..15])),
        ],
        enable,
        duty,
    }
}

/// The device ID in MISO bytes 0-1.
pub fn reply_id(f: &[u8]) -> u16 {
    (f[0] as u16) << 8 | f[1] as u16
}

/// Decode a MISO frame, checking the device ID.
pub fn decode(f: &[u8; FRAME_LEN]) -> Result<Reply, FrameError> {
    let device_id = reply_id(f);
    if device_id != DEVICE_ID {
        return Err(FrameError::BadId(device_id));
    }
    let tach_raw = get24(&f[8..11]);
    let current_raw = (f[12] as u16) << 8 | f[13] as u16;
    Ok(Reply {
        device_id,
        enc0: sign_extend_24(get24(&f[2..5])),
        enc1: sign_extend_24(get24(&f[5..8])),
        tach_raw,
        tach_cps: tach_to_cps(tach_raw),
        status: Status::from_byte(f[11]),
        current_raw,
        current_a: current_to_amps(current_raw),
    })
}

/// Encode a MISO frame (what the emulated peer sends). Encoders wrap to 24 bits like the
/// device's counters.
pub fn encode_reply(
    enc0: i32,
    enc1: i32,
    tach_raw: u32,
    status: Status,
    current_raw: u16,
) -> [u8; FRAME_LEN] {
    let mut f = [0u8; FRAME_LEN];
    f[0] = (DEVICE_ID >> 8) as u8;
    f[1] = DEVICE_ID as u8;
    put24(&mut f[2..5], enc0);
    put24(&mut f[5..8], enc1);
    put24(&mut f[8..11], tach_raw as i32);
    f[11] = status.to_byte();
    f[12] = (current_raw >> 8) as u8;
    f[13] = current_raw as u8;
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motor_word_datasheet_example() {
        // 0x81F4 = enabled, +500 = 50 % duty ~ 12 V.
        assert_eq!(motor_word(true, 500), 0x81F4);
        assert_eq!(decode_motor_word(0x81F4), (true, 500));
        assert!((duty_to_volts(500) - 12.0).abs() < 1e-12);
        assert_eq!(volts_to_duty(12.0), 500);
    }

    #[test]
    fn motor_word_negative_and_limits() {
        // -500 in 15-bit two's complement is 0x8000 - 500 = 0x7E0C.
        assert_eq!(motor_word(false, -500), 0x7E0C);
        assert_eq!(motor_word(true, -500), 0xFE0C);
        assert_eq!(decode_motor_word(0xFE0C), (true, -500));
        assert_eq!(motor_word(true, 0), 0x8000);
        assert_eq!(motor_word(false, 0), 0x0000);
        assert_eq!(motor_word(true, 999), 0x83E7);
        assert_eq!(motor_word(true, 2000), 0x83E7, "clamped to 999");
        assert_eq!(decode_motor_word(motor_word(true, -2000)), (true, -999));
        for d in -999..=999 {
            for e in [false, true] {
                assert_eq!(decode_motor_word(motor_word(e, d)), (e, d));
            }
        }
    }

    #[test]
    fn volts_scaling_is_quanser_625_over_15() {
        assert_eq!(volts_to_duty(15.0), 625);
        assert_eq!(volts_to_duty(-15.0), -625);
        assert_eq!(volts_to_duty(10.0), 416); // 416.67 truncated, like the C cast
        assert_eq!(volts_to_duty(-10.0), -416);
        assert_eq!(volts_to_duty(0.02), 0);
        assert_eq!(volts_to_duty(24.0), 999); // 1000 clamped to 999
        assert_eq!(volts_to_duty(100.0), 999);
        assert_eq!(volts_to_duty(f64::NAN), 0);
        assert_eq!(volts_to_duty(f64::INFINITY), 0);
    }

    #[test]
    fn encode_reset_frame_byte_by_byte() {
        let f = encode(&Command::reset());
        assert_eq!(
            f,
            [0x01, 0x00, 0x7F, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x00, 0x00]
        );
    }

    #[test]
    fn encode_normal_frame_byte_by_byte() {
        let c = Command::normal(true, 500, [999, 500, 0]);
        let f = encode(&c);
        assert_eq!(f[0], 0x01);
        assert_eq!(f[1], 0x00);
        assert_eq!(f[2], 0x1F);
        assert_eq!(&f[3..9], &[0x03, 0xE7, 0x01, 0xF4, 0x00, 0x00]);
        assert_eq!(&f[9..15], &[0; 6]);
        assert_eq!(&f[15..17], &[0x81, 0xF4]);
        assert_eq!(decode_command(&f), c);
    }

    #[test]
    fn encode_presets_and_mask() {
        let c = Command {
            mode: Mode::Full,
            mask: mask::ENC0 | mask::ENC1 | 0x80,
            led: [1200, 0, 0],
            enc_preset: [-1, 0x123456],
            enable: false,
            duty: 0,
        };
        let f = encode(&c);
        assert_eq!(f[2], 0x60, "bit 7 is never sent");
        assert_eq!(&f[3..5], &[0x03, 0xE7], "LED clamped to 999");
        assert_eq!(&f[9..12], &[0xFF, 0xFF, 0xFF]);
        assert_eq!(&f[12..15], &[0x12, 0x34, 0x56]);
        let d = decode_command(&f);
        assert_eq!(d.enc_preset, [-1, 0x123456]);
        assert_eq!(encode(&Command::read_id())[0], 0x00);
        assert_eq!(encode(&Command::read())[2], 0x00);
    }

    #[test]
    fn mask_constants_match_datasheet() {
        assert_eq!(mask::MOTOR | mask::ENABLE | mask::LEDS, mask::NORMAL);
        assert_eq!(mask::NORMAL | mask::ENC0 | mask::ENC1, mask::RESET);
        assert_eq!(mask::ENC0 | mask::ENC1, 0b0110_0000);
        assert_eq!(mask::LEDS, 0b0001_1100);
    }

    #[test]
    fn led_words() {
        assert_eq!(led_word(1.0), 999);
        assert_eq!(led_word(0.5), 500);
        assert_eq!(led_word(0.0), 0);
        assert_eq!(led_word(2.0), 999);
        assert_eq!(led_word(-1.0), 0);
        assert_eq!(led_word(f32::NAN), 0);
    }

    fn miso(bytes: &[(usize, u8)]) -> [u8; FRAME_LEN] {
        let mut f = [0u8; FRAME_LEN];
        f[0] = 0x03;
        f[1] = 0x09;
        for &(i, b) in bytes {
            f[i] = b;
        }
        f
    }

    #[test]
    fn decode_id_check() {
        assert_eq!(0x0309, DEVICE_ID);
        assert!(decode(&miso(&[])).is_ok());
        let mut f = miso(&[]);
        f[0] = 0xFF;
        f[1] = 0xFF;
        assert_eq!(decode(&f), Err(FrameError::BadId(0xFFFF)));
        assert_eq!(decode(&[0u8; FRAME_LEN]), Err(FrameError::BadId(0)));
    }

    #[test]
    fn decode_encoders_24bit_signed() {
        let f = miso(&[
            (2, 0xFF),
            (3, 0xFF),
            (4, 0xFF),
            (5, 0x80),
            (6, 0x00),
            (7, 0x00),
        ]);
        let r = decode(&f).unwrap();
        assert_eq!(
            r.enc0, -1,
            "0xFFFFFF is -1 (not -0 as with the 0xFFFFFF-subtraction bug)"
        );
        assert_eq!(r.enc1, -(1 << 23));
        let f = miso(&[
            (2, 0x7F),
            (3, 0xFF),
            (4, 0xFF),
            (5, 0x00),
            (6, 0x08),
            (7, 0x00),
        ]);
        let r = decode(&f).unwrap();
        assert_eq!(r.enc0, (1 << 23) - 1);
        assert_eq!(r.enc1, 2048);
        assert_eq!(sign_extend_24(0xFFF800), -2048);
    }

    #[test]
    fn decode_tachometer() {
        // Stopped: 0x7FFFFF and 0 read as zero.
        assert_eq!(
            decode(&miso(&[(8, 0x7F), (9, 0xFF), (10, 0xFF)]))
                .unwrap()
                .tach_cps,
            0.0
        );
        assert_eq!(decode(&miso(&[])).unwrap().tach_cps, 0.0);
        assert_eq!(tach_to_cps(0xFF_FFFF), 0.0);
        // Period 40000 ticks (1 ms per channel-A period) -> 4 counts / 1 ms = 4000 counts/s.
        let p: u32 = 40_000;
        let f = miso(&[
            (8, 0x80 | (p >> 16) as u8),
            (9, (p >> 8) as u8),
            (10, p as u8),
        ]);
        assert!((decode(&f).unwrap().tach_cps - 4000.0).abs() < 1e-9);
        let f = miso(&[(8, (p >> 16) as u8), (9, (p >> 8) as u8), (10, p as u8)]);
        assert!((decode(&f).unwrap().tach_cps + 4000.0).abs() < 1e-9);
        // Round trip through the peer's encoder.
        for cps in [-50_000.0, -4000.0, -25.0, 25.0, 4000.0, 1.6e8] {
            let back = tach_to_cps(cps_to_tach(cps));
            assert!((back - cps).abs() / cps.abs() < 1e-3, "{cps} -> {back}");
        }
        assert_eq!(
            cps_to_tach(10.0),
            TACH_STOPPED,
            "below ~19 counts/s reads as stopped"
        );
    }

    #[test]
    fn decode_status_bits() {
        for b in 0u8..8 {
            let s = decode(&miso(&[(11, b)])).unwrap().status;
            assert_eq!(s.amp_fault, b & 1 != 0);
            assert_eq!(s.stall_detected, b & 2 != 0);
            assert_eq!(s.stall_error, b & 4 != 0);
            assert_eq!(s.to_byte(), b);
        }
    }

    #[test]
    fn decode_current() {
        let r = decode(&miso(&[(12, 0x1F), (13, 0xFE)])).unwrap();
        assert_eq!(r.current_raw, 8190);
        assert_eq!(r.current_a, 0.0);
        let raw = 8190 + 9828;
        let r = decode(&miso(&[(12, (raw >> 8) as u8), (13, raw as u8)])).unwrap();
        assert!((r.current_a - 1.0).abs() < 1e-12);
        assert!((current_to_amps(0) + 8190.0 / 9828.0).abs() < 1e-12);
        assert_eq!(amps_to_current(-0.5), (8190.0f64 - 4914.0) as u16);
    }

    #[test]
    fn reply_round_trip() {
        let s = Status {
            amp_fault: false,
            stall_detected: true,
            stall_error: false,
        };
        let f = encode_reply(
            -123_456,
            7_654_321,
            cps_to_tach(-3000.0),
            s,
            amps_to_current(0.25),
        );
        let r = decode(&f).unwrap();
        assert_eq!((r.enc0, r.enc1), (-123_456, 7_654_321));
        assert!((r.tach_cps + 3000.0).abs() < 0.1);
        assert_eq!(r.status, s);
        assert!((r.current_a - 0.25).abs() < 1e-4);
        // Encoders beyond 24 bits wrap like the counters.
        let r = decode(&encode_reply(1 << 23, 0, 0, Status::default(), 0)).unwrap();
        assert_eq!(r.enc0, -(1 << 23));
    }
}
