//! The machine check (`qube rt-check`), what `cyclictest` is for RT kernels: before the
//! pendulum depends on it, run the loop's timing path — the same loop thread set-up
//! ([`super::on_loop_thread`]: CPU, SCHED_FIFO, mlockall, pre-touched stack), the same
//! [`Waker`](super::clock::Waker) and the same deadline-miss rule — without a device, for a
//! while, and report:
//!
//! * the wake-up latency distribution (p50 / p99 / p99.9 / max, a histogram) and the sleep's
//!   own overshoot (what the spin margin must cover), the deadline misses;
//! * what the set-up achieved (SCHED_FIFO, mlockall, the CPU) and the loop thread's page
//!   faults;
//! * the machine: CPU frequency governor and scaling, SMT siblings of the loop's CPU,
//!   `isolcpus` / `nohz_full`, the kernel's preemption model, virtualisation, load;
//!   "not available" where the kernel does not expose it (as in most VMs);
//! * a [`verdict`] for the loop's rate with the margin it leaves, and concrete [`advice`].
//!
//! `--load-us` adds a busy compute of that length to every tick (a stand-in for the
//! controller), so the misses count what a tick of that cost would see.

use super::clock::{self, prefault_spare};
use super::placement::CpuSet;
use super::{is_deadline_miss, percentile, RtOptions};
use qube_plant::files::KeyError;
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

/// The wake-up latency p99 a machine must reach for the verdict "ready" \[us\] (issue 21's
/// target on the 2-core lab PC kind).
pub const TARGET_WAKE_P99_US: f64 = 50.0;
/// The deadline-miss rate a machine must stay within for "ready", per 10 000 ticks.
pub const TARGET_MISSES_PER_10K: f64 = 1.0;
/// Above this miss rate (per 10 000 ticks) the machine is unfit.
pub const UNFIT_MISSES_PER_10K: f64 = 10.0;

/// What to check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckOptions {
    /// How long \[s\].
    pub duration_s: f64,
    /// The loop period \[s\] (the QUBE's 2 ms).
    pub ts: f64,
    /// The loop's real-time set-up (as in a scenario's `[realtime]`).
    pub rt: RtOptions,
    /// A busy compute on every tick \[us\] (0: wake-up only).
    pub load_us: f64,
}

/// The machine check could not run.
#[derive(Debug, thiserror::Error)]
pub enum RtCheckError {
    /// An option out of range: the option (`--duration`, `period`) and the problem.
    #[error("{option}: {problem}")]
    Option {
        /// The option as the command line spells it.
        option: &'static str,
        /// What is wrong with its value.
        problem: String,
    },
    /// A `[realtime]` value out of range.
    #[error("[realtime] {0}")]
    Realtime(#[source] KeyError),
    /// The operating system refused to tell which CPUs the process may use.
    #[error("cannot read the CPU affinity: {0}")]
    Affinity(#[source] std::io::Error),
    /// The loop thread could not be run.
    #[error(transparent)]
    Thread(#[from] super::RtError),
}

impl CheckOptions {
    /// Check the options' ranges (the message names the option).
    pub fn validate(&self) -> Result<(), RtCheckError> {
        use qube_plant::limits::short;
        let bad = |option, problem| Err(RtCheckError::Option { option, problem });
        if !(self.ts > 0.0 && self.ts <= 1.0) {
            return bad(
                "period",
                format!("must be in (0, 1] s, got {}", short(self.ts)),
            );
        }
        if !(self.duration_s >= self.ts && self.duration_s <= 24.0 * 3600.0) {
            return bad(
                "--duration",
                format!(
                    "must be in [{}, 86400] s, got {}",
                    self.ts,
                    short(self.duration_s)
                ),
            );
        }
        if !(self.load_us >= 0.0 && self.load_us < self.ts * 1e6) {
            return bad(
                "--load-us",
                format!(
                    "must be in [0, {}) us, got {}",
                    self.ts * 1e6,
                    short(self.load_us)
                ),
            );
        }
        self.rt.validate(self.ts).map_err(RtCheckError::Realtime)
    }
}

/// Percentiles of a latency sample \[us\].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct LatencyStats {
    /// Samples.
    pub n: u64,
    /// Mean \[us\].
    pub mean_us: f64,
    /// Median \[us\].
    pub p50_us: f64,
    /// 99th percentile \[us\].
    pub p99_us: f64,
    /// 99.9th percentile \[us\].
    pub p999_us: f64,
    /// Largest \[us\].
    pub max_us: f64,
}

impl LatencyStats {
    /// From samples in nanoseconds (sorts a copy; not for the tick).
    pub fn from_ns(samples: &[i64]) -> Self {
        let mut v: Vec<f64> = samples.iter().map(|&n| n as f64 * 1e-3).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        Self::from_sorted_us(&v)
    }

    /// From samples in microseconds, sorted ascending.
    pub fn from_sorted_us(v: &[f64]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        Self {
            n: v.len() as u64,
            mean_us: v.iter().sum::<f64>() / v.len() as f64,
            p50_us: percentile(v, 50.0),
            p99_us: percentile(v, 99.0),
            p999_us: percentile(v, 99.9),
            max_us: v[v.len() - 1],
        }
    }
}

/// One bin of the latency histogram: `[lo_us, hi_us)` (`hi_us` None: no upper edge).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HistogramBin {
    /// Lower edge \[us\].
    pub lo_us: f64,
    /// Upper edge \[us\] (`None`: the last, open bin).
    pub hi_us: Option<f64>,
    /// Samples in the bin.
    pub count: u64,
}

/// Edges of the histogram \[us\], roughly logarithmic (1-2-5).
pub const HISTOGRAM_EDGES_US: [f64; 14] = [
    0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0,
];

/// The histogram of samples in nanoseconds over [`HISTOGRAM_EDGES_US`] (negative samples,
/// clock granularity, count in the first bin).
pub fn histogram(samples_ns: &[i64]) -> Vec<HistogramBin> {
    let e = HISTOGRAM_EDGES_US;
    let mut counts = [0u64; HISTOGRAM_EDGES_US.len()];
    for &s in samples_ns {
        let us = s as f64 * 1e-3;
        let i = e.iter().rposition(|&lo| us >= lo).unwrap_or(0);
        counts[i] += 1;
    }
    (0..e.len())
        .map(|i| HistogramBin {
            lo_us: e[i],
            hi_us: e.get(i + 1).copied(),
            count: counts[i],
        })
        .collect()
}

/// The measured part of the check.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimingRun {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks that ended after their deadline.
    pub deadline_misses: u64,
    /// Wake-up latency: from the deadline to the moment the loop runs.
    pub wake: LatencyStats,
    /// The wake-up latency as a histogram.
    pub wake_histogram: Vec<HistogramBin>,
    /// How late the sleep returned relative to `deadline - spin margin`.
    pub sleep_overshoot: LatencyStats,
    /// Sleeps that returned after the deadline (the spin could not absorb them).
    pub overslept: u64,
    /// SCHED_FIFO priority asked for, and granted.
    pub fifo_requested: Option<i32>,
    /// The priority granted (`None`: the default scheduler).
    pub fifo: Option<i32>,
    /// mlockall asked for, and granted.
    pub mlock_requested: bool,
    /// Memory was locked.
    pub mlocked: bool,
    /// The CPU the loop thread was pinned to.
    pub cpu: Option<usize>,
    /// The wake-up's spin margin \[us\]: the sleep ends this early and the rest is spun.
    pub spin_margin_us: f64,
    /// The busy compute of each tick \[us\] (the option).
    pub load_us: f64,
    /// Minor and major page faults of the loop thread during the ticks.
    pub minor_faults: u64,
    /// Major page faults of the loop thread (disk reads).
    pub major_faults: u64,
    /// What the set-up could not do, and why.
    pub notes: Vec<String>,
}

