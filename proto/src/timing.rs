//! Cycle timing of a fixed-period loop: deadline-miss accounting, the period-jitter and lateness histograms (motion-ctrl's bus cycle, master-pc's master cycle).
//!
//! The cycle thread is the only writer and the metrics handler the reader, so
//! every field is an atomic: the thread never waits for a reader and a reader
//! never stops the cycle. A reader may see one cycle's fields half updated,
//! which is harmless for statistics.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use crate::metrics::Exposition;

/// Upper bounds of the Prometheus jitter histogram buckets, in microseconds.
pub const JITTER_BUCKETS_US: [u64; 14] = [
    5, 10, 20, 30, 50, 75, 100, 150, 200, 300, 500, 1000, 2000, 5000,
];

/// Resolution-1 µs bins kept for the percentiles: 0 ..= `FINE_BINS - 1` µs, and one overflow bin.
pub const FINE_BINS: usize = 5001;

/// A histogram of durations in whole microseconds (rounded up), 0 to 5 ms, and an overflow count.
#[derive(Debug)]
pub struct MicrosHistogram {
    /// Samples per microsecond: bin `i` holds samples in (i − 1, i] µs.
    bins: Box<[AtomicU64]>,
    /// Samples over the last bin.
    overflow: AtomicU64,
    /// Sum of all samples, ns.
    sum_ns: AtomicU64,
    /// Largest sample, ns.
    max_ns: AtomicU64,
}

impl Default for MicrosHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl MicrosHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        Self {
            bins: (0..FINE_BINS).map(|_| AtomicU64::new(0)).collect(),
            overflow: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
        }
    }

    /// Records one sample; does not allocate or block.
    pub fn record(&self, d: Duration) {
        let ns = d.as_nanos().min(u128::from(u64::MAX)) as u64;
        let us = ns.div_ceil(1000);
        match self.bins.get(us as usize) {
            Some(b) => b.fetch_add(1, Ordering::Relaxed),
            None => self.overflow.fetch_add(1, Ordering::Relaxed),
        };
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.bins
            .iter()
            .map(|b| b.load(Ordering::Relaxed))
            .sum::<u64>()
            + self.overflow.load(Ordering::Relaxed)
    }

    /// Sum of the samples, seconds.
    pub fn sum_seconds(&self) -> f64 {
        self.sum_ns.load(Ordering::Relaxed) as f64 * 1e-9
    }

    /// Largest sample.
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max_ns.load(Ordering::Relaxed))
    }

    /// The smallest whole number of µs that at least fraction `q` of the samples
    /// do not exceed; `None` without samples, or when it lies in the overflow.
    pub fn quantile_us(&self, q: f64) -> Option<u64> {
        let count = self.count();
        if count == 0 {
            return None;
        }
        let want = ((q.clamp(0.0, 1.0) * count as f64).ceil() as u64).max(1);
        let mut acc = 0;
        for (us, b) in self.bins.iter().enumerate() {
            acc += b.load(Ordering::Relaxed);
            if acc >= want {
                return Some(us as u64);
            }
        }
        None
    }

    /// Cumulative buckets (upper bound in seconds, samples ≤ bound) for the exposition format.
    pub fn cumulative_buckets(&self) -> [(f64, u64); JITTER_BUCKETS_US.len()] {
        let mut out = [(0.0, 0); JITTER_BUCKETS_US.len()];
        let mut acc = 0;
        let mut next = 0;
        for (i, bound) in JITTER_BUCKETS_US.iter().enumerate() {
            let end = (*bound as usize + 1).min(FINE_BINS);
            while next < end {
                acc += self.bins[next].load(Ordering::Relaxed);
                next += 1;
            }
            out[i] = (*bound as f64 * 1e-6, acc);
        }
        out
    }
}

/// Timing statistics of a fixed-period loop driven from a monotonic clock.
#[derive(Debug)]
pub struct CycleTiming {
    /// The nominal period, ns.
    period_ns: u64,
    /// When the previous cycle started (ns from the loop's origin, +1 so that 0 means none yet).
    previous_start: AtomicU64,
    /// Cycles run.
    pub cycles: AtomicU64,
    /// Cycles that started more than half a period after their deadline, and periods skipped.
    pub deadline_misses: AtomicU64,
    /// |actual period − nominal period| of each cycle after the first.
    pub jitter: MicrosHistogram,
    /// How late each cycle started against its deadline.
    pub lateness: MicrosHistogram,
}

impl Default for CycleTiming {
    /// Statistics for the design's 2 ms cycle.
    fn default() -> Self {
        Self::new(Duration::from_millis(2))
    }
}

