//! Deadline misses, explained: each miss is attributed to the tick [`Phase`] that took the
//! largest share of the period, logged (MCAP `/deadline_miss`) and counted per phase for the
//! run summary.
//!
//! A tick misses its deadline when it ends (after the post-write phase) later than one period
//! after its deadline. Its time line is `wake latency + read + estimate + decide + write +
//! prepare`, the tick's phases of [`crate::rt`] (`estimate` includes the validation; the
//! `guard` and `record` phases and the read's conversion, a few microseconds, are counted in
//! none); the phase with the largest duration is the one the miss is charged to. A wake-up that is
//! 1.5 ms late is the machine's doing even if the preparation then crosses the line; a
//! preparation of 1.8 ms after a 30 us wake-up is the controller's.
//!
//! What the loop does about a miss (the response, tested in `tests/runtime_deadline_miss.rs`):
//! * Always: the late command is written as soon as it is ready; until then the device holds
//!   the previous one (zero-order hold). The next tick's deadline stays on the original grid
//!   (`t0 + k Ts`), so the ticks behind a long stall run at once until the loop is back on it
//!   (they miss too: one *burst*). The runtime's host watchdog (`[safety] watchdog_ticks`)
//!   counts failed writes, not stalls: when a stalled loop runs again it writes again, and
//!   stopping the motor then would only drop the pendulum. What guards the motor *during* a
//!   stall is the device's own watchdog (`hw`: the driver's watchdog thread stops the motor
//!   after `watchdog_ticks x period_s` without a write; the HIL board's watchdog).
//! * A miss charged to `wake`, `read`, `estimate` or `write` (the machine, the device, the
//!   estimator every stack has): the supervisor *holds* its mode.
//! * A miss charged to `decide` or `prepare` while an optimisation-based controller (the
//!   swing-up or the balance controller, e.g. the MPC) is active: the supervisor *falls back*
//!   on the next tick exactly as for a controller over its time budget, logged with reason
//!   `deadline miss in <phase>`: to the stabiliser inside the catch window (a balance
//!   controller is then not re-engaged until the next swing-up), motor off (`fall`, then a new
//!   swing-up) outside it. The stabiliser and the tracker are fixed-cost laws and the last
//!   line of control: their misses are the machine's, and the supervisor holds.

use crate::telemetry::TickTiming;
use crate::types::Phase;
use serde::Serialize;

/// One deadline miss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MissEvent {
    /// Tick index.
    pub k: u64,
    /// Time of the tick \[s\].
    pub t: f64,
    /// The phase charged with the miss.
    pub phase: Phase,
    /// How far past its deadline (one period after the tick's own deadline) the tick ended
    /// \[ns\], from the phase durations.
    pub late_ns: i64,
    /// The tick's timing (every phase).
    pub timing: TickTiming,
}

/// Durations of the six phases of a tick \[ns\], in [`Phase::ALL`] order.
pub fn phase_durations(tm: &TickTiming) -> [i64; 6] {
    [
        tm.wake_ns.max(0),
        tm.read_ns as i64,
        tm.estimate_ns as i64,
        tm.control_ns as i64,
        tm.write_ns as i64,
        tm.post_write_ns as i64,
    ]
}

/// The phase with the largest duration (the first on a tie, in tick order).
pub fn attribute(tm: &TickTiming) -> Phase {
    let d = phase_durations(tm);
    let mut best = 0;
    for i in 1..d.len() {
        if d[i] > d[best] {
            best = i;
        }
    }
    Phase::ALL[best]
}

impl MissEvent {
    /// The miss of tick `k` with `timing` (its `total_ns` runs from the wake-up to the end of
    /// the write, the post-write phase follows), for a period of `ts_ns`.
    pub fn new(k: u64, t: f64, timing: TickTiming, ts_ns: i64) -> Self {
        let end = timing.wake_ns.max(0) + timing.total_ns as i64 + timing.post_write_ns as i64;
        Self {
            k,
            t,
            phase: attribute(&timing),
            late_ns: end - ts_ns,
            timing,
        }
    }
}