/// Run the loop's timing path for `opts.duration_s` (or until `stop`).
pub fn run_timing(opts: &CheckOptions, stop: &AtomicBool) -> Result<TimingRun, RtCheckError> {
    opts.validate()?;
    let ts_ns = (opts.ts * 1e9).round() as i64;
    let n = (opts.duration_s / opts.ts).round() as usize;
    let load_ns = (opts.load_us * 1e3).round() as i64;
    let mut wake = Vec::with_capacity(n);
    let mut over = Vec::with_capacity(n);
    prefault_spare(&mut wake);
    prefault_spare(&mut over);
    let waker = opts.rt.waker();
    super::on_loop_thread(&opts.rt, move |setup| {
        let mut misses = 0u64;
        let mut overslept = 0u64;
        let f0 = clock::thread_page_faults();
        let t0 = clock::now_ns() + ts_ns;
        for k in 0..n {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let deadline = t0 + k as i64 * ts_ns;
            let up = waker.wait_until(deadline);
            if load_ns > 0 {
                let until = clock::now_ns() + load_ns;
                while clock::now_ns() < until {
                    std::hint::spin_loop();
                }
            }
            misses += u64::from(is_deadline_miss(clock::now_ns(), deadline, ts_ns));
            overslept += u64::from(up.overslept);
            wake.push(up.latency_ns);
            over.push(up.sleep_overshoot_ns);
        }
        let f1 = clock::thread_page_faults();
        TimingRun {
            ticks: wake.len() as u64,
            deadline_misses: misses,
            wake: LatencyStats::from_ns(&wake),
            wake_histogram: histogram(&wake),
            sleep_overshoot: LatencyStats::from_ns(&over),
            overslept,
            fifo_requested: opts.rt.fifo_priority,
            fifo: setup.fifo,
            mlock_requested: opts.rt.mlock,
            mlocked: setup.mlocked,
            cpu: setup.cpu,
            spin_margin_us: waker.margin_ns() as f64 * 1e-3,
            load_us: opts.load_us,
            minor_faults: f1.0 - f0.0,
            major_faults: f1.1 - f0.1,
            notes: setup.notes,
        }
    })
    .map_err(RtCheckError::Thread)
}

/// Frequency scaling of one CPU (`/sys/devices/system/cpu/cpuN/cpufreq`); None: not exposed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CpuFreq {
    /// CPU number.
    pub cpu: usize,
    /// The cpufreq driver (`intel_pstate`, `acpi-cpufreq`, ...).
    pub driver: Option<String>,
    /// The governor (`performance` keeps the clock steady).
    pub governor: Option<String>,
    /// Lowest allowed frequency \[kHz\].
    pub min_khz: Option<u64>,
    /// Highest allowed frequency \[kHz\].
    pub max_khz: Option<u64>,
    /// Current frequency \[kHz\].
    pub cur_khz: Option<u64>,
    /// The SMT siblings of this CPU (itself included), `thread_siblings_list`.
    pub siblings: Option<String>,
}