impl CycleTiming {
    /// Statistics for a loop of `period`.
    pub fn new(period: Duration) -> Self {
        Self {
            period_ns: period.as_nanos().clamp(1, u128::from(u64::MAX)) as u64,
            previous_start: AtomicU64::new(0),
            cycles: AtomicU64::new(0),
            deadline_misses: AtomicU64::new(0),
            jitter: MicrosHistogram::new(),
            lateness: MicrosHistogram::new(),
        }
    }

    /// The nominal period.
    pub fn period(&self) -> Duration {
        Duration::from_nanos(self.period_ns)
    }

    /// Records a cycle that was due at `deadline` and started at `start` (both
    /// measured from the same monotonic origin). Returns how many whole periods
    /// the loop is behind, so the caller can skip them rather than burst.
    ///
    /// A cycle that starts more than half a period late is a missed deadline
    /// (the definition); every whole period skipped is one more.
    pub fn record(&self, deadline: Duration, start: Duration) -> u32 {
        self.take(deadline, start, true)
    }

    /// Records a cycle like [`CycleTiming::record`] for a loop that runs the
    /// cycles it owes back to back instead of skipping them: each cycle over
    /// half a period late is one miss, and a stall of k periods is about k.
    pub fn record_catching_up(&self, deadline: Duration, start: Duration) {
        self.take(deadline, start, false);
    }

    fn take(&self, deadline: Duration, start: Duration, skips: bool) -> u32 {
        self.cycles.fetch_add(1, Ordering::Relaxed);
        let late = start.saturating_sub(deadline);
        self.lateness.record(late);
        let late_ns = late.as_nanos().min(u128::from(u64::MAX)) as u64;
        let behind = (late_ns / self.period_ns).min(u64::from(u32::MAX)) as u32;
        if late_ns > self.period_ns / 2 {
            let misses = if skips { behind.max(1) } else { 1 };
            self.deadline_misses
                .fetch_add(u64::from(misses), Ordering::Relaxed);
        }
        let start_ns = start.as_nanos().min(u128::from(u64::MAX - 1)) as u64;
        let prev = self.previous_start.swap(start_ns + 1, Ordering::Relaxed);
        if prev != 0 {
            let actual = start_ns.saturating_sub(prev - 1);
            self.jitter
                .record(Duration::from_nanos(actual.abs_diff(self.period_ns)));
        }
        behind
    }

    /// Deadline misses so far.
    pub fn misses(&self) -> u64 {
        self.deadline_misses.load(Ordering::Relaxed)
    }

