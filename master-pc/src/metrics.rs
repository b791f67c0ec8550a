//! The service's counters, shared lock-free between the cycle, the connections and `/metrics`.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::Duration;

use proto::metrics::Exposition;
use proto::timing::CycleTiming;

/// Upper bounds of the Modbus latency histogram, seconds.
pub const LATENCY_BOUNDS_S: [f64; 9] = [
    0.000_1, 0.000_25, 0.000_5, 0.001, 0.002, 0.005, 0.01, 0.05, 0.25,
];

/// A latency histogram with fixed buckets (non-cumulative counts).
#[derive(Debug, Default)]
pub struct Histogram {
    /// Observations per bucket; the last counts those above every bound.
    buckets: [AtomicU64; LATENCY_BOUNDS_S.len() + 1],
    /// Sum of observations, ns.
    sum_ns: AtomicU64,
    /// Number of observations.
    count: AtomicU64,
}

impl Histogram {
    /// Records one observation.
    pub fn observe(&self, d: Duration) {
        let s = d.as_secs_f64();
        let i = LATENCY_BOUNDS_S
            .iter()
            .position(|b| s <= *b)
            .unwrap_or(LATENCY_BOUNDS_S.len());
        self.buckets[i].fetch_add(1, Relaxed);
        self.sum_ns
            .fetch_add(d.as_nanos().min(u128::from(u64::MAX)) as u64, Relaxed);
        self.count.fetch_add(1, Relaxed);
    }

    fn write(&self, e: &mut Exposition, name: &str, help: &str) {
        let mut cumulative = 0;
        let mut buckets = [(0.0, 0); LATENCY_BOUNDS_S.len()];
        for (i, b) in LATENCY_BOUNDS_S.iter().enumerate() {
            cumulative += self.buckets[i].load(Relaxed);
            buckets[i] = (*b, cumulative);
        }
        e.histogram(
            name,
            help,
            &buckets,
            self.sum_ns.load(Relaxed) as f64 * 1e-9,
            self.count.load(Relaxed),
        );
    }
}

/// Every counter of master-pc.
#[derive(Debug, Default)]
pub struct Metrics {
    /// The master cycle's count, deadline misses, period jitter and
    /// lateness, kept as motion-ctrl keeps its bus cycle's.
    pub timing: CycleTiming,
    /// FC23 transactions answered with feedback.
    pub modbus_transactions: AtomicU64,
    /// Transactions that failed in transport (connection lost, bad frame).
    pub modbus_transport_errors: AtomicU64,
    /// Transactions answered with a Modbus exception.
    pub modbus_exceptions: AtomicU64,
    /// Transactions not answered in time.
    pub modbus_timeouts: AtomicU64,
    /// Connections to motion-ctrl established.
    pub modbus_connects: AtomicU64,
    /// Transactions of their own, between two cycles, for an emergency stop.
    pub urgent_transactions: AtomicU64,
    /// FC23 round-trip latency.
    pub modbus_latency: Histogram,
    /// NDJSON clients connected now.
    pub clients: AtomicU64,
    /// NDJSON connections accepted since start.
    pub connections: AtomicU64,
    /// Connections closed at hello (bad token, protocol or first line).
    pub hello_refused: AtomicU64,
    /// Requests answered ok.
    pub requests_ok: AtomicU64,
    /// Requests answered with an error.
    pub requests_error: AtomicU64,
    /// Repeated request ids answered from the record without executing.
    pub requests_replayed: AtomicU64,
    /// Lines that were not a readable message.
    pub bad_lines: AtomicU64,
    /// Telemetry messages dropped because a client read too slowly.
    pub telemetry_dropped: AtomicU64,
}

impl Metrics {
    /// Zeroed counters for a master cycle of `period`.
    pub fn new(period: Duration) -> Self {
        Self {
            timing: CycleTiming::new(period),
            ..Self::default()
        }
    }

