//! The real-time clock: absolute deadlines on `CLOCK_MONOTONIC` with
//! `clock_nanosleep(TIMER_ABSTIME)` (no drift: each deadline is `t0 + k Ts`, not "now + Ts"),
//! plus the optional process set-up (SCHED_FIFO, mlockall) that makes the deadlines hold.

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

/// What the real-time set-up achieved, for the run's messages.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtSetup {
    pub fifo: Option<i32>,
    pub mlocked: bool,
    /// Human-readable explanations of what could not be done and why.
    pub notes: Vec<String>,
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
}