/// What the machine says about itself (sysfs and procfs; None: not available).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MachineInfo {
    /// Kernel version string (`/proc/version`).
    pub kernel: Option<String>,
    /// The kernel's preemption model from its version string: `PREEMPT_RT`,
    /// `PREEMPT_DYNAMIC`, `PREEMPT` or `none`.
    pub preempt: Option<String>,
    /// The CPU reports a hypervisor (a virtual machine).
    pub virtualised: Option<bool>,
    /// The online CPUs (`/sys/devices/system/cpu/online`).
    pub cpus_online: Option<String>,
    /// The CPUs this process may use.
    pub cpus_allowed: String,
    /// Frequency scaling per allowed CPU.
    pub cpufreq: Vec<CpuFreq>,
    /// Turbo / boost (`cpufreq/boost`), when exposed.
    pub boost: Option<String>,
    /// The cpuidle governor (deep idle states add wake-up latency).
    pub cpuidle_governor: Option<String>,
    /// SMT control (`on`, `off`, `forceoff`, `notsupported`, `notimplemented`).
    pub smt_control: Option<String>,
    /// Isolated CPUs (`isolcpus=`); "" when none.
    pub isolated: Option<String>,
    /// Tickless CPUs (`nohz_full=`); None when the kernel has no NO_HZ_FULL.
    pub nohz_full: Option<String>,
    /// The latency-related kernel command-line options that are set.
    pub cmdline_options: Vec<String>,
    /// RT throttling: `sched_rt_runtime_us` of `sched_rt_period_us` (-1: off).
    pub rt_runtime_us: Option<i64>,
    /// `sched_rt_period_us` (see `rt_runtime_us`).
    pub rt_period_us: Option<i64>,
    /// The 1, 5 and 15 minute load averages.
    pub loadavg: Option<[f64; 3]>,
}

fn read(root: &Path, p: &str) -> Option<String> {
    std::fs::read_to_string(root.join(p))
        .ok()
        .map(|s| s.trim().to_string())
}

/// Kernel command-line options that bear on latency.
const CMDLINE_KEYS: [&str; 12] = [
    "isolcpus",
    "nohz_full",
    "rcu_nocbs",
    "irqaffinity",
    "idle",
    "processor.max_cstate",
    "intel_idle.max_cstate",
    "intel_pstate",
    "nosmt",
    "threadirqs",
    "skew_tick",
    "preempt",
];

impl MachineInfo {
    /// Read the machine below `root` (`/` for this machine; tests use a fake tree) for the
    /// CPUs in `allowed`.
    pub fn probe(root: &Path, allowed: &CpuSet) -> Self {
        let version = read(root, "proc/sys/kernel/version");
        let preempt = version.as_deref().map(|v| {
            if v.contains("PREEMPT_RT") || read(root, "sys/kernel/realtime").as_deref() == Some("1")
            {
                "PREEMPT_RT"
            } else if v.contains("PREEMPT_DYNAMIC") {
                "PREEMPT_DYNAMIC"
            } else if v.contains("PREEMPT") {
                "PREEMPT"
            } else {
                "none"
            }
            .to_string()
        });
        let virtualised = read(root, "proc/cpuinfo").map(|c| {
            c.lines()
                .filter(|l| l.starts_with("flags"))
                .any(|l| l.split_whitespace().any(|f| f == "hypervisor"))
        });
        let cpu = "sys/devices/system/cpu";
        let num = |p: String| read(root, &p).and_then(|s| s.parse::<u64>().ok());
        let cpufreq = allowed
            .0
            .iter()
            .map(|&c| {
                let f = format!("{cpu}/cpu{c}/cpufreq");
                CpuFreq {
                    cpu: c,
                    driver: read(root, &format!("{f}/scaling_driver")),
                    governor: read(root, &format!("{f}/scaling_governor")),
                    min_khz: num(format!("{f}/scaling_min_freq")),
                    max_khz: num(format!("{f}/scaling_max_freq")),
                    cur_khz: num(format!("{f}/scaling_cur_freq")),
                    siblings: read(root, &format!("{cpu}/cpu{c}/topology/thread_siblings_list")),
                }
            })
            .collect();
        let cmdline_options = read(root, "proc/cmdline")
            .map(|c| {
                c.split_whitespace()
                    .take_while(|w| *w != "--")
                    .filter(|w| {
                        let k = w.split('=').next().unwrap_or("");
                        CMDLINE_KEYS.contains(&k)
                    })
                    .map(str::to_string)
                    .collect()
            })
            .unwrap_or_default();
        let int = |p: &str| read(root, p).and_then(|s| s.parse::<i64>().ok());
        let loadavg = read(root, "proc/loadavg").and_then(|l| {
            let v: Vec<f64> = l
                .split_whitespace()
                .take(3)
                .filter_map(|x| x.parse().ok())
                .collect();
            (v.len() == 3).then(|| [v[0], v[1], v[2]])
        });
        Self {
            kernel: read(root, "proc/sys/kernel/osrelease"),
            preempt,
            virtualised,
            cpus_online: read(root, &format!("{cpu}/online")),
            cpus_allowed: allowed.to_list(),
            cpufreq,
            boost: read(root, &format!("{cpu}/cpufreq/boost")),
            cpuidle_governor: read(root, &format!("{cpu}/cpuidle/current_governor"))
                .or_else(|| read(root, &format!("{cpu}/cpuidle/current_governor_ro"))),
            smt_control: read(root, &format!("{cpu}/smt/control")),
            isolated: read(root, &format!("{cpu}/isolated")),
            nohz_full: read(root, &format!("{cpu}/nohz_full")),
            cmdline_options,
            rt_runtime_us: int("proc/sys/kernel/sched_rt_runtime_us"),
            rt_period_us: int("proc/sys/kernel/sched_rt_period_us"),
            loadavg,
        }
    }

    fn freq(&self, cpu: usize) -> Option<&CpuFreq> {
        self.cpufreq.iter().find(|f| f.cpu == cpu)
    }
}

