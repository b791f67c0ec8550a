//! Who holds the setpoint block: one Modbus connection writes it at a time, any number read.
//!
//! DESIGN.md §2.2 and issue 4: several clients may read the map, but only
//! one may write the command block; a second writer gets exception 06 (server
//! device busy) until the holder disconnects or has sent nothing for
//! [`HOLD_TIMEOUT`]. Two masters writing setpoints in turn would each see the
//! other's targets as steps, and the sequence watchdog would take two
//! interleaved counters for a live one. Pure: the caller gives the time.

use std::time::{Duration, Instant};

/// How long a holder may stay silent (no request of any kind) before another
/// connection may take the block over.
pub const HOLD_TIMEOUT: Duration = Duration::from_secs(1);

/// The claim on the setpoint block.
#[derive(Debug, Default)]
pub struct CommandBlock {
    /// The holding connection and when it last sent a request; `None` while free.
    holder: Option<(u64, Instant)>,
}

impl CommandBlock {
    /// Notes that connection `conn` sent a request at `now`: a holder's
    /// requests, reads included, keep its claim alive.
    pub fn seen(&mut self, conn: u64, now: Instant) {
        if let Some((c, at)) = &mut self.holder {
            if *c == conn {
                *at = now;
            }
        }
    }

    /// Whether `conn` may write at `now`; takes the block for it when it is
    /// free or its holder has been silent for [`HOLD_TIMEOUT`].
    pub fn claim(&mut self, conn: u64, now: Instant) -> Result<(), Busy> {
        match self.holder {
            Some((c, at)) if c != conn && now.saturating_duration_since(at) < HOLD_TIMEOUT => {
                Err(Busy { holder: c })
            }
            _ => {
                self.holder = Some((conn, now));
                Ok(())
            }
        }
    }

    /// Frees the block if `conn` holds it (the connection closed).
    pub fn release(&mut self, conn: u64) {
        if self.holder.is_some_and(|(c, _)| c == conn) {
            self.holder = None;
        }
    }

    /// The connection holding the block, if any.
    pub fn holder(&self) -> Option<u64> {
        self.holder.map(|(c, _)| c)
    }
}

/// Another connection holds the setpoint block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Busy {
    /// The connection that holds it.
    pub holder: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_writer_at_a_time_until_it_leaves_or_falls_silent() {
        let t0 = Instant::now();
        let mut b = CommandBlock::default();
        assert_eq!(b.claim(1, t0), Ok(()));
        assert_eq!(b.claim(1, t0), Ok(()), "the holder writes again");
        assert_eq!(b.claim(2, t0), Err(Busy { holder: 1 }));
        // Reads keep the holder alive past the timeout of its last write.
        b.seen(1, t0 + Duration::from_millis(900));
        b.seen(2, t0 + Duration::from_millis(950));
        assert_eq!(
            b.claim(2, t0 + Duration::from_millis(1500)),
            Err(Busy { holder: 1 })
        );
        // Silent for a second: the next writer takes over, and the old one is now the second.
        assert_eq!(b.claim(2, t0 + Duration::from_millis(1900)), Ok(()));
        assert_eq!(
            b.claim(1, t0 + Duration::from_millis(1901)),
            Err(Busy { holder: 2 })
        );
        // A connection that closes frees it at once; another's close does not.
        b.release(1);
        assert_eq!(b.holder(), Some(2));
        b.release(2);
        assert_eq!(b.holder(), None);
        assert_eq!(b.claim(1, t0 + Duration::from_millis(1902)), Ok(()));
    }
}
