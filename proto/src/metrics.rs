//! Prometheus text exposition format (version 0.0.4), written by every service's `GET /metrics`.

use std::fmt::Write;

/// Builds one exposition body.
#[derive(Debug, Default)]
pub struct Exposition {
    body: String,
}

impl Exposition {
    /// An empty body.
    pub fn new() -> Self {
        Self::default()
    }

    /// A monotonically increasing counter.
    pub fn counter(&mut self, name: &str, help: &str, value: u64) -> &mut Self {
        self.header(name, help, "counter");
        let _ = writeln!(self.body, "{name} {value}");
        self
    }

    /// A gauge.
    pub fn gauge(&mut self, name: &str, help: &str, value: f64) -> &mut Self {
        self.header(name, help, "gauge");
        let _ = writeln!(self.body, "{name} {value}");
        self
    }

    /// A histogram from cumulative bucket counts: `buckets` are (upper bound, count ≤ bound).
    pub fn histogram(
        &mut self,
        name: &str,
        help: &str,
        buckets: &[(f64, u64)],
        sum: f64,
        count: u64,
    ) -> &mut Self {
        self.header(name, help, "histogram");
        for (le, c) in buckets {
            let _ = writeln!(self.body, "{name}_bucket{{le=\"{le}\"}} {c}");
        }
        let _ = writeln!(self.body, "{name}_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(self.body, "{name}_sum {sum}");
        let _ = writeln!(self.body, "{name}_count {count}");
        self
    }

    fn header(&mut self, name: &str, help: &str, kind: &str) {
        let _ = writeln!(self.body, "# HELP {name} {help}");
        let _ = writeln!(self.body, "# TYPE {name} {kind}");
    }

    /// The finished body.
    pub fn finish(self) -> String {
        self.body
    }
}

/// Content type of the exposition format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_the_text_format() {
        let mut e = Exposition::new();
        e.counter("modarm_cycles_total", "Cycles run.", 3)
            .histogram("modarm_jitter_seconds", "Jitter.", &[(0.001, 2)], 0.0005, 3);
        let s = e.finish();
        assert!(s.contains("# TYPE modarm_cycles_total counter\nmodarm_cycles_total 3\n"));
        assert!(s.contains("modarm_jitter_seconds_bucket{le=\"+Inf\"} 3\n"));
    }
}
