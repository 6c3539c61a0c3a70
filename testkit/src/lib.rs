//! Test support shared by the workspace's tests; a dev-dependency only, never linked into the
//! product.
//!
//! [`CountingAlloc`] is the global allocator of the no-allocation tests (the real-time paths:
//! simulator step, estimators, QP solvers, SQP iteration, MPC tick, the loop). It counts the
//! allocations and reallocations **of each thread separately**, so a test measures only its
//! own thread: the harness's threads and the other tests running in parallel never leak into
//! a count, and no test needs a lock. The hot paths it guards are single-threaded by design.
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;
//!
//! let before = qube_testkit::thread_allocations();
//! solver.solve(&qp, None, &mut sol);
//! assert_eq!(qube_testkit::thread_allocations() - before, 0);
//! ```
//!
//! [`mcap_bytes`] cuts and damages MCAP files at the byte level for the log readers' tests;
//! [`replan_states`] draws the re-plan figures' state sets.

#![warn(missing_docs)]
pub mod mcap_bytes;
pub mod replan_states;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    // Const-initialised and without a destructor: reading it from inside the allocator never
    // allocates or recurses.
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

/// The system allocator, counting `alloc` and `realloc` calls per thread.
pub struct CountingAlloc;

#[inline]
fn note() {
    // `try_with`: during thread teardown the slot may be gone; those allocations are not a
    // test's.
    let _ = COUNT.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every call is forwarded unchanged to `System`; counting touches only a
// thread-local `Cell`.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations (and reallocations) made so far by the calling thread. Only meaningful in a
/// binary whose `#[global_allocator]` is [`CountingAlloc`]; elsewhere it stays 0.
pub fn thread_allocations() -> usize {
    COUNT.with(|c| c.get())
}

/// Run `f` and return its result with the number of allocations the calling thread made.
pub fn allocations_in<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = thread_allocations();
    let r = f();
    (r, thread_allocations() - before)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static GLOBAL: CountingAlloc = CountingAlloc;

    #[test]
    fn counts_this_thread_only() {
        let (v, n) = allocations_in(|| std::hint::black_box(Vec::<u8>::with_capacity(64)));
        assert_eq!(n, 1);
        drop(v);
        let ((), n) = allocations_in(|| {
            std::thread::scope(|s| {
                s.spawn(|| std::hint::black_box(vec![0u8; 1000]));
            })
        });
        // Spawning allocates on this thread (a few), the child's vector does not count here.
        let ((), child) = allocations_in(|| {
            let h = std::thread::spawn(|| allocations_in(|| std::hint::black_box(vec![1u8; 10])).1);
            assert_eq!(h.join().unwrap(), 1);
        });
        assert!(n >= 1 && child >= 1, "{n} {child}");
        let ((), none) = allocations_in(|| {
            let x = std::hint::black_box(3.0f64).sqrt();
            std::hint::black_box(x);
        });
        assert_eq!(none, 0);
    }
}