/// How fit the machine is for the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// Wake-up p99 and the miss rate within the targets, at least half the period left.
    Ready,
    /// Usable with care: occasional misses (the supervisor holds or falls back on each).
    Marginal,
    /// Misses often, or leaves the tick no time: do not run the pendulum here.
    Unfit,
}

impl Level {
    /// `ready`, `marginal` or `unfit`.
    pub fn as_str(self) -> &'static str {
        match self {
            Level::Ready => "ready",
            Level::Marginal => "marginal",
            Level::Unfit => "unfit",
        }
    }
}

/// The verdict for the loop's rate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// The level.
    pub level: Level,
    /// The loop's rate \[Hz\].
    pub rate_hz: f64,
    /// The loop's period \[us\].
    pub period_us: f64,
    /// The period left for the tick's compute after the p99.9 wake-up (and `load_us`) \[us\].
    pub margin_p999_us: f64,
    /// The same after the worst wake-up \[us\] (negative: that tick missed).
    pub margin_max_us: f64,
    /// Deadline misses per 10 000 ticks.
    pub misses_per_10k: f64,
    /// Why it is not `ready` (empty when it is).
    pub reasons: Vec<String>,
}

/// The verdict from a wake-up distribution, the misses in `ticks` ticks and the period `ts`
/// \[s\] with `load_us` of compute per tick.
///
/// * `unfit`: more than [`UNFIT_MISSES_PER_10K`] misses per 10 000 ticks, or the p99.9
///   wake-up leaves the tick less than a quarter of the period;
/// * `ready`: p99 <= [`TARGET_WAKE_P99_US`], at most [`TARGET_MISSES_PER_10K`] misses per
///   10 000 ticks, and at least half the period left at the p99.9 wake-up;
/// * `marginal` otherwise.
pub fn verdict(wake: &LatencyStats, ticks: u64, misses: u64, ts: f64, load_us: f64) -> Verdict {
    let period_us = ts * 1e6;
    let margin_p999_us = period_us - wake.p999_us - load_us;
    let margin_max_us = period_us - wake.max_us - load_us;
    let per10k = if ticks == 0 {
        f64::INFINITY
    } else {
        misses as f64 * 1e4 / ticks as f64
    };
    let mut reasons = Vec::new();
    if ticks == 0 {
        reasons.push("no tick ran".to_string());
    }
    if wake.p99_us > TARGET_WAKE_P99_US {
        reasons.push(format!(
            "wake-up p99 {:.1} us is above the {TARGET_WAKE_P99_US} us target",
            wake.p99_us
        ));
    }
    if per10k > TARGET_MISSES_PER_10K {
        reasons.push(format!(
            "{per10k:.2} deadline misses per 10 000 ticks, above the {TARGET_MISSES_PER_10K} target"
        ));
    }
    if margin_p999_us < 0.5 * period_us {
        reasons.push(format!(
            "the p99.9 wake-up leaves {margin_p999_us:.0} us of the {period_us:.0} us period, less than half"
        ));
    }
    let unfit = ticks == 0 || per10k > UNFIT_MISSES_PER_10K || margin_p999_us < 0.25 * period_us;
    let level = if reasons.is_empty() {
        Level::Ready
    } else if unfit {
        Level::Unfit
    } else {
        Level::Marginal
    };
    Verdict {
        level,
        rate_hz: 1.0 / ts,
        period_us,
        margin_p999_us,
        margin_max_us,
        misses_per_10k: per10k,
        reasons,
    }
}

/// The largest spin margin [`suggested_spin_margin_us`] proposes \[us\]: a sleep that
/// overshoots by more is the CPU being taken away (the host, a higher-priority task), which
/// no spin absorbs, and a longer spin only burns the CPU.
pub const MAX_SUGGESTED_SPIN_MARGIN_US: f64 = 500.0;

/// The spin margin that covers the measured sleep overshoot (its p99.9 plus half again,
/// rounded up to 10 us, in [20, [`MAX_SUGGESTED_SPIN_MARGIN_US`]]) \[us\].
pub fn suggested_spin_margin_us(overshoot: &LatencyStats) -> f64 {
    ((overshoot.p999_us * 1.5 / 10.0).ceil() * 10.0).clamp(20.0, MAX_SUGGESTED_SPIN_MARGIN_US)
}