/// Misses counted per phase, the bursts they came in, and the worst one.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MissLog {
    counts: [u64; 6],
    bursts: u64,
    last_k: Option<u64>,
    worst: Option<MissEvent>,
}

impl MissLog {
    /// Count a miss (by phase, bursts, the worst).
    pub fn note(&mut self, e: MissEvent) {
        self.counts[e.phase.index()] += 1;
        // A miss right after a missed tick belongs to the same burst (one stall makes the
        // ticks behind it late as well, until the loop is back on its grid).
        let follows = e.k > 0 && self.last_k == Some(e.k - 1);
        if !follows {
            self.bursts += 1;
        }
        self.last_k = Some(e.k);
        match self.worst {
            Some(w) if w.late_ns >= e.late_ns => {}
            _ => self.worst = Some(e),
        }
    }

    /// Every miss counted.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Runs of consecutive missed ticks (one stall of the machine is one burst).
    pub fn bursts(&self) -> u64 {
        self.bursts
    }

    /// Misses charged to `p`.
    pub fn count(&self, p: Phase) -> u64 {
        self.counts[p.index()]
    }

    /// The latest-ending miss.
    pub fn worst(&self) -> Option<MissEvent> {
        self.worst
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timing(wake: i64, ph: [u32; 5]) -> TickTiming {
        TickTiming {
            wake_ns: wake,
            read_ns: ph[0],
            estimate_ns: ph[1],
            control_ns: ph[2],
            write_ns: ph[3],
            post_write_ns: ph[4],
            total_ns: ph[0] + ph[1] + ph[2] + ph[3] + 1_000,
            deadline_miss: true,
            ..TickTiming::default()
        }
    }

    #[test]
    fn the_largest_phase_is_charged() {
        // Each phase in turn the longest: the wake-up 1.5 ms late, or another phase 2 ms.
        for (i, &p) in Phase::ALL.iter().enumerate() {
            let mut ph = [5_000, 20_000, 30_000, 5_000, 20_000];
            let wake = if i == 0 { 1_500_000 } else { 30_000 };
            if i > 0 {
                ph[i - 1] = 2_000_000;
            }
            assert_eq!(attribute(&timing(wake, ph)), p, "{p}");
        }
        // The module's examples: a late wake-up is the machine's even if the preparation then
        // crosses the line; a 1.8 ms preparation after a 30 us wake-up is the controller's.
        let late_wake = timing(1_500_000, [5_000, 20_000, 30_000, 5_000, 600_000]);
        assert_eq!(attribute(&late_wake), Phase::Wake);
        let long_prep = timing(30_000, [5_000, 20_000, 30_000, 5_000, 1_800_000]);
        assert_eq!(attribute(&long_prep), Phase::Prepare);
        // A negative wake latency (clock granularity) never wins.
        assert_eq!(attribute(&timing(-5, [0, 0, 0, 0, 0])), Phase::Wake);
        assert_eq!(attribute(&timing(-5, [0, 1, 0, 0, 0])), Phase::Estimate);
    }

    #[test]
    fn lateness_counts_and_worst() {
        let ts = 2_000_000;
        let a = MissEvent::new(
            10,
            0.02,
            timing(1_950_000, [5_000, 20_000, 30_000, 5_000, 20_000]),
            ts,
        );
        // The end: the wake-up, 60 us of phases + 1 us of bookkeeping, 20 us of preparation.
        assert_eq!(a.late_ns, 1_950_000 + 61_000 + 20_000 - ts);
        assert_eq!(a.phase, Phase::Wake);
        let b = MissEvent::new(
            20,
            0.04,
            timing(20_000, [5_000, 20_000, 3_000_000, 5_000, 20_000]),
            ts,
        );
        let mut log = MissLog::default();
        log.note(a);
        log.note(b);
        log.note(MissEvent { k: 21, ..a });
        assert_eq!(log.total(), 3);
        assert_eq!(log.bursts(), 2, "ticks 10, then 20-21");
        assert_eq!(log.count(Phase::Wake), 2);
        assert_eq!(log.count(Phase::Decide), 1);
        assert_eq!(log.count(Phase::Prepare), 0);
        assert_eq!(log.worst().unwrap().k, 20);
    }
}