    /// Writes the loop's metrics as `{prefix}_cycles_total`,
    /// `{prefix}_deadline_misses_total`, `{prefix}_period_jitter_seconds`
    /// (with `_p50`/`_p99`/`_p999`/`_max` gauges), `{prefix}_lateness_seconds`
    /// (with its quantiles) and `{prefix}_max_lateness_seconds`; `cycle` names
    /// the loop's cycle in the help texts ("bus cycle").
    pub fn render(&self, e: &mut Exposition, prefix: &str, cycle: &str) {
        let seconds = |us: Option<u64>| us.map_or(f64::NAN, |us| us as f64 * 1e-6);
        let mut first = cycle.chars();
        let title: String = first
            .next()
            .map_or(String::new(), |c| c.to_uppercase().chain(first).collect());
        e.counter(
            &format!("{prefix}_cycles_total"),
            &format!("{title}s run."),
            self.cycles.load(Ordering::Relaxed),
        )
        .counter(
            &format!("{prefix}_deadline_misses_total"),
            &format!("{title}s that started more than half a period late, and periods skipped."),
            self.misses(),
        )
        .histogram(
            &format!("{prefix}_period_jitter_seconds"),
            &format!("Deviation of each {cycle}'s period from the nominal period."),
            &self.jitter.cumulative_buckets(),
            self.jitter.sum_seconds(),
            self.jitter.count(),
        );
        for (name, q) in [("p50", 0.5), ("p99", 0.99), ("p999", 0.999)] {
            e.gauge(
                &format!("{prefix}_period_jitter_{name}_seconds"),
                "Period jitter since start at this quantile, rounded up to the µs (NaN before two cycles or past 5 ms).",
                seconds(self.jitter.quantile_us(q)),
            );
        }
        e.gauge(
            &format!("{prefix}_period_jitter_max_seconds"),
            "Largest period jitter since start.",
            self.jitter.max().as_secs_f64(),
        )
        .histogram(
            &format!("{prefix}_lateness_seconds"),
            &format!("How late each {cycle} started against its deadline."),
            &self.lateness.cumulative_buckets(),
            self.lateness.sum_seconds(),
            self.lateness.count(),
        );
        for (name, q) in [("p50", 0.5), ("p99", 0.99), ("p999", 0.999)] {
            e.gauge(
                &format!("{prefix}_lateness_{name}_seconds"),
                "Lateness since start at this quantile, rounded up to the µs (NaN before the first cycle or past 5 ms).",
                seconds(self.lateness.quantile_us(q)),
            );
        }
        e.gauge(
            &format!("{prefix}_max_lateness_seconds"),
            &format!("Largest lateness of a {cycle} against its deadline."),
            self.lateness.max().as_secs_f64(),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn us(v: u64) -> Duration {
        Duration::from_micros(v)
    }

    #[test]
    fn on_time_cycles_are_no_misses() {
        let t = CycleTiming::new(us(2000));
        for k in 0..10 {
            assert_eq!(t.record(us(2000 * k), us(2000 * k + 30)), 0);
        }
        assert_eq!(t.misses(), 0);
        assert_eq!(t.jitter.count(), 9);
        assert_eq!(t.jitter.quantile_us(1.0), Some(0));
        assert_eq!(t.lateness.quantile_us(0.5), Some(30));
        assert_eq!(t.cumulative_buckets_total(), 9);
    }

    impl CycleTiming {
        fn cumulative_buckets_total(&self) -> u64 {
            self.jitter.cumulative_buckets().last().unwrap().1
        }
    }

    #[test]
    fn a_cycle_more_than_half_a_period_late_is_a_miss() {
        let t = CycleTiming::new(us(2000));
        t.record(us(0), us(0));
        // 0.9 ms late: late but not a miss.
        assert_eq!(t.record(us(2000), us(2900)), 0);
        assert_eq!(t.misses(), 0);
        // 1.1 ms late: a miss, no period lost.
        assert_eq!(t.record(us(4000), us(5100)), 0);
        assert_eq!(t.misses(), 1);
        // 4.5 ms late: two whole periods behind, two more misses.
        assert_eq!(t.record(us(6000), us(10_500)), 2);
        assert_eq!(t.misses(), 3);
        assert_eq!(t.lateness.max(), us(4500));
        // Periods 2900, 2200, 5400 µs: jitter 900, 200, 3400 µs.
        assert_eq!(t.jitter.quantile_us(0.34), Some(900));
        assert_eq!(t.jitter.quantile_us(0.33), Some(200));
        assert_eq!(t.jitter.max(), us(3400));
        let b = t.jitter.cumulative_buckets();
        let at = |bound_us: u64| {
            b.iter()
                .find(|(le, _)| (*le - bound_us as f64 * 1e-6).abs() < 1e-12)
                .unwrap()
                .1
        };
        assert_eq!(
            (at(100), at(200), at(1000), at(2000), at(5000)),
            (0, 1, 2, 2, 3)
        );
        assert!((t.jitter.sum_seconds() - 4.5e-3).abs() < 1e-9);
    }

    #[test]
    fn a_loop_that_catches_up_counts_one_miss_per_late_cycle() {
        let t = CycleTiming::new(us(2000));
        t.record_catching_up(us(0), us(0));
        // A 7 ms stall, then the owed cycles back to back, 100 µs apart.
        for (k, start) in [(1, 9_000), (2, 9_100), (3, 9_200), (4, 9_300), (5, 10_100)] {
            t.record_catching_up(us(2000 * k), us(start));
        }
        // 7.0, 5.1, 3.2 and 1.3 ms late: four misses; 0.1 ms: none.
        assert_eq!(t.misses(), 4);
        assert_eq!(t.lateness.max(), us(7000));
    }

    #[test]
    fn quantiles_round_up_to_the_microsecond_and_overflow_is_unknown() {
        let h = MicrosHistogram::new();
        assert_eq!(h.quantile_us(0.5), None);
        for ns in [1, 999, 1000, 1001] {
            h.record(Duration::from_nanos(ns));
        }
        assert_eq!(h.quantile_us(0.5), Some(1));
        assert_eq!(h.quantile_us(1.0), Some(2));
        h.record(Duration::from_millis(50));
        h.record(Duration::from_millis(60));
        assert_eq!(h.count(), 6);
        assert_eq!(h.quantile_us(0.999), None, "lies in the overflow");
        assert_eq!(h.max(), Duration::from_millis(60));
    }
}
