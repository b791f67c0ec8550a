//! Cycle timing: deadline-miss accounting and the period-jitter histogram of the SYNC producer.

use std::time::Duration;

/// Upper bounds of the jitter histogram buckets, in microseconds.
pub const JITTER_BUCKETS_US: [u64; 10] = [10, 25, 50, 100, 200, 500, 1000, 2000, 5000, 10000];

/// Timing statistics of a fixed-period loop driven from a monotonic clock.
#[derive(Debug, Clone)]
pub struct CycleTiming {
    /// The nominal period.
    period: Duration,
    /// When the previous cycle started, to measure the period actually achieved.
    previous_start: Option<Duration>,
    /// Cycles run.
    pub cycles: u64,
    /// Cycles that started more than one period after their deadline (or were skipped).
    pub deadline_misses: u64,
    /// Count per bucket of |actual period − nominal period| (not cumulative).
    pub jitter_counts: [u64; JITTER_BUCKETS_US.len()],
    /// Jitter samples over the last bucket.
    pub jitter_overflow: u64,
    /// Sum of all jitter samples, seconds.
    pub jitter_sum: f64,
    /// Largest lateness seen against a deadline.
    pub max_lateness: Duration,
}

impl CycleTiming {
    /// Statistics for a loop of `period`.
    pub fn new(period: Duration) -> Self {
        Self {
            period,
            previous_start: None,
            cycles: 0,
            deadline_misses: 0,
            jitter_counts: [0; JITTER_BUCKETS_US.len()],
            jitter_overflow: 0,
            jitter_sum: 0.0,
            max_lateness: Duration::ZERO,
        }
    }

    /// Records a cycle that was due at `deadline` and started at `start` (both
    /// measured from the same monotonic origin). Returns how many whole periods
    /// the loop is behind, so the caller can skip them rather than burst.
    pub fn record(&mut self, deadline: Duration, start: Duration) -> u32 {
        self.cycles += 1;
        let late = start.saturating_sub(deadline);
        self.max_lateness = self.max_lateness.max(late);
        let behind = (late.as_nanos() / self.period.as_nanos().max(1)) as u32;
        if late > self.period {
            self.deadline_misses += u64::from(behind);
        }
        if let Some(prev) = self.previous_start {
            let actual = start.saturating_sub(prev);
            let jitter = actual.abs_diff(self.period);
            self.jitter_sum += jitter.as_secs_f64();
            let us = jitter.as_micros() as u64;
            match JITTER_BUCKETS_US.iter().position(|b| us <= *b) {
                Some(i) => self.jitter_counts[i] += 1,
                None => self.jitter_overflow += 1,
            }
        }
        self.previous_start = Some(start);
        behind
    }

    /// Cumulative buckets (upper bound in seconds, samples ≤ bound) for the exposition format.
    pub fn cumulative_buckets(&self) -> [(f64, u64); JITTER_BUCKETS_US.len()] {
        let mut out = [(0.0, 0); JITTER_BUCKETS_US.len()];
        let mut acc = 0;
        for (i, b) in JITTER_BUCKETS_US.iter().enumerate() {
            acc += self.jitter_counts[i];
            out[i] = (*b as f64 * 1e-6, acc);
        }
        out
    }

    /// Jitter samples recorded (one per cycle after the first).
    pub fn jitter_samples(&self) -> u64 {
        self.jitter_counts.iter().sum::<u64>() + self.jitter_overflow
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
        let mut t = CycleTiming::new(us(2000));
        for k in 0..10 {
            assert_eq!(t.record(us(2000 * k), us(2000 * k + 30)), 0);
        }
        assert_eq!(t.deadline_misses, 0);
        assert_eq!(t.jitter_samples(), 9);
        assert_eq!(t.jitter_counts[0], 9);
    }

    #[test]
    fn a_cycle_more_than_a_period_late_is_a_miss() {
        let mut t = CycleTiming::new(us(2000));
        t.record(us(0), us(0));
        // 1.9 ms late: late but not a miss.
        assert_eq!(t.record(us(2000), us(3900)), 0);
        assert_eq!(t.deadline_misses, 0);
        // 4.5 ms late: two whole periods behind, two misses.
        assert_eq!(t.record(us(4000), us(8500)), 2);
        assert_eq!(t.deadline_misses, 2);
        assert_eq!(t.max_lateness, us(4500));
        let b = t.cumulative_buckets();
        assert_eq!(b.last().unwrap().1 + t.jitter_overflow, 2);
    }
}
