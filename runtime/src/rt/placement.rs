//! Where qube's threads run: the loop thread on its own CPU (`[realtime] cpu`), every other
//! qube thread (the MCAP logger, the live server, a planner) kept off it.
//!
//! The loop's CPU is *reserved* before any helper thread starts ([`reserve_loop_cpu`], done by
//! the runner for a real-time run). The reservation moves the calling thread off that CPU, so
//! every thread it spawns afterwards inherits an affinity without the loop's CPU; a thread
//! started elsewhere calls [`keep_off_loop_cpu`] first, or is spawned with [`spawn_non_loop`].
//! The loop thread itself pins to the reserved CPU ([`pin_current_thread`]) when it starts.
//! One real-time loop per process: the reservation is process-wide.
//!
//! Pinning keeps the loop's caches and its timer on one CPU and the logger's JSON encoding
//! and file writes on the other: `docs/benchmarks.md` has the measured effect.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::sync::atomic::{AtomicI64, Ordering};

/// A set of CPU indices (sorted, unique).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct CpuSet(pub Vec<usize>);

impl CpuSet {
    /// The CPU is in the set.
    pub fn contains(&self, cpu: usize) -> bool {
        self.0.binary_search(&cpu).is_ok()
    }

    /// Number of CPUs.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// No CPU.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The set with `cpu`.
    pub fn with(&self, cpu: usize) -> CpuSet {
        let mut v = self.0.clone();
        if let Err(i) = v.binary_search(&cpu) {
            v.insert(i, cpu);
        }
        CpuSet(v)
    }

    /// The set without `cpu`.
    pub fn without(&self, cpu: usize) -> CpuSet {
        CpuSet(self.0.iter().copied().filter(|&c| c != cpu).collect())
    }

    /// `0-1,4` style, as the kernel writes CPU lists.
    pub fn to_list(&self) -> String {
        let mut out = Vec::new();
        let mut i = 0;
        while i < self.0.len() {
            let a = self.0[i];
            let mut b = a;
            while i + 1 < self.0.len() && self.0[i + 1] == b + 1 {
                i += 1;
                b = self.0[i];
            }
            out.push(if a == b {
                a.to_string()
            } else {
                format!("{a}-{b}")
            });
            i += 1;
        }
        out.join(",")
    }

    /// Parse a kernel CPU list (`0-3,6`, possibly empty or with a trailing newline).
    pub fn parse_list(s: &str) -> Option<CpuSet> {
        let mut v = Vec::new();
        for part in s.trim().split(',').filter(|p| !p.is_empty()) {
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b): (usize, usize) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
                    if b < a || b - a > 1 << 16 {
                        return None;
                    }
                    v.extend(a..=b);
                }
                None => v.push(part.trim().parse().ok()?),
            }
        }
        v.sort_unstable();
        v.dedup();
        Some(CpuSet(v))
    }
}

/// The CPUs the calling thread may run on.
pub fn current_affinity() -> std::io::Result<CpuSet> {
    // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: valid pointer and size; pid 0 is the calling thread.
    let r = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    let n = libc::CPU_SETSIZE as usize;
    // SAFETY: CPU_ISSET reads the set for indices below CPU_SETSIZE.
    Ok(CpuSet(
        (0..n)
            .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
            .collect(),
    ))
}

/// Restrict the calling thread to `cpus`.
pub fn set_current_affinity(cpus: &CpuSet) -> std::io::Result<()> {
    // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in &cpus.0 {
        if c >= libc::CPU_SETSIZE as usize {
            return Err(std::io::Error::from_raw_os_error(libc::EINVAL));
        }
        // SAFETY: index checked against CPU_SETSIZE.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: valid pointer and size; pid 0 is the calling thread.
    let r = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Pin the calling thread to `cpu`.
pub fn pin_current_thread(cpu: usize) -> std::io::Result<()> {
    set_current_affinity(&CpuSet(vec![cpu]))
}

/// The CPU the calling thread is running on right now.
pub fn current_cpu() -> Option<usize> {
    // SAFETY: plain syscall wrapper.
    let c = unsafe { libc::sched_getcpu() };
    (c >= 0).then_some(c as usize)
}

/// `[realtime] cpu`: where the loop thread runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LoopCpu {
    /// The highest CPU this process may use when it may use two or more (CPU 0 takes most
    /// of the kernel's housekeeping); unpinned on a single CPU, and when SCHED_FIFO is not
    /// granted (`super::clock::setup_loop_thread`).
    #[default]
    Auto,
    /// Not pinned: the scheduler places the loop.
    Unpinned,
    /// This CPU index (must be one the process may use).
    Cpu(usize),
}

