//! Bus load from the wire length of every frame seen, over a sliding window of bus cycles.

/// Bus cycles the load is averaged over (100 ms at the default 2 ms cycle).
pub const WINDOW_CYCLES: usize = 50;

/// Bit rate of the bus: classic CAN at 1 Mbit/s, so one bit takes one microsecond.
pub const BITS_PER_SECOND: u64 = 1_000_000;

/// Sliding-window bus load: the bits of each of the last [`WINDOW_CYCLES`] cycles.
#[derive(Debug, Clone)]
pub struct BusLoad {
    /// Bits seen in each cycle of the window, a ring indexed by `next`.
    bits: [u64; WINDOW_CYCLES],
    /// Where the next cycle's bits go.
    next: usize,
    /// Cycles recorded so far, up to the window; early loads average over fewer cycles.
    filled: usize,
    /// Sum of `bits`, kept so that a load is O(1).
    sum: u64,
    /// Length of one bus cycle in microseconds.
    period_us: u64,
}

impl BusLoad {
    /// An empty window for a cycle of `period_us` microseconds.
    pub fn new(period_us: u32) -> Self {
        Self {
            bits: [0; WINDOW_CYCLES],
            next: 0,
            filled: 0,
            sum: 0,
            period_us: u64::from(period_us.max(1)),
        }
    }

    /// Records the bits that crossed the bus during one cycle.
    pub fn push(&mut self, bits: u64) {
        self.sum = self.sum - self.bits[self.next] + bits;
        self.bits[self.next] = bits;
        self.next = (self.next + 1) % WINDOW_CYCLES;
        self.filled = (self.filled + 1).min(WINDOW_CYCLES);
    }

    /// Load over the window in 0.1 % (per mille) of the bus capacity.
    pub fn per_mille(&self) -> u16 {
        if self.filled == 0 {
            return 0;
        }
        let capacity = self.filled as u64 * self.period_us * BITS_PER_SECOND / 1_000_000;
        (self.sum * 1000 / capacity).min(u64::from(u16::MAX)) as u16
    }

    /// Load over the window as a fraction of the capacity (1.0 = saturated).
    pub fn fraction(&self) -> f64 {
        f64::from(self.per_mille()) / 1000.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::canopen::{sync_frame, Rpdo1, Tpdo1};

    #[test]
    fn six_joints_at_two_milliseconds_is_under_three_quarters() {
        // One cycle: SYNC + 6 RPDO1 + 6 TPDO1, as in DESIGN.md §2.3.
        let mut bits = u64::from(sync_frame().wire_bits());
        for n in 1..=6 {
            bits += u64::from(Rpdo1::default().frame(n).wire_bits());
            bits += u64::from(Tpdo1::default().frame(n).wire_bits());
        }
        let mut load = BusLoad::new(2000);
        for _ in 0..WINDOW_CYCLES * 2 {
            load.push(bits);
        }
        let pm = load.per_mille();
        assert!((550..=750).contains(&pm), "load {pm} per mille");
    }

    #[test]
    fn window_slides() {
        let mut load = BusLoad::new(1000);
        load.push(1000);
        assert_eq!(load.per_mille(), 1000);
        for _ in 0..WINDOW_CYCLES {
            load.push(0);
        }
        assert_eq!(load.per_mille(), 0);
        load.push(500);
        assert_eq!(load.per_mille(), 10);
    }
}
