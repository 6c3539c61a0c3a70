//! [`SimDevice`]: the simulator behind the [`QubeIo`] trait, in the device's *raw* conventions,
//! so the control loop runs unchanged against the simulator and against hardware.
//!
//! - `read()` advances the physics by one period `Ts` with the last written voltage and then
//!   returns the sample at the end of the period: the loop `read -> compute -> write` sees the
//!   same zero-order-hold timing as with a hardware-clocked device (with zero computation
//!   delay; add `delay_samples` in the [`SimConfig`](super::SimConfig) to model one);
//! - voltages are raw (`V_raw = volt_sign V_model`, inverted by default), clipped to
//!   `+-DEVICE_CLIP_V` like the HIL analog output, and 0 V while the amplifier is disabled;
//! - encoders are raw counts (`SignMap`), relative to the last `zero_encoders`;
//! - the amplifier starts disabled and the LED red, as after `safe_stop`.

use super::Simulator;
use crate::device::{DeviceError, QubeIo, RawSample};

/// The HIL analog output range: the device clips the motor command to +-15 V.
pub const DEVICE_CLIP_V: f64 = 15.0;

/// The simulator as a device. See the module documentation.
#[derive(Debug)]
pub struct SimDevice {
    sim: Simulator,
    enabled: bool,
    /// Last commanded raw voltage (before the device clip).
    v_raw: f64,
    led: [f32; 3],
    /// Raw counts that read as zero (set by `zero_encoders`).
    zero: [i32; 2],
}

impl SimDevice {
    /// Wrap a simulator; the amplifier starts disabled.
    pub fn new(sim: Simulator) -> Self {
        Self {
            sim,
            enabled: false,
            v_raw: 0.0,
            led: [1.0, 0.0, 0.0],
            zero: [0, 0],
        }
    }

    /// The simulator (true state, parameters, time).
    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }

    /// Mutable access, e.g. to install a disturbance or reset.
    pub fn simulator_mut(&mut self) -> &mut Simulator {
        &mut self.sim
    }

    /// Whether the amplifier is enabled.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The LED colour last written.
    pub fn led(&self) -> [f32; 3] {
        self.led
    }

    /// The raw voltage the amplifier puts out now (clip and enable applied).
    pub fn output_raw(&self) -> f64 {
        if self.enabled {
            self.v_raw.clamp(-DEVICE_CLIP_V, DEVICE_CLIP_V)
        } else {
            0.0
        }
    }

    pub(crate) fn offset(&self, raw: RawSample) -> RawSample {
        RawSample {
            enc0: raw.enc0.wrapping_sub(self.zero[0]),
            enc1: raw.enc1.wrapping_sub(self.zero[1]),
            ..raw
        }
    }
}

impl QubeIo for SimDevice {
    fn read(&mut self) -> Result<RawSample, DeviceError> {
        let v_model = self.sim.config().sign_map.volts_to_model(self.output_raw());
        self.sim.step(v_model);
        Ok(self.offset(self.sim.raw()))
    }

    fn write(&mut self, v_raw: f64, led: Option<[f32; 3]>) -> Result<(), DeviceError> {
        if !v_raw.is_finite() {
            return Err(DeviceError::Write(format!("non-finite voltage {v_raw}")));
        }
        self.v_raw = v_raw;
        if let Some(c) = led {
            self.led = c;
        }
        Ok(())
    }

    fn set_enable(&mut self, on: bool) -> Result<(), DeviceError> {
        self.enabled = on;
        if !on {
            self.v_raw = 0.0;
        }
        Ok(())
    }

    fn zero_encoders(&mut self, arm: bool, pendulum: bool) -> Result<(), DeviceError> {
        let raw = self.sim.raw();
        if arm {
            self.zero[0] = raw.enc0;
        }
        if pendulum {
            self.zero[1] = raw.enc1;
        }
        Ok(())
    }

    fn safe_stop(&mut self) {
        self.v_raw = 0.0;
        self.enabled = false;
        self.led = [1.0, 0.0, 0.0];
    }

    fn name(&self) -> &str {
        "sim"
    }

    fn true_state(&self) -> Option<[f64; 4]> {
        let x = self.sim.state();
        Some([x[0], x[1], x[2], x[3]])
    }
}