    /// The Prometheus text body.
    pub fn render(&self, link_up: bool, state_code: u8) -> String {
        let mut e = Exposition::new();
        let c = |a: &AtomicU64| a.load(Relaxed);
        self.timing.render(&mut e, "modarm_master", "master cycle");
        e.counter(
                "modarm_master_modbus_transactions_total",
                "FC23 transactions answered with feedback.",
                c(&self.modbus_transactions),
            )
            .counter(
                "modarm_master_modbus_transport_errors_total",
                "FC23 transactions that failed in transport.",
                c(&self.modbus_transport_errors),
            )
            .counter(
                "modarm_master_modbus_exceptions_total",
                "FC23 transactions answered with a Modbus exception.",
                c(&self.modbus_exceptions),
            )
            .counter(
                "modarm_master_modbus_timeouts_total",
                "FC23 transactions not answered in time.",
                c(&self.modbus_timeouts),
            )
            .counter(
                "modarm_master_modbus_connects_total",
                "Connections to motion-ctrl established.",
                c(&self.modbus_connects),
            )
            .counter(
                "modarm_master_urgent_transactions_total",
                "FC23 transactions of their own, between two cycles, that carried an emergency stop at once.",
                c(&self.urgent_transactions),
            )
            .gauge(
                "modarm_master_modbus_link_up",
                "1 while motion-ctrl answers and its bus is up.",
                f64::from(u8::from(link_up)),
            )
            .gauge(
                "modarm_master_state",
                "Operator state: 0 disconnected, 1 disabled, 2 enabled, 3 moving, 4 hand_guiding, 5 force_control, 6 protective_stop, 7 emergency_stop, 8 fault.",
                f64::from(state_code),
            )
            .gauge("modarm_master_clients", "NDJSON clients connected.", c(&self.clients) as f64)
            .counter(
                "modarm_master_connections_total",
                "NDJSON connections accepted.",
                c(&self.connections),
            )
            .counter(
                "modarm_master_hello_refused_total",
                "Connections refused at hello.",
                c(&self.hello_refused),
            )
            .counter(
                "modarm_master_requests_ok_total",
                "Requests answered ok.",
                c(&self.requests_ok),
            )
            .counter(
                "modarm_master_requests_error_total",
                "Requests answered with an error.",
                c(&self.requests_error),
            )
            .counter(
                "modarm_master_requests_replayed_total",
                "Repeated request ids answered from the record.",
                c(&self.requests_replayed),
            )
            .counter(
                "modarm_master_bad_lines_total",
                "Lines that were not a readable message.",
                c(&self.bad_lines),
            )
            .counter(
                "modarm_master_telemetry_dropped_total",
                "Telemetry messages dropped for slow clients.",
                c(&self.telemetry_dropped),
            );
        self.modbus_latency.write(
            &mut e,
            "modarm_master_modbus_latency_seconds",
            "FC23 round-trip latency.",
        );
        e.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_histogram_is_cumulative() {
        let m = Metrics::default();
        m.modbus_latency.observe(Duration::from_micros(50));
        m.modbus_latency.observe(Duration::from_micros(700));
        m.modbus_latency.observe(Duration::from_secs(1));
        m.timing.cycles.store(7, Relaxed);
        let s = m.render(true, 2);
        assert!(s.contains("modarm_master_cycles_total 7\n"));
        assert!(s.contains("modarm_master_modbus_latency_seconds_bucket{le=\"0.0001\"} 1\n"));
        assert!(s.contains("modarm_master_modbus_latency_seconds_bucket{le=\"0.001\"} 2\n"));
        assert!(s.contains("modarm_master_modbus_latency_seconds_bucket{le=\"0.25\"} 2\n"));
        assert!(s.contains("modarm_master_modbus_latency_seconds_bucket{le=\"+Inf\"} 3\n"));
        assert!(s.contains("modarm_master_modbus_link_up 1\n"));
    }
}
