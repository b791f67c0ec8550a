//! The fan-out policy for one browser: ordered messages queue, telemetry keeps only its latest sample.
//!
//! Telemetry arrives at 50 Hz and each sample supersedes the last, so a
//! browser that reads slowly gets the newest sample instead of a growing
//! backlog. Responses, events and link changes must each arrive, in order;
//! they queue up to a bound, and a browser that falls that far behind is
//! marked overflowed so its session closes instead of eating memory.

use std::collections::VecDeque;

/// Messages waiting to be written to one browser.
#[derive(Debug)]
pub struct Outbox<T> {
    /// Responses, events and link changes, in arrival order.
    queue: VecDeque<T>,
    /// The newest telemetry sample not yet written; a newer one replaces it.
    telemetry: Option<T>,
    /// Most queued messages before the browser counts as too slow.
    capacity: usize,
    /// Set once the queue overflowed; the session must close.
    overflowed: bool,
    /// Telemetry samples replaced before they were written, for metrics.
    stale_dropped: u64,
}

impl<T> Outbox<T> {
    /// An empty outbox holding at most `capacity` ordered messages.
    pub fn new(capacity: usize) -> Self {
        Self {
            queue: VecDeque::new(),
            telemetry: None,
            capacity,
            overflowed: false,
            stale_dropped: 0,
        }
    }

    /// Queues an ordered message; returns false (and drops it) when the browser is too slow.
    pub fn push(&mut self, msg: T) -> bool {
        if self.overflowed || self.queue.len() >= self.capacity {
            self.overflowed = true;
            return false;
        }
        self.queue.push_back(msg);
        true
    }

    /// Offers a telemetry sample; returns true when it replaced one that was never written.
    pub fn offer_telemetry(&mut self, msg: T) -> bool {
        let replaced = self.telemetry.replace(msg).is_some();
        if replaced {
            self.stale_dropped += 1;
        }
        replaced
    }

    /// The next message to write: queued messages first, then the latest telemetry.
    pub fn pop(&mut self) -> Option<T> {
        self.queue.pop_front().or_else(|| self.telemetry.take())
    }

    /// Whether the browser fell too far behind and must be disconnected.
    pub fn is_overflowed(&self) -> bool {
        self.overflowed
    }

    /// Telemetry samples dropped as stale so far.
    pub fn stale_dropped(&self) -> u64 {
        self.stale_dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slow_reader_gets_only_the_latest_telemetry() {
        let mut o = Outbox::new(4);
        assert!(!o.offer_telemetry(1));
        assert!(o.offer_telemetry(2));
        assert!(o.offer_telemetry(3));
        assert_eq!(o.pop(), Some(3));
        assert_eq!(o.pop(), None);
        assert_eq!(o.stale_dropped(), 2);
    }

    #[test]
    fn ordered_messages_come_first_and_in_order() {
        let mut o = Outbox::new(4);
        o.offer_telemetry(100);
        assert!(o.push(1));
        assert!(o.push(2));
        assert_eq!(o.pop(), Some(1));
        assert_eq!(o.pop(), Some(2));
        assert_eq!(o.pop(), Some(100));
        assert_eq!(o.pop(), None);
        assert!(!o.is_overflowed());
    }

    #[test]
    fn a_full_queue_marks_the_browser_overflowed_and_stays_bounded() {
        let mut o = Outbox::new(2);
        assert!(o.push(1));
        assert!(o.push(2));
        assert!(!o.push(3));
        assert!(o.is_overflowed());
        // Draining does not clear the mark: the session must close anyway,
        // because the browser has already missed a message.
        assert_eq!(o.pop(), Some(1));
        assert!(!o.push(4));
        assert_eq!(o.pop(), Some(2));
        assert_eq!(o.pop(), None);
    }

    #[test]
    fn telemetry_never_overflows_the_queue() {
        let mut o = Outbox::new(1);
        for i in 0..1000 {
            o.offer_telemetry(i);
        }
        assert!(!o.is_overflowed());
        assert_eq!(o.pop(), Some(999));
    }
}