/// Concrete advice for this machine and run (empty: nothing to improve that qube can see).
pub fn advice(m: &MachineInfo, r: &TimingRun, v: &Verdict) -> Vec<String> {
    let mut a = Vec::new();
    if r.fifo.is_none() && r.fifo_requested.is_some() {
        a.push(
            "SCHED_FIFO was refused: run as root, or `sudo setcap cap_sys_nice,cap_ipc_lock+ep \
             target/release/qube`, or give the user `rtprio 99` in /etc/security/limits.conf"
                .to_string(),
        );
    }
    if !r.mlocked && r.mlock_requested {
        a.push(
            "mlockall was refused: run as root, or grant CAP_IPC_LOCK (setcap above), or set \
             `memlock unlimited` in /etc/security/limits.conf"
                .to_string(),
        );
    }
    let loop_cpu = r.cpu;
    if let Some(c) = loop_cpu {
        match m.freq(c).and_then(|f| f.governor.as_deref()) {
            Some("performance") | None => {}
            Some(g) => a.push(format!(
                "CPU {c} scales its frequency (governor `{g}`): set the performance governor \
                 (`sudo cpupower frequency-set -g performance`, or write `performance` to \
                 /sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor)"
            )),
        }
        let isolated = m
            .isolated
            .as_deref()
            .and_then(CpuSet::parse_list)
            .unwrap_or_default();
        if isolated.is_empty() {
            a.push(format!(
                "no CPU is isolated: boot with `isolcpus={c} nohz_full={c} rcu_nocbs={c}` \
                 (GRUB_CMDLINE_LINUX) so that the kernel and other processes keep off CPU {c}, \
                 where `[realtime] cpu` puts the loop"
            ));
        } else if !isolated.contains(c) {
            a.push(format!(
                "CPU(s) {} are isolated but the loop ran on CPU {c}: set `[realtime] cpu = {}`",
                isolated.to_list(),
                isolated.0[0]
            ));
        }
        if let Some(sib) = m.freq(c).and_then(|f| f.siblings.as_deref()) {
            let s = CpuSet::parse_list(sib).unwrap_or_default();
            if s.len() > 1 {
                a.push(format!(
                    "CPU {c} shares its core with CPU(s) {} (SMT): keep the sibling idle \
                     (isolate it too) or turn SMT off (`nosmt`, or `echo off > \
                     /sys/devices/system/cpu/smt/control`)",
                    s.without(c).to_list()
                ));
            }
        }
    } else if m.cpus_allowed.contains(',') || m.cpus_allowed.contains('-') {
        a.push("the loop was not pinned: set `[realtime] cpu` (default \"auto\")".to_string());
    }
    if r.sleep_overshoot.p999_us > MAX_SUGGESTED_SPIN_MARGIN_US {
        a.push(format!(
            "the sleep's tail (p99.9 overshoot {:.0} us) is the CPU being taken away from the \
             loop (by the host of a VM, or a task of higher priority), which no spin margin \
             absorbs: see the other advice",
            r.sleep_overshoot.p999_us
        ));
    } else if r.overslept * 1000 > r.ticks && r.spin_margin_us > 0.0 {
        a.push(format!(
            "the sleep overshot the {} us spin margin on {:.2} % of the ticks: raise \
             `[realtime] spin_margin_us` to {} (covers the measured p99.9 overshoot of {:.1} us)",
            r.spin_margin_us,
            r.overslept as f64 * 100.0 / r.ticks.max(1) as f64,
            suggested_spin_margin_us(&r.sleep_overshoot),
            r.sleep_overshoot.p999_us
        ));
    } else if r.spin_margin_us == 0.0 && r.wake.p99_us > 10.0 {
        a.push(format!(
            "the wake-up is a plain sleep: set `[realtime] spin_margin_us = {}` to spin the \
             measured overshoot away",
            suggested_spin_margin_us(&r.sleep_overshoot)
        ));
    }
    if let Some(l) = m.loadavg {
        let ncpu = CpuSet::parse_list(m.cpus_online.as_deref().unwrap_or(""))
            .map_or(1, |s| s.len().max(1));
        if l[0] > 0.5 * ncpu as f64 {
            a.push(format!(
                "the machine is busy (load average {:.2} on {ncpu} CPUs): other processes \
                 compete for the CPUs and the memory bus; check again when it is quiet",
                l[0]
            ));
        }
    }
    if v.level != Level::Ready {
        if m.virtualised == Some(true) {
            a.push(
                "this is a virtual machine: the host can stop the vCPU for milliseconds, which \
                 no setting inside it prevents; run the pendulum from a bare-metal PC"
                    .to_string(),
            );
        }
        if m.preempt.as_deref().is_some_and(|p| p != "PREEMPT_RT") {
            a.push(
                "a PREEMPT_RT kernel (Ubuntu `linux-realtime`, Debian `linux-image-rt-amd64`) \
                 bounds the wake-up tail further"
                    .to_string(),
            );
        }
        if r.wake.p50_us > 20.0 && !m.cmdline_options.iter().any(|o| o.contains("cstate")) {
            a.push(
                "deep CPU idle states slow the wake-up: boot with `processor.max_cstate=1 \
                 intel_idle.max_cstate=0` (or raise the spin margin)"
                    .to_string(),
            );
        }
    }
    a
}

/// The whole check.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckReport {
    /// Length of the timing run \[s\].
    pub duration_s: f64,
    /// The loop's period \[us\].
    pub period_us: f64,
    /// What the timing run measured.
    pub timing: TimingRun,
    /// What the machine says about itself.
    pub machine: MachineInfo,
    /// The verdict for the loop's rate.
    pub verdict: Verdict,
    /// The spin margin that would cover this run's sleep overshoot \[us\].
    pub suggested_spin_margin_us: f64,
    /// What to change on this machine, one line each.
    pub advice: Vec<String>,
}

/// Run the check on this machine.
pub fn check(opts: &CheckOptions, stop: &AtomicBool) -> Result<CheckReport, RtCheckError> {
    let allowed = super::placement::current_affinity().map_err(RtCheckError::Affinity)?;
    let timing = run_timing(opts, stop)?;
    let machine = MachineInfo::probe(Path::new("/"), &allowed);
    let v = verdict(
        &timing.wake,
        timing.ticks,
        timing.deadline_misses,
        opts.ts,
        opts.load_us,
    );
    let advice = advice(&machine, &timing, &v);
    Ok(CheckReport {
        duration_s: timing.ticks as f64 * opts.ts,
        period_us: opts.ts * 1e6,
        suggested_spin_margin_us: suggested_spin_margin_us(&timing.sleep_overshoot),
        timing,
        machine,
        verdict: v,
        advice,
    })
}

fn or_na<T: std::fmt::Display>(v: &Option<T>) -> String {
    v.as_ref()
        .map_or_else(|| "not available".to_string(), |x| x.to_string())
}

