//! Per-controller statistics for the run summary: fixed histograms filled on the tick
//! (allocation-free after construction), summarised once at the end of the run.
//!
//! A controller exposes them through [`super::Controller::stats`]; the supervisor collects
//! them from its slots, the runner puts them into the summary `qube run` prints and into the
//! `run_summary` metadata record of the MCAP log.

use serde::Serialize;

/// A histogram of non-negative values with unit-wide bins `[i, i + 1)` (microseconds for
/// times, counts for iterations); values beyond the last bin land in it (the exact maximum is
/// kept separately). Preallocated at construction; [`Histogram::add`] never allocates.
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u32>,
    count: u64,
    max: f64,
    sum: f64,
}

impl Histogram {
    /// `bins` unit-wide bins (e.g. 4000 for 1 us resolution up to 4 ms).
    pub fn new(bins: usize) -> Self {
        Self {
            bins: vec![0; bins.max(1)],
            count: 0,
            max: 0.0,
            sum: 0.0,
        }
    }

    /// One sample (negative values count as 0, NaN is ignored).
    #[inline]
    pub fn add(&mut self, v: f64) {
        if v.is_nan() {
            return;
        }
        let v = v.max(0.0);
        let i = (v as usize).min(self.bins.len() - 1);
        self.bins[i] = self.bins[i].saturating_add(1);
        self.count += 1;
        self.max = self.max.max(v);
        self.sum += v;
    }

    /// Samples added.
    pub fn count(&self) -> u64 {
        self.count
    }
    /// Largest sample.
    pub fn max(&self) -> f64 {
        self.max
    }
    /// Mean of the samples (0 without samples).
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum / self.count as f64
        }
    }

    /// Index of the bin holding quantile `p` in [0, 1] (nearest rank).
    fn bin_of(&self, p: f64) -> Option<usize> {
        if self.count == 0 {
            return None;
        }
        let target = (p.clamp(0.0, 1.0) * self.count as f64).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += c as u64;
            if acc >= target {
                return Some(i);
            }
        }
        Some(self.bins.len() - 1)
    }

    /// Upper edge of the bin holding quantile `p` (a bound at the bin resolution, never above
    /// the maximum): for continuous values such as times.
    pub fn percentile(&self, p: f64) -> f64 {
        self.bin_of(p)
            .map_or(0.0, |i| ((i + 1) as f64).min(self.max.max(i as f64)))
    }

    /// The bin index holding quantile `p`: the exact quantile of integer-valued samples
    /// (iteration counts).
    pub fn percentile_int(&self, p: f64) -> f64 {
        self.bin_of(p).map_or(0.0, |i| i as f64)
    }

    /// The summary of a continuous series.
    pub fn distribution(&self) -> Distribution {
        Distribution {
            count: self.count,
            mean: self.mean(),
            p50: self.percentile(0.5),
            p90: self.percentile(0.9),
            p99: self.percentile(0.99),
            max: self.max,
        }
    }

    /// The summary of an integer-valued series.
    pub fn distribution_int(&self) -> Distribution {
        Distribution {
            count: self.count,
            mean: self.mean(),
            p50: self.percentile_int(0.5),
            p90: self.percentile_int(0.9),
            p99: self.percentile_int(0.99),
            max: self.max,
        }
    }
}

impl Distribution {
    /// The same distribution in units `f` times larger (e.g. a histogram kept in 0.01 deg).
    pub fn scaled(&self, f: f64) -> Distribution {
        Distribution {
            count: self.count,
            mean: self.mean * f,
            p50: self.p50 * f,
            p90: self.p90 * f,
            p99: self.p99 * f,
            max: self.max * f,
        }
    }
}

/// Count, mean, nearest-rank percentiles and maximum of a series.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Distribution {
    /// Samples.
    pub count: u64,
    /// Mean.
    pub mean: f64,
    /// Median (nearest rank).
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl Distribution {
    /// `p50 a  p90 b  p99 c  max d  (n)` with `d` decimals.
    pub fn line(&self, d: usize) -> String {
        format!(
            "p50 {:.d$}  p90 {:.d$}  p99 {:.d$}  max {:.d$}  mean {:.d$}  (n {})",
            self.p50, self.p90, self.p99, self.max, self.mean, self.count
        )
    }
}

/// Counts of an optimisation-based controller's typed tick outcomes (the MPC's
/// `TickOutcome`): solved ticks and fallbacks by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct OutcomeCounts {
    /// Ticks whose QP solved (the MPC's input was applied).
    pub solved: u64,
    /// Fallbacks: time or iteration limit, or over the tick's budget.
    pub timeout: u64,
    /// Fallbacks: the QP was infeasible.
    pub infeasible: u64,
    /// Fallbacks: the solver failed numerically.
    pub numerical: u64,
    /// Fallbacks: the estimate or the solution was not finite.
    pub nan: u64,
    /// Fallbacks: the estimate was outside the set where the linearisation is trusted.
    pub outside_catch_set: u64,
    /// Failed-tick artefacts that did not fit the logger's queue (not stored in the log).
    pub artefacts_dropped: u64,
}

