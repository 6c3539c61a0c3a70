//! The real-time clock: absolute deadlines on `CLOCK_MONOTONIC` with
//! `clock_nanosleep(TIMER_ABSTIME)` (no drift: each deadline is `t0 + k Ts`, not "now + Ts"),
//! plus the optional thread set-up (CPU pinning, SCHED_FIFO, mlockall, a pre-touched stack)
//! that makes the deadlines hold.
//!
//! [`Waker`] sleeps to a margin *before* the deadline and spins the rest of the way: the
//! kernel's timer wake-up (interrupt, scheduler, a vCPU's exit from halt) costs tens of
//! microseconds with a long tail, a spin on the clock costs nothing but the margin's CPU time.
//! The margin (`[realtime] spin_margin_us`) is chosen from the measured distribution of the
//! sleep's own overshoot (`qube rt-check` prints it; figures in `docs/benchmarks.md`).

/// Nanoseconds on `CLOCK_MONOTONIC`.
#[inline]
#[allow(clippy::unnecessary_cast)] // time_t / c_long are not i64 on every target
pub fn now_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64
}

/// Sleep until the absolute `CLOCK_MONOTONIC` time `deadline_ns` (returns at once if it has
/// passed). Retries on EINTR, so a signal does not shorten the period.
#[inline]
pub fn sleep_until_ns(deadline_ns: i64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if r != libc::EINTR {
            break;
        }
    }
}

/// One wake-up of [`Waker::wait_until`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WakeUp {
    /// When the loop got going, relative to the deadline \[ns\] (>= 0 up to clock resolution;
    /// the wake-up latency).
    pub latency_ns: i64,
    /// How late the sleep itself returned, relative to the time it was asked to end (the
    /// deadline minus the margin) \[ns\]: the margin must cover this for the spin to absorb it.
    pub sleep_overshoot_ns: i64,
    /// The sleep returned after the deadline although a spin margin was set: the spin could
    /// not help (always false without a margin).
    pub overslept: bool,
}

/// Waits for absolute deadlines: `clock_nanosleep(TIMER_ABSTIME)` to `deadline - margin`,
/// then a spin on `CLOCK_MONOTONIC` to the deadline (bounded by the margin: a sleep that
/// returns late spins less, one that returns after the deadline not at all).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Waker {
    margin_ns: i64,
}

impl Waker {
    /// `margin_ns` = 0: sleep to the deadline, no spin.
    pub fn new(margin_ns: i64) -> Self {
        Self {
            margin_ns: margin_ns.max(0),
        }
    }

    /// The spin margin \[ns\]: the sleep ends this early and the rest is spun.
    pub fn margin_ns(&self) -> i64 {
        self.margin_ns
    }

    /// Wait until `deadline_ns` (`CLOCK_MONOTONIC`); returns at once when it has passed.
    #[inline]
    pub fn wait_until(&self, deadline_ns: i64) -> WakeUp {
        let target = deadline_ns - self.margin_ns;
        sleep_until_ns(target);
        let woke = now_ns();
        let mut t = woke;
        while t < deadline_ns {
            std::hint::spin_loop();
            t = now_ns();
        }
        WakeUp {
            latency_ns: t - deadline_ns,
            sleep_overshoot_ns: woke - target,
            overslept: self.margin_ns > 0 && woke > deadline_ns,
        }
    }
}

/// Minor and major page faults of the calling thread so far (`getrusage(RUSAGE_THREAD)`).
pub fn thread_page_faults() -> (u64, u64) {
    // SAFETY: rusage is plain data; valid pointer.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: plain syscall on the calling thread.
    let r = unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut u) };
    if r != 0 {
        return (0, 0);
    }
    (u.ru_minflt as u64, u.ru_majflt as u64)
}

/// Write `T::default()` into every slot of `v`'s spare capacity (its length stays): the
/// pages of a preallocated buffer are then present before the loop pushes into it, with or
/// without `mlockall`. Not for the tick.
pub fn prefault_spare<T: Default>(v: &mut Vec<T>) {
    for slot in v.spare_capacity_mut() {
        slot.write(T::default());
    }
}

/// Bytes of the loop thread's stack touched at start-up (beside `mlockall`, which locks what
/// is mapped but only when granted): the tick's deepest call chain stays far inside this.
pub const PREFAULT_STACK_BYTES: usize = 256 * 1024;

/// Touch [`PREFAULT_STACK_BYTES`] of the calling thread's stack so that its pages are
/// present before the first tick.
#[inline(never)]
pub fn prefault_stack() {
    let mut buf = [0u8; PREFAULT_STACK_BYTES];
    // Write one byte per page through a black box: the compiler may not elide it.
    for i in (0..buf.len()).step_by(4096) {
        buf[i] = 1;
    }
    std::hint::black_box(&mut buf);
}

