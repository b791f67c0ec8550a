//! The map from upstream request ids to the browser requests they carry.
//!
//! Every browser numbers its own requests, so two browsers may both send id 7.
//! Upstream each request gets an id of its own, unique for the life of the
//! process (and so across reconnects, which master-pc's at-most-once check by
//! `(client_id, id)` relies on); the response is routed back by that id.

use std::collections::HashMap;

use serde_json::Value;

/// Identifies one browser connection for the life of the process.
pub type BrowserId = u64;

/// A browser request in flight upstream.
#[derive(Debug, Clone, PartialEq)]
pub struct Pending {
    /// The browser that asked; only it gets the response.
    pub browser: BrowserId,
    /// The id the browser chose, restored on the response.
    pub id: u64,
    /// The operation, for logs.
    pub op: String,
    /// What the audit log records once the outcome is known.
    pub audit: Option<CommandAudit>,
}

/// A browser command on its way to the audit log: who sent what, when.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandAudit {
    /// The console user.
    pub user: String,
    /// When the browser sent it, Unix time in seconds.
    pub time: f64,
    /// The operation.
    pub op: String,
    /// Its arguments as sent.
    pub args: Value,
}

/// Why a request was not forwarded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// The browser already has a request with this id in flight.
    DuplicateId,
    /// The browser already has `limit` requests in flight.
    TooMany {
        /// The per-browser limit.
        limit: usize,
    },
}

/// The requests in flight on the master link.
#[derive(Debug)]
pub struct RequestTable {
    /// Next upstream id; never reused in this process.
    next: u64,
    /// Requests sent and not yet answered, by upstream id.
    inflight: HashMap<u64, Pending>,
    /// Most requests one browser may have in flight, so one console cannot flood the link.
    per_browser_limit: usize,
}

impl RequestTable {
    /// An empty table allowing `per_browser_limit` requests in flight per browser.
    pub fn new(per_browser_limit: usize) -> Self {
        Self {
            next: 1,
            inflight: HashMap::new(),
            per_browser_limit,
        }
    }

    /// Records a browser request and returns the upstream id to send it with.
    pub fn insert(
        &mut self,
        browser: BrowserId,
        id: u64,
        op: &str,
        audit: Option<CommandAudit>,
    ) -> Result<u64, Refusal> {
        let mut count = 0;
        for p in self.inflight.values().filter(|p| p.browser == browser) {
            if p.id == id {
                return Err(Refusal::DuplicateId);
            }
            count += 1;
        }
        if count >= self.per_browser_limit {
            return Err(Refusal::TooMany {
                limit: self.per_browser_limit,
            });
        }
        let upstream = self.next;
        self.next += 1;
        self.inflight.insert(
            upstream,
            Pending {
                browser,
                id,
                op: op.to_string(),
                audit,
            },
        );
        Ok(upstream)
    }

    /// Takes the request an upstream response answers; `None` when no such request is in flight.
    pub fn complete(&mut self, upstream: u64) -> Option<Pending> {
        self.inflight.remove(&upstream)
    }

    /// Takes every request in flight, oldest first (the link dropped).
    pub fn drain(&mut self) -> Vec<Pending> {
        let mut all: Vec<(u64, Pending)> = self.inflight.drain().collect();
        all.sort_by_key(|(up, _)| *up);
        all.into_iter().map(|(_, p)| p).collect()
    }

    /// Requests in flight.
    pub fn len(&self) -> usize {
        self.inflight.len()
    }

    /// Whether nothing is in flight.
    pub fn is_empty(&self) -> bool {
        self.inflight.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_browsers_with_the_same_id_get_distinct_upstream_ids() {
        let mut t = RequestTable::new(8);
        let a = t.insert(1, 7, "enable", None).unwrap();
        let b = t.insert(2, 7, "disable", None).unwrap();
        assert_ne!(a, b);
        assert_eq!(
            t.complete(b),
            Some(Pending {
                browser: 2,
                id: 7,
                op: "disable".into(),
                audit: None,
            })
        );
        assert_eq!(t.complete(a).unwrap().browser, 1);
    }

    #[test]
    fn a_response_completes_its_request_exactly_once() {
        let mut t = RequestTable::new(8);
        let up = t.insert(1, 3, "stop", None).unwrap();
        assert!(t.complete(up).is_some());
        assert_eq!(t.complete(up), None);
        assert_eq!(t.complete(up + 100), None);
        assert!(t.is_empty());
    }

    #[test]
    fn upstream_ids_are_never_reused_even_after_a_drain() {
        let mut t = RequestTable::new(8);
        let first = t.insert(1, 1, "stop", None).unwrap();
        t.drain();
        let second = t.insert(1, 1, "stop", None).unwrap();
        assert!(second > first);
    }

    #[test]
    fn a_browser_cannot_reuse_an_id_in_flight_or_exceed_its_limit() {
        let mut t = RequestTable::new(2);
        t.insert(1, 1, "stop", None).unwrap();
        assert_eq!(t.insert(1, 1, "stop", None), Err(Refusal::DuplicateId));
        t.insert(1, 2, "stop", None).unwrap();
        assert_eq!(
            t.insert(1, 3, "stop", None),
            Err(Refusal::TooMany { limit: 2 })
        );
        // Another browser is not affected by the first one's load.
        assert!(t.insert(2, 1, "stop", None).is_ok());
        assert_eq!(t.len(), 3);
    }

    #[test]
    fn drain_returns_everything_in_flight_oldest_first() {
        let mut t = RequestTable::new(8);
        t.insert(2, 10, "enable", None).unwrap();
        t.insert(1, 11, "move_j", None).unwrap();
        t.insert(2, 12, "stop", None).unwrap();
        let ids: Vec<u64> = t.drain().into_iter().map(|p| p.id).collect();
        assert_eq!(ids, vec![10, 11, 12]);
        assert!(t.is_empty());
    }
}
