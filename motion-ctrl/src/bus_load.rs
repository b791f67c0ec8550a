//! Bus load from the wire length of every frame seen, over a sliding window of bus cycles; and the budget of one cycle, checked at start.

/// Bits a classic 11-bit-id data frame of `bytes` payload bytes can take on
/// the wire at most: 44 + 8·n bits of frame and 3 of intermission, and a stuff
/// bit after every 4 of the 34 + 8·n bits from start of frame to the end of
/// the CRC in the worst case (after the first 5). The schedulability bound of
/// CAN (Tindell and Burns; Davis et al. 2007).
pub const fn worst_case_frame_bits(bytes: u32) -> u32 {
    47 + 8 * bytes + (34 + 8 * bytes - 1) / 4
}

/// Bus cycles the load is averaged over (100 ms at the default 2 ms cycle).
pub const WINDOW_CYCLES: usize = 50;

/// Bit rate of the bus: classic CAN at 1 Mbit/s, so one bit takes one microsecond.
pub const BITS_PER_SECOND: u64 = 1_000_000;

/// How often the drives send TPDO2 (velocity actual and error code, their
/// diagnostics), µs, whatever the bus cycle: motion-ctrl differences the
/// SYNC-sampled positions for velocity every cycle and gets faults by EMCY,
/// so TPDO2 only repeats the error code in case an EMCY was missed.
pub const TPDO2_PERIOD_US: u32 = 100_000;

/// Heartbeat period of every node, the master's included, µs (0x1017 = 100 ms).
pub const HEARTBEAT_PERIOD_US: u32 = 100_000;

/// TPDO2's transmission type for a bus cycle of `cycle_us`: every Nth SYNC
/// (CiA 301 types 1–240), N chosen so that TPDO2 comes every [`TPDO2_PERIOD_US`].
pub fn tpdo2_every(cycle_us: u32) -> u8 {
    let n = (TPDO2_PERIOD_US + cycle_us / 2) / cycle_us.max(1);
    n.clamp(1, 240) as u8
}

/// What one bus cycle puts on the wire with `dof` drives, frame by frame, in
/// bits with worst-case stuffing ([`worst_case_frame_bits`]), intermission
/// included. The live load (feedback register 5) counts each frame's real
/// stuffing instead, and is lower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleBudget {
    /// Drives on the bus.
    pub dof: usize,
    /// Bus cycle, µs.
    pub cycle_us: u32,
    /// SYNC, 0 bytes, once per cycle.
    pub sync: u32,
    /// RPDO1 (controlword, target position), 6 bytes, per drive per cycle.
    pub rpdo1: u32,
    /// TPDO1 (statusword, position, torque), 8 bytes, per drive per cycle.
    pub tpdo1: u32,
    /// TPDO2 (velocity, error code), 6 bytes, per drive every `tpdo2_every` cycles.
    pub tpdo2: u32,
    /// TPDO2's transmission type: every this many SYNCs.
    pub tpdo2_every: u8,
    /// Heartbeat, 1 byte, per node (drives and master) every 100 ms.
    pub heartbeat: u32,
}

impl CycleBudget {
    /// The budget of `dof` drives at a cycle of `cycle_us`.
    pub fn new(dof: usize, cycle_us: u32) -> Self {
        Self {
            dof,
            cycle_us: cycle_us.max(1),
            sync: worst_case_frame_bits(0),
            rpdo1: worst_case_frame_bits(6),
            tpdo1: worst_case_frame_bits(8),
            tpdo2: worst_case_frame_bits(6),
            tpdo2_every: tpdo2_every(cycle_us),
            heartbeat: worst_case_frame_bits(1),
        }
    }

    /// Bits of every cycle: SYNC and each drive's RPDO1 and TPDO1.
    pub fn cyclic_bits(&self) -> u32 {
        self.sync + self.dof as u32 * (self.rpdo1 + self.tpdo1)
    }

    /// Bits of one cycle on average: the cyclic frames, each drive's share of
    /// TPDO2 and every node's share of heartbeats.
    pub fn mean_bits(&self) -> f64 {
        let dof = self.dof as f64;
        let tpdo2 = dof * f64::from(self.tpdo2) / f64::from(self.tpdo2_every);
        let heartbeats = (dof + 1.0) * f64::from(self.heartbeat) * f64::from(self.cycle_us)
            / f64::from(HEARTBEAT_PERIOD_US);
        f64::from(self.cyclic_bits()) + tpdo2 + heartbeats
    }

    /// Bits of the busiest cycle: the cyclic frames, the TPDO2s that fall in
    /// one cycle (the drives stagger them by node id, so one while N is at
    /// least the drive count) and every heartbeat at once (they are not
    /// synchronised and may coincide).
    pub fn worst_bits(&self) -> u32 {
        let n = usize::from(self.tpdo2_every.max(1));
        let tpdo2s = self.dof.div_ceil(n) as u32;
        self.cyclic_bits() + tpdo2s * self.tpdo2 + (self.dof as u32 + 1) * self.heartbeat
    }

    /// Mean load as a fraction of the 1 Mbit/s bus.
    pub fn load(&self) -> f64 {
        self.mean_bits() / self.capacity_bits()
    }

    /// Load of the busiest cycle as a fraction of one cycle's capacity.
    pub fn worst_load(&self) -> f64 {
        f64::from(self.worst_bits()) / self.capacity_bits()
    }

    fn capacity_bits(&self) -> f64 {
        f64::from(self.cycle_us) * BITS_PER_SECOND as f64 / 1e6
    }
}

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
    use proto::canopen::{sync_frame, NmtState, Rpdo1, Tpdo1, Tpdo2};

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
    fn the_budget_counts_each_frame_with_its_worst_stuffing() {
        // The bound is never below a real frame's length, stuffing counted exactly.
        let frames = [
            (sync_frame(), 0),
            (Rpdo1::default().frame(1), 6),
            (Tpdo1::default().frame(6), 8),
            (Tpdo2::default().frame(3), 6),
            (NmtState::Operational.heartbeat(127), 1),
        ];
        for (f, n) in frames {
            assert!(f.wire_bits() <= worst_case_frame_bits(n), "{f:?}");
        }
        let b = CycleBudget::new(6, 2000);
        assert_eq!(
            (b.sync, b.rpdo1, b.tpdo1, b.tpdo2, b.heartbeat),
            (55, 115, 135, 115, 65)
        );
        assert_eq!(b.tpdo2_every, 50);
        assert_eq!(b.cyclic_bits(), 55 + 6 * (115 + 135));
        assert_eq!(b.worst_bits(), 1555 + 115 + 7 * 65);
        let mean = b.mean_bits();
        assert!((mean - (1555.0 + 6.0 * 115.0 / 50.0 + 7.0 * 65.0 / 50.0)).abs() < 1e-9);
        assert!((b.load() - 0.789).abs() < 0.001, "{}", b.load());
        assert_eq!(tpdo2_every(1000), 100);
        assert_eq!(tpdo2_every(500), 200);
        assert_eq!(tpdo2_every(100), 240);
        assert_eq!(tpdo2_every(100_000), 1);
        // At 1 ms the cyclic frames of 6 drives alone need 155.5 % of the bus;
        // 3 drives fit, over the 70 % line; 2 are under it.
        assert!((CycleBudget::new(6, 1000).load() - 1.566).abs() < 0.001);
        assert!(CycleBudget::new(4, 1000).load() > 1.0);
        assert!(CycleBudget::new(3, 1000).load() < 1.0);
        assert!(CycleBudget::new(3, 1000).load() > 0.7);
        assert!(CycleBudget::new(2, 1000).load() < 0.7);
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