/// Why the loop's CPU cannot be chosen.
#[derive(Debug, thiserror::Error)]
pub enum CpuError {
    /// `[realtime] cpu` (or `--cpu`) names a CPU this process may not use.
    #[error("key `cpu`: CPU {cpu} is not available to this process (it may use CPUs {allowed})")]
    Unavailable {
        /// The CPU asked for.
        cpu: usize,
        /// The CPUs the process may use, as a list (`0-3,6`).
        allowed: String,
    },
    /// The operating system refused to tell which CPUs the process may use.
    #[error("key `cpu`: cannot read the CPU affinity: {0}")]
    Affinity(#[source] std::io::Error),
}

impl LoopCpu {
    /// The CPU to pin to, given the CPUs the process may use; an unavailable index is an
    /// error naming the key.
    pub fn resolve(self, allowed: &CpuSet) -> Result<Option<usize>, CpuError> {
        match self {
            LoopCpu::Unpinned => Ok(None),
            LoopCpu::Auto => Ok(if allowed.len() >= 2 {
                allowed.0.last().copied()
            } else {
                None
            }),
            LoopCpu::Cpu(c) if allowed.contains(c) => Ok(Some(c)),
            LoopCpu::Cpu(c) => Err(CpuError::Unavailable {
                cpu: c,
                allowed: allowed.to_list(),
            }),
        }
    }
}

impl std::fmt::Display for LoopCpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LoopCpu::Auto => f.write_str("auto"),
            LoopCpu::Unpinned => f.write_str("none"),
            LoopCpu::Cpu(c) => write!(f, "{c}"),
        }
    }
}

/// A `[realtime] cpu` that is neither an index, `"auto"` nor `"none"` (the text given).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("expected a CPU index, \"auto\" or \"none\", got \"{0}\"")]
pub struct LoopCpuParseError(pub String);

impl std::str::FromStr for LoopCpu {
    type Err = LoopCpuParseError;
    fn from_str(s: &str) -> Result<Self, LoopCpuParseError> {
        match s {
            "auto" => Ok(LoopCpu::Auto),
            "none" => Ok(LoopCpu::Unpinned),
            _ => s
                .parse::<usize>()
                .map(LoopCpu::Cpu)
                .map_err(|_| LoopCpuParseError(s.to_string())),
        }
    }
}

impl Serialize for LoopCpu {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            LoopCpu::Cpu(c) => s.serialize_u64(*c as u64),
            other => s.serialize_str(&other.to_string()),
        }
    }
}

impl<'de> Deserialize<'de> for LoopCpu {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(i64),
            S(String),
        }
        match Raw::deserialize(d)? {
            Raw::N(n) if n >= 0 => Ok(LoopCpu::Cpu(n as usize)),
            Raw::N(n) => Err(serde::de::Error::custom(format!(
                "expected a CPU index >= 0, \"auto\" or \"none\", got {n}"
            ))),
            Raw::S(s) => s.parse().map_err(serde::de::Error::custom),
        }
    }
}

/// The reserved loop CPU (-1: none).
static LOOP_CPU: AtomicI64 = AtomicI64::new(-1);

/// The CPU reserved for the loop, if any.
pub fn loop_cpu() -> Option<usize> {
    let c = LOOP_CPU.load(Ordering::Acquire);
    (c >= 0).then_some(c as usize)
}

/// Keep the calling thread off the loop's CPU (for every qube thread that is not the loop:
/// logger, live server, planner). Returns the CPUs it may now use; a no-op when no CPU is
/// reserved or the loop's CPU is the only one allowed.
pub fn keep_off_loop_cpu() -> std::io::Result<CpuSet> {
    let now = current_affinity()?;
    let Some(c) = loop_cpu() else {
        return Ok(now);
    };
    let off = now.without(c);
    if off.is_empty() || off == now {
        return Ok(now);
    }
    set_current_affinity(&off)?;
    Ok(off)
}

/// Spawn a named qube thread that is not the loop: it calls [`keep_off_loop_cpu`] before `f`.
pub fn spawn_non_loop<F, T>(name: &str, f: F) -> std::io::Result<std::thread::JoinHandle<T>>
where
    F: FnOnce() -> T + Send + 'static,
    T: Send + 'static,
{
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            // Placement is an optimisation: a refusal (e.g. a cgroup CPU restriction) leaves the
            // thread where the scheduler puts it.
            let _ = keep_off_loop_cpu();
            f()
        })
}

/// A reservation of the loop's CPU (see the module docs); dropping it releases the CPU and
/// restores the calling thread's affinity.
#[derive(Debug)]
pub struct LoopCpuReservation {
    cpu: Option<usize>,
    previous: i64,
    restore: Option<CpuSet>,
}

impl LoopCpuReservation {
    /// The reserved CPU (None: the loop is not pinned).
    pub fn cpu(&self) -> Option<usize> {
        self.cpu
    }
}