impl OutcomeCounts {
    /// Ticks that fell back, all reasons.
    pub fn fallbacks(&self) -> u64 {
        self.timeout + self.infeasible + self.numerical + self.nan + self.outside_catch_set
    }
}

/// One tick of an optimisation-based controller (the `/solver` channel of the log).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct TickInfo {
    /// `solved` or the fallback reason (`timeout`, `infeasible`, `numerical_error`, `nan`,
    /// `outside_catch_set`).
    pub outcome: &'static str,
    /// QP iterations (0 when no QP was solved).
    pub iterations: u32,
    /// QP solve wall time \[ns\] (0 when no QP was solved).
    pub solve_ns: u32,
}

/// What a controller reports about its run (see [`super::Controller::stats`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerStats {
    /// The controller's log name.
    pub name: &'static str,
    /// Time of `update` (the feedback phase: on the read-to-write path) \[us\].
    pub feedback_us: Distribution,
    /// Time of `after_write` (the preparation for the next sample, off that path) \[us\].
    pub preparation_us: Option<Distribution>,
    /// Wall time of the QP solves of solved ticks \[us\].
    pub qp_solve_us: Option<Distribution>,
    /// QP iterations of solved ticks.
    pub qp_iterations: Option<Distribution>,
    /// Solved ticks and fallbacks by reason.
    pub outcomes: Option<OutcomeCounts>,
    /// |theta - theta_ref| of the estimate against the controller's own reference (the
    /// tracked trajectory or the set-point), on its ticks \[deg\].
    pub tracking_theta_deg: Option<Distribution>,
    /// |alpha - alpha_ref| (wrapped) likewise \[deg\].
    pub tracking_alpha_deg: Option<Distribution>,
}

impl ControllerStats {
    /// The indented block `qube run` prints under `controllers`.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "  {}", self.name);
        let _ = writeln!(s, "    feedback_us        {}", self.feedback_us.line(1));
        if let Some(d) = &self.preparation_us {
            let _ = writeln!(s, "    preparation_us     {}", d.line(1));
        }
        if let Some(d) = &self.qp_solve_us {
            let _ = writeln!(s, "    qp_solve_us        {}", d.line(1));
        }
        if let Some(d) = &self.qp_iterations {
            let _ = writeln!(s, "    qp_iterations      {}", d.line(0));
        }
        if let Some(d) = &self.tracking_theta_deg {
            let _ = writeln!(s, "    track_theta_deg    {}", d.line(2));
        }
        if let Some(d) = &self.tracking_alpha_deg {
            let _ = writeln!(s, "    track_alpha_deg    {}", d.line(2));
        }
        if let Some(o) = &self.outcomes {
            let _ = writeln!(
                s,
                "    outcomes           solved {}  fallbacks {} (timeout {}  infeasible {}  numerical {}  nan {}  outside_catch_set {})  artefacts_dropped {}",
                o.solved,
                o.fallbacks(),
                o.timeout,
                o.infeasible,
                o.numerical,
                o.nan,
                o.outside_catch_set,
                o.artefacts_dropped
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_match_nearest_rank_of_the_sorted_samples() {
        let mut h = Histogram::new(200);
        // 0.5, 1.5, ..., 99.5: the nearest-rank p-quantile lies in bin ceil(100 p) - 1
        for us in 1..=100 {
            h.add(us as f64 - 0.5);
        }
        assert_eq!(h.percentile(0.5), 50.0);
        assert_eq!(h.percentile(0.9), 90.0);
        assert_eq!(h.percentile(0.99), 99.0);
        // capped by the true maximum
        assert_eq!(h.percentile(1.0), 99.5);
        assert!((h.mean() - 50.0).abs() < 1e-9);
        let d = h.distribution();
        assert_eq!((d.count, d.max), (100, 99.5));
        h.add(f64::NAN);
        assert_eq!(h.count(), 100);
    }

    #[test]
    fn integer_series_report_exact_quantiles() {
        let mut h = Histogram::new(100);
        for it in [7, 8, 8, 9, 9, 9, 10, 12, 15, 30] {
            h.add(it as f64);
        }
        let d = h.distribution_int();
        assert_eq!((d.p50, d.p90, d.p99, d.max), (9.0, 15.0, 30.0, 30.0));
        // beyond the last bin: counted in it, maximum exact
        h.add(1000.0);
        assert_eq!(h.percentile_int(1.0), 99.0);
        assert_eq!(h.max(), 1000.0);
    }

    #[test]
    fn empty_is_zero() {
        let h = Histogram::new(10);
        assert_eq!(h.distribution().p99, 0.0);
        assert_eq!(h.distribution().count, 0);
    }

    #[test]
    fn fallbacks_sum_the_reasons() {
        let o = OutcomeCounts {
            solved: 5,
            timeout: 1,
            nan: 2,
            outside_catch_set: 3,
            ..Default::default()
        };
        assert_eq!(o.fallbacks(), 6);
    }
}
