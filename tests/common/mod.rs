//! Helpers shared by the workspace tests (each test crate that needs one says `mod common;`).

use qube_plant::device::QubeIo;
use qube_runtime::rt::Engine;
use std::time::Instant;

/// One tick of `eng` against `dev` as the loop runs it (read, tick, write, post-write, finish),
/// returning the allocations the engine's phases made on this thread (the device's read and
/// write are not counted). Needs `qube_testkit::CountingAlloc` as the global allocator.
pub fn counted_tick<D: QubeIo>(dev: &mut D, eng: &mut Engine, k: u64) -> usize {
    let raw = dev.read();
    let ts = dev.true_state();
    let t = Instant::now();
    let a0 = qube_testkit::thread_allocations();
    let out = eng.tick(k, raw, ts, t, 0, 0);
    let a1 = qube_testkit::thread_allocations();
    let _ = dev.write(out.v_raw, out.led);
    let a2 = qube_testkit::thread_allocations();
    eng.after_write();
    eng.finish_tick(true, 0, 0, false);
    let a3 = qube_testkit::thread_allocations();
    (a1 - a0) + (a3 - a2)
}