impl CheckReport {
    /// The text `qube rt-check` prints.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let t = &self.timing;
        let m = &self.machine;
        let st = |l: &LatencyStats| {
            format!(
                "p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  mean {:.1}  (n {})",
                l.p50_us, l.p99_us, l.p999_us, l.max_us, l.mean_us, l.n
            )
        };
        let _ = writeln!(
            s,
            "loop                 {:.0} Hz for {:.1} s ({} ticks), spin margin {} us, load {} us per tick",
            1e6 / self.period_us,
            self.duration_s,
            t.ticks,
            t.spin_margin_us,
            t.load_us
        );
        let _ = writeln!(s, "wake_us              {}", st(&t.wake));
        for b in &t.wake_histogram {
            if b.count == 0 {
                continue;
            }
            let range = match b.hi_us {
                Some(h) => format!("{:>6} - {:<6}", b.lo_us, h),
                None => format!("{:>6} +       ", b.lo_us),
            };
            let _ = writeln!(s, "  {range} us  {:>9}", b.count);
        }
        let _ = writeln!(
            s,
            "sleep_overshoot_us   {}  (overslept the margin {} times)",
            st(&t.sleep_overshoot),
            t.overslept
        );
        let _ = writeln!(s, "deadline_misses      {}", t.deadline_misses);
        let _ = writeln!(
            s,
            "sched_fifo           {}",
            match (t.fifo, t.fifo_requested) {
                (Some(p), _) => format!("granted (priority {p})"),
                (None, Some(p)) => format!("not granted (priority {p} asked)"),
                (None, None) => "not asked".to_string(),
            }
        );
        let _ = writeln!(
            s,
            "mlockall             {}",
            match (t.mlocked, t.mlock_requested) {
                (true, _) => "granted",
                (false, true) => "not granted",
                (false, false) => "not asked",
            }
        );
        let _ = writeln!(s, "loop_cpu             {}", or_na(&t.cpu));
        let _ = writeln!(
            s,
            "page_faults          minor {}  major {} (loop thread, during the ticks)",
            t.minor_faults, t.major_faults
        );
        let _ = writeln!(
            s,
            "kernel               {} ({})",
            or_na(&m.kernel),
            or_na(&m.preempt)
        );
        let _ = writeln!(
            s,
            "virtual_machine      {}",
            m.virtualised
                .map_or("not available".into(), |v| if v { "yes" } else { "no" }
                    .to_string())
        );
        let _ = writeln!(
            s,
            "cpus                 online {}  allowed {}",
            or_na(&m.cpus_online),
            m.cpus_allowed
        );
        for f in &m.cpufreq {
            let khz = |v: Option<u64>| v.map_or("-".into(), |x| format!("{:.0}", x as f64 / 1e3));
            let scaling = if f.governor.is_none() && f.cur_khz.is_none() {
                "frequency scaling not available".to_string()
            } else {
                format!(
                    "governor {}  driver {}  MHz min {} max {} cur {}",
                    or_na(&f.governor),
                    or_na(&f.driver),
                    khz(f.min_khz),
                    khz(f.max_khz),
                    khz(f.cur_khz)
                )
            };
            let _ = writeln!(
                s,
                "  cpu{:<3}             {scaling}; SMT siblings {}",
                f.cpu,
                or_na(&f.siblings)
            );
        }
        let _ = writeln!(s, "boost                {}", or_na(&m.boost));
        let _ = writeln!(s, "cpuidle_governor     {}", or_na(&m.cpuidle_governor));
        let _ = writeln!(s, "smt_control          {}", or_na(&m.smt_control));
        let _ = writeln!(
            s,
            "isolcpus             {}",
            m.isolated.as_deref().map_or("not available".into(), |i| {
                if i.is_empty() {
                    "none".to_string()
                } else {
                    i.to_string()
                }
            })
        );
        let _ = writeln!(
            s,
            "nohz_full            {}",
            m.nohz_full.as_deref().map_or("not available".into(), |i| {
                if i.is_empty() || i == "(null)" {
                    "none".to_string()
                } else {
                    i.to_string()
                }
            })
        );
        let _ = writeln!(
            s,
            "cmdline              {}",
            if m.cmdline_options.is_empty() {
                "no latency options".to_string()
            } else {
                m.cmdline_options.join(" ")
            }
        );
        let _ = writeln!(
            s,
            "rt_throttling        {}",
            match (m.rt_runtime_us, m.rt_period_us) {
                (Some(-1), _) => "off".to_string(),
                (Some(r), Some(p)) => format!("{r} of {p} us"),
                _ => "not available".to_string(),
            }
        );
        let _ = writeln!(
            s,
            "loadavg              {}",
            m.loadavg.map_or("not available".into(), |l| format!(
                "{:.2} {:.2} {:.2}",
                l[0], l[1], l[2]
            ))
        );
        let v = &self.verdict;
        let _ = writeln!(
            s,
            "verdict              {} for {:.0} Hz: {:.0} us of the {:.0} us period left after the p99.9 wake-up ({:.0} us after the worst); {:.2} misses per 10 000 ticks",
            v.level.as_str().to_uppercase(),
            v.rate_hz,
            v.margin_p999_us,
            v.period_us,
            v.margin_max_us,
            v.misses_per_10k
        );
        for r in &v.reasons {
            let _ = writeln!(s, "  - {r}");
        }
        let _ = writeln!(
            s,
            "spin_margin          {} us in use; {} us covers this run's sleep overshoot",
            t.spin_margin_us, self.suggested_spin_margin_us
        );
        for n in &t.notes {
            let _ = writeln!(s, "note: {n}");
        }
        for x in &self.advice {
            let _ = writeln!(s, "advice: {x}");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Synthetic latencies [us]: `n` samples at `base`, plus the given tail values.
    fn dist(n: usize, base: f64, tail: &[f64]) -> LatencyStats {
        let mut v = vec![base; n];
        v.extend_from_slice(tail);
        v.sort_by(|a, b| a.total_cmp(b));
        LatencyStats::from_sorted_us(&v)
    }

    #[test]
    fn stats_and_histogram() {
        let ns: Vec<i64> = (1..=1000).map(|i| i * 1000).collect(); // 1..1000 us
        let l = LatencyStats::from_ns(&ns);
        assert_eq!(
            (l.n, l.p50_us, l.p99_us, l.p999_us, l.max_us),
            (1000, 500.0, 990.0, 999.0, 1000.0)
        );
        assert!((l.mean_us - 500.5).abs() < 1e-9);
        let h = histogram(&[-3, 0, 500, 1_000, 15_000, 60_000, 20_000_000]);
        let count = |lo: f64| h.iter().find(|b| b.lo_us == lo).unwrap().count;
        assert_eq!(count(0.0), 3, "-3 ns, 0 and 0.5 us");
        assert_eq!(count(1.0), 1);
        assert_eq!(count(10.0), 1);
        assert_eq!(count(50.0), 1);
        assert_eq!(count(10000.0), 1);
        assert_eq!(h.last().unwrap().hi_us, None);
        assert_eq!(h.iter().map(|b| b.count).sum::<u64>(), 7);
    }

    #[test]
    fn verdict_ready_marginal_unfit() {
        let ts = 0.002;
        // A quiet machine: p99 8 us, a 120 us tail once, no miss in 300 000 ticks.
        let quiet = dist(299_999, 8.0, &[120.0]);
        let v = verdict(&quiet, 300_000, 0, ts, 0.0);
        assert_eq!(v.level, Level::Ready, "{:?}", v.reasons);
        assert!(v.reasons.is_empty());
        assert!((v.margin_p999_us - 1992.0).abs() < 1e-9);
        assert!((v.margin_max_us - 1880.0).abs() < 1e-9);
        assert_eq!(v.rate_hz, 500.0);
        // One miss in 10 000 ticks is still within the target, two are not.
        assert_eq!(verdict(&quiet, 10_000, 1, ts, 0.0).level, Level::Ready);
        let two = verdict(&quiet, 10_000, 2, ts, 0.0);
        assert_eq!(two.level, Level::Marginal);
        assert!(
            two.reasons[0].contains("2.00 deadline misses"),
            "{:?}",
            two.reasons
        );
        // The measurement: p50 40, p99 115 us, 175 misses in 300 000 ticks.
        let lab = dist(980, 40.0, &[115.0; 20]);
        let v = verdict(&lab, 300_000, 175, ts, 0.0);
        assert_eq!(v.level, Level::Marginal);
        assert_eq!(v.reasons.len(), 2, "{:?}", v.reasons);
        assert!(v.reasons[0].contains("p99 115.0 us"));
        // Frequent misses, or a tail that leaves less than a quarter of the period: unfit.
        assert_eq!(verdict(&quiet, 10_000, 11, ts, 0.0).level, Level::Unfit);
        let slow = dist(990, 30.0, &[1600.0; 10]);
        let v = verdict(&slow, 100_000, 0, ts, 0.0);
        assert_eq!(v.level, Level::Unfit);
        assert!(v.margin_p999_us < 500.0);
        // The compute load counts against the margin: 1100 us of load leaves < half.
        assert_eq!(
            verdict(&quiet, 300_000, 0, ts, 1100.0).level,
            Level::Marginal
        );
        // Nothing ran: unfit.
        assert_eq!(
            verdict(&LatencyStats::default(), 0, 0, ts, 0.0).level,
            Level::Unfit
        );
    }

    #[test]
    fn margin_suggestion_covers_the_overshoot() {
        assert_eq!(
            suggested_spin_margin_us(&dist(998, 5.0, &[60.0, 60.0])),
            90.0
        );
        assert_eq!(suggested_spin_margin_us(&dist(1000, 3.0, &[])), 20.0);
        assert_eq!(
            suggested_spin_margin_us(&dist(990, 3.0, &[5000.0; 10])),
            500.0
        );
    }

    fn write(root: &Path, p: &str, s: &str) {
        let f = root.join(p);
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(f, s).unwrap();
    }

    fn run(cpu: Option<usize>, fifo: Option<i32>, wake: LatencyStats) -> TimingRun {
        TimingRun {
            ticks: 1000,
            deadline_misses: 0,
            wake,
            wake_histogram: vec![],
            sleep_overshoot: dist(1000, 5.0, &[]),
            overslept: 0,
            fifo_requested: Some(80),
            fifo,
            mlock_requested: true,
            mlocked: fifo.is_some(),
            cpu,
            spin_margin_us: 100.0,
            load_us: 0.0,
            minor_faults: 0,
            major_faults: 0,
            notes: vec![],
        }
    }

    fn assert_contains(text: &str, wants: &[&str]) {
        for want in wants {
            assert!(text.contains(want), "missing {want:?} in\n{text}");
        }
    }

    fn table_of(timing: TimingRun, machine: MachineInfo, verdict: Verdict) -> String {
        CheckReport {
            duration_s: timing.ticks as f64 * 0.002,
            period_us: 2000.0,
            suggested_spin_margin_us: 20.0,
            timing,
            machine,
            verdict,
            advice: vec![],
        }
        .table()
    }

    #[test]
    fn probe_reads_a_bare_metal_tree_and_advises() {
        let root = std::env::temp_dir().join(format!("qube-rtcheck-bm-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let c = "sys/devices/system/cpu";
        write(
            &root,
            "proc/sys/kernel/version",
            "#1 SMP PREEMPT_DYNAMIC Thu",
        );
        write(&root, "proc/sys/kernel/osrelease", "6.8.0-45-generic\n");
        write(
            &root,
            "proc/cpuinfo",
            "processor\t: 0\nflags\t\t: fpu vme sse2\n",
        );
        write(&root, &format!("{c}/online"), "0-3\n");
        write(&root, &format!("{c}/isolated"), "\n");
        for i in 0..4 {
            write(
                &root,
                &format!("{c}/cpu{i}/cpufreq/scaling_governor"),
                "powersave\n",
            );
            write(
                &root,
                &format!("{c}/cpu{i}/cpufreq/scaling_cur_freq"),
                "2400000\n",
            );
            let sib = if i % 2 == 0 {
                format!("{i},{}", i + 1)
            } else {
                format!("{},{i}", i - 1)
            };
            write(
                &root,
                &format!("{c}/cpu{i}/topology/thread_siblings_list"),
                &sib,
            );
        }
        write(
            &root,
            "proc/cmdline",
            "BOOT_IMAGE=/vmlinuz ro quiet nohz_full=3 -- init=x isolcpus=1",
        );
        write(&root, "proc/loadavg", "0.10 0.20 0.30 1/200 999\n");
        let m = MachineInfo::probe(&root, &CpuSet(vec![0, 1, 2, 3]));
        assert_eq!(m.preempt.as_deref(), Some("PREEMPT_DYNAMIC"));
        assert_eq!(m.virtualised, Some(false));
        assert_eq!(m.kernel.as_deref(), Some("6.8.0-45-generic"));
        assert_eq!(m.cpufreq[3].governor.as_deref(), Some("powersave"));
        assert_eq!(m.cpufreq[3].cur_khz, Some(2_400_000));
        assert_eq!(m.cpufreq[3].siblings.as_deref(), Some("2,3"));
        assert_eq!(m.isolated.as_deref(), Some(""));
        assert_eq!(m.nohz_full, None);
        assert_eq!(
            m.cmdline_options,
            vec!["nohz_full=3".to_string()],
            "stops at --"
        );
        assert_eq!(m.loadavg, Some([0.1, 0.2, 0.3]));
        let r = run(Some(3), None, dist(1000, 8.0, &[]));
        let v = verdict(&r.wake, r.ticks, 0, 0.002, 0.0);
        let a = advice(&m, &r, &v).join("\n");
        assert_contains(
            &a,
            &[
                "SCHED_FIFO was refused",
                "mlockall was refused",
                "governor `powersave`",
                "isolcpus=3 nohz_full=3",
                "shares its core with CPU(s) 2",
            ],
        );
        assert!(!a.contains("virtual machine"), "{a}");
        let table = table_of(r, m, v);
        assert!(table.contains("governor powersave"), "{table}");
        assert!(table.contains("isolcpus             none"), "{table}");
        assert!(
            table.contains("nohz_full            not available"),
            "{table}"
        );
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn probe_of_a_vm_without_cpufreq_says_not_available() {
        let root = std::env::temp_dir().join(format!("qube-rtcheck-vm-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        write(&root, "proc/sys/kernel/version", "#1 SMP PREEMPT_DYNAMIC");
        write(&root, "proc/cpuinfo", "flags\t: fpu hypervisor sse2\n");
        write(&root, "sys/devices/system/cpu/online", "0-1");
        write(&root, "sys/devices/system/cpu/isolated", "1");
        write(&root, "proc/loadavg", "3.5 2.0 1.0 1/2 3");
        let m = MachineInfo::probe(&root, &CpuSet(vec![0, 1]));
        assert_eq!(m.virtualised, Some(true));
        assert!(m
            .cpufreq
            .iter()
            .all(|f| f.governor.is_none() && f.cur_khz.is_none()));
        // Tail above target: marginal; the loop on CPU 0 while CPU 1 is isolated.
        let r = run(Some(0), Some(80), dist(980, 40.0, &[115.0; 20]));
        let v = verdict(&r.wake, 300_000, 175, 0.002, 0.0);
        assert_eq!(v.level, Level::Marginal);
        let a = advice(&m, &r, &v).join("\n");
        assert_contains(
            &a,
            &[
                "virtual machine",
                "PREEMPT_RT",
                "`[realtime] cpu = 1`",
                "load average 3.50 on 2 CPUs",
                "deep CPU idle states",
            ],
        );
        assert!(!a.contains("SCHED_FIFO was refused"), "{a}");
        assert!(!a.contains("governor `"), "{a}");
        let table = table_of(r, m, v);
        assert!(table.contains("frequency scaling not available"), "{table}");
        assert!(
            table.contains("boost                not available"),
            "{table}"
        );
        assert!(table.contains("MARGINAL for 500 Hz"), "{table}");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_short_check_runs_on_this_machine() {
        let opts = CheckOptions {
            duration_s: 0.2,
            ts: 0.002,
            rt: RtOptions::default(),
            load_us: 20.0,
        };
        let r = check(&opts, &AtomicBool::new(false)).unwrap();
        assert_eq!(r.timing.ticks, 100);
        assert_eq!(r.timing.wake.n, 100);
        assert!(r.timing.wake.p50_us >= 0.0 && r.timing.wake.max_us >= r.timing.wake.p99_us);
        assert_eq!(
            r.timing.wake_histogram.iter().map(|b| b.count).sum::<u64>(),
            100
        );
        assert!(r.table().contains("verdict"));
        let bad = CheckOptions {
            load_us: 5000.0,
            ..opts
        };
        assert!(matches!(
            run_timing(&bad, &AtomicBool::new(false)).unwrap_err(),
            RtCheckError::Option {
                option: "--load-us",
                ..
            }
        ));
    }
}