/// What the real-time set-up achieved, for the run's messages.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtSetup {
    /// The SCHED_FIFO priority granted (`None`: the default scheduler).
    pub fifo: Option<i32>,
    /// Memory was locked (`mlockall`).
    pub mlocked: bool,
    /// The CPU the loop thread is pinned to.
    pub cpu: Option<usize>,
    /// Human-readable explanations of what could not be done and why.
    pub notes: Vec<String>,
}

/// Set up the calling thread as the loop thread: SCHED_FIFO at `priority`, `mlockall` for
/// the process, pin it to `cpu`, then touch its stack. Each step that is not permitted is
/// skipped with a note saying what is missing; the loop still runs.
///
/// `pin_without_fifo` false: pin only when SCHED_FIFO was granted. Under the default
/// scheduler a pinned loop must wait for its one CPU behind whatever else runs there, where
/// an unpinned one takes the first CPU that frees (measured: `docs/benchmarks.md`).
pub fn setup_loop_thread(
    cpu: Option<usize>,
    pin_without_fifo: bool,
    priority: Option<i32>,
    mlock: bool,
) -> RtSetup {
    let mut s = setup_realtime(priority, mlock);
    let cpu = match cpu {
        Some(c) if s.fifo.is_none() && !pin_without_fifo => {
            s.notes.push(format!(
                "not pinned to CPU {c}: without SCHED_FIFO a pinned loop waits behind every \
                 other task on that CPU (set `[realtime] cpu = {c}` to pin anyway)"
            ));
            None
        }
        c => c,
    };
    if let Some(c) = cpu {
        match super::placement::pin_current_thread(c) {
            Ok(()) => s.cpu = Some(c),
            Err(e) => s.notes.push(format!(
                "cannot pin the loop thread to CPU {c} ({e}); it runs where the scheduler puts it"
            )),
        }
    }
    prefault_stack();
    s
}

/// Try SCHED_FIFO at `priority` for the calling thread and `mlockall` for the process. Both
/// need privileges (CAP_SYS_NICE / CAP_IPC_LOCK or matching rlimits); without them the loop
/// still runs, with a clear note saying what is missing.
pub fn setup_realtime(priority: Option<i32>, mlock: bool) -> RtSetup {
    let mut s = RtSetup::default();
    if let Some(p) = priority {
        let param = libc::sched_param { sched_priority: p };
        // SAFETY: plain syscall on the calling thread with a valid sched_param.
        let r =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if r == 0 {
            s.fifo = Some(p);
        } else {
            s.notes.push(format!(
                "SCHED_FIFO priority {p} not permitted ({}); running with the default scheduler \
                 (grant CAP_SYS_NICE or set `ulimit -r` / rtprio in limits.conf)",
                std::io::Error::from_raw_os_error(r)
            ));
        }
    }
    if mlock {
        // SAFETY: plain syscall.
        let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if r == 0 {
            s.mlocked = true;
        } else {
            s.notes.push(format!(
                "mlockall not permitted ({}); pages may fault during the run \
                 (grant CAP_IPC_LOCK or raise `ulimit -l`)",
                std::io::Error::last_os_error()
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absolute_sleep_reaches_its_deadline() {
        let t0 = now_ns();
        let d = t0 + 3_000_000;
        sleep_until_ns(d);
        let t1 = now_ns();
        assert!(t1 >= d, "woke {} ns early", d - t1);
        // A deadline in the past returns at once.
        let t2 = now_ns();
        sleep_until_ns(t0);
        assert!(now_ns() - t2 < 50_000_000);
    }

    #[test]
    fn waker_never_returns_before_the_deadline() {
        for margin in [0, 200_000] {
            let w = Waker::new(margin);
            let t0 = now_ns();
            for k in 1..=20 {
                let d = t0 + k * 1_000_000;
                let up = w.wait_until(d);
                let t = now_ns();
                assert!(t >= d, "margin {margin}: returned {} ns early", d - t);
                assert!(up.latency_ns >= 0);
                assert_eq!(up.overslept, margin > 0 && up.sleep_overshoot_ns > margin);
            }
        }
        // A passed deadline: at once, no spin.
        let up = Waker::new(100_000).wait_until(now_ns() - 5_000_000);
        assert!(up.latency_ns >= 5_000_000 && up.overslept);
    }

    #[test]
    fn page_faults_are_counted_per_thread() {
        let (a, _) = thread_page_faults();
        // Touch 4 MiB of fresh heap: at least some of its pages fault on this thread.
        let v = std::hint::black_box(vec![1u8; 4 << 20]);
        let (b, _) = thread_page_faults();
        assert!(b > a, "{a} -> {b}");
        drop(v);
        prefault_stack();
    }
}