/// Reserve `cpu` for the loop (None: no pinning, nothing reserved) and move the calling
/// thread, and so every thread it spawns from now on, off it.
pub fn reserve_loop_cpu(cpu: Option<usize>) -> LoopCpuReservation {
    let previous = LOOP_CPU.swap(cpu.map_or(-1, |c| c as i64), Ordering::AcqRel);
    let before = current_affinity().ok();
    let restore = match (cpu, &before) {
        (Some(_), Some(b)) => match keep_off_loop_cpu() {
            Ok(now) if &now != b => Some(b.clone()),
            _ => None,
        },
        _ => None,
    };
    LoopCpuReservation {
        cpu,
        previous,
        restore,
    }
}

impl Drop for LoopCpuReservation {
    fn drop(&mut self) {
        LOOP_CPU.store(self.previous, Ordering::Release);
        if let Some(b) = self.restore.take() {
            let _ = set_current_affinity(&b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_round_trip() {
        let s = CpuSet::parse_list("0-3,6,8-9\n").unwrap();
        assert_eq!(s.0, vec![0, 1, 2, 3, 6, 8, 9]);
        assert_eq!(s.to_list(), "0-3,6,8-9");
        assert_eq!(CpuSet::parse_list("").unwrap(), CpuSet(vec![]));
        assert_eq!(CpuSet::parse_list("\n").unwrap().to_list(), "");
        assert!(CpuSet::parse_list("3-1").is_none());
        assert!(CpuSet::parse_list("x").is_none());
        assert_eq!(s.with(4).to_list(), "0-4,6,8-9");
        assert_eq!(s.with(6), s);
        assert_eq!(s.without(2).to_list(), "0-1,3,6,8-9");
    }

    #[test]
    fn loop_cpu_resolves_against_the_allowed_set() {
        let two = CpuSet(vec![0, 1]);
        assert_eq!(LoopCpu::Auto.resolve(&two).unwrap(), Some(1));
        assert_eq!(LoopCpu::Auto.resolve(&CpuSet(vec![3])).unwrap(), None);
        assert_eq!(LoopCpu::Unpinned.resolve(&two).unwrap(), None);
        assert_eq!(LoopCpu::Cpu(0).resolve(&two).unwrap(), Some(0));
        let e = LoopCpu::Cpu(5).resolve(&two).unwrap_err();
        assert!(matches!(e, CpuError::Unavailable { cpu: 5, .. }));
        let e = e.to_string();
        assert!(
            e.contains("key `cpu`") && e.contains("CPU 5") && e.contains("0-1"),
            "{e}"
        );
    }

    #[test]
    fn loop_cpu_parses_from_toml() {
        #[derive(Deserialize)]
        struct T {
            cpu: LoopCpu,
        }
        let p = |s: &str| toml::from_str::<T>(s).map(|t| t.cpu);
        assert_eq!(p("cpu = 1").unwrap(), LoopCpu::Cpu(1));
        assert_eq!(p("cpu = \"auto\"").unwrap(), LoopCpu::Auto);
        assert_eq!(p("cpu = \"none\"").unwrap(), LoopCpu::Unpinned);
        assert!(p("cpu = -1").unwrap_err().to_string().contains(">= 0"));
        assert!(p("cpu = \"x\"")
            .unwrap_err()
            .to_string()
            .contains("\"auto\""));
    }

    #[test]
    fn pinning_and_the_non_loop_threads() {
        let allowed = current_affinity().unwrap();
        assert!(!allowed.is_empty());
        // Pin a scratch thread to each allowed CPU in turn (up to 2) and check where it runs.
        for &c in allowed.0.iter().take(2) {
            let got = std::thread::spawn(move || {
                pin_current_thread(c).unwrap();
                (current_affinity().unwrap(), current_cpu())
            })
            .join()
            .unwrap();
            assert_eq!(got.0, CpuSet(vec![c]));
            assert_eq!(got.1, Some(c));
        }
        if allowed.len() < 2 {
            return;
        }
        // A reservation made on a scratch thread: the non-loop thread it spawns avoids the CPU.
        let c = *allowed.0.last().unwrap();
        let (inherited, spawned, after, resolved_after) = std::thread::spawn(move || {
            let r = reserve_loop_cpu(Some(c));
            let resolved_after = crate::rt::RtOptions::default().loop_cpu().unwrap();
            let inherited = std::thread::spawn(|| current_affinity().unwrap())
                .join()
                .unwrap();
            let spawned = spawn_non_loop("t", || current_affinity().unwrap())
                .unwrap()
                .join()
                .unwrap();
            drop(r);
            (
                inherited,
                spawned,
                current_affinity().unwrap(),
                resolved_after,
            )
        })
        .join()
        .unwrap();
        assert!(!inherited.contains(c), "{inherited:?}");
        assert_eq!(
            resolved_after,
            Some(c),
            "\"auto\" still finds the reserved CPU"
        );
        assert!(!spawned.contains(c), "{spawned:?}");
        assert_eq!(after, allowed, "the reservation restores the affinity");
    }
}
