//! What the loop benches share: a scenario's simulated plant and engine, and one tick of the
//! loop over them with its phases timed apart.

use qube_plant::device::QubeIo;
use qube_plant::sim::SimDevice;
use qube_runtime::rt::Engine;
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::Telemetry;
use std::time::{Duration, Instant};

/// The scenario's simulated plant, its amplifier enabled as `rt::run` enables it before the
/// first tick (a disabled amplifier drives nothing), and its engine without telemetry or
/// budgets.
pub fn sim_and_engine(sf: &ScenarioFile) -> (SimDevice, Engine) {
    let mut dev = sf.build_sim().unwrap();
    dev.set_enable(true).unwrap();
    let eng = sf.build_engine(Telemetry::disabled(), false).unwrap();
    (dev, eng)
}

/// The time of each phase of one tick.
#[derive(Debug, Clone, Copy)]
#[allow(dead_code)] // each bench reads the phases it times
pub struct TickTimes {
    /// `Engine::tick`: read to write (estimate, feedback, safety).
    pub read_to_write: Duration,
    /// `Engine::after_write`: the controller's preparation of the next sample.
    pub after_write: Duration,
    /// `Engine::finish_tick`: the record to telemetry (and the live tap).
    pub finish_tick: Duration,
}

/// Loop tick `k` as `rt::run` runs it: read, tick (with the simulator's true state for the
/// log if `truth`), write, after_write, finish_tick.
pub fn tick(dev: &mut SimDevice, eng: &mut Engine, k: u64, truth: bool) -> TickTimes {
    let raw = dev.read();
    let x = if truth { dev.true_state() } else { None };
    let t_in = Instant::now();
    let out = eng.tick(k, raw, x, t_in, 0, 0);
    let read_to_write = t_in.elapsed();
    let _ = dev.write(out.v_raw, None);
    let t_aw = Instant::now();
    eng.after_write();
    let after_write = t_aw.elapsed();
    let t_fin = Instant::now();
    eng.finish_tick(true, 0, 0, false);
    TickTimes {
        read_to_write,
        after_write,
        finish_tick: t_fin.elapsed(),
    }
}
