//! At-most-once execution: the record of every request id a client identity has sent, and its response.

use std::collections::{HashMap, VecDeque};

use proto::hmi::Response;

/// Request ids remembered per identity; older ones are forgotten first.
pub const IDS_PER_IDENTITY: usize = 4096;
/// Identities remembered; the least recently seen is forgotten first.
pub const IDENTITIES: usize = 1024;

/// What to do with a request id.
#[derive(Debug, Clone, PartialEq)]
pub enum Claim {
    /// First time: execute it and [`RequestLedger::record`] the response.
    New,
    /// Already executed: send this response again, do not execute.
    Replay(Response),
    /// Being executed right now (by this or an earlier connection).
    InProgress,
}

#[derive(Debug, Default)]
struct IdentityLog {
    /// Response per id; `None` while the request executes.
    entries: HashMap<u64, Option<Response>>,
    /// Ids in the order they arrived, to forget the oldest.
    order: VecDeque<u64>,
}

/// Request ids and responses per client identity (the `client_id` from
/// `hello`, or the session id where the client gave none).
#[derive(Debug, Default)]
pub struct RequestLedger {
    /// One log per identity.
    logs: HashMap<String, IdentityLog>,
    /// Identities in the order they were last used, to forget the oldest.
    recent: VecDeque<String>,
}

impl RequestLedger {
    /// An empty ledger.
    pub fn new() -> Self {
        Self::default()
    }

    /// Claims `id` for `identity`.
    pub fn claim(&mut self, identity: &str, id: u64) -> Claim {
        if !self.logs.contains_key(identity) {
            if self.logs.len() >= IDENTITIES {
                if let Some(old) = self.recent.pop_front() {
                    self.logs.remove(&old);
                }
            }
            self.logs
                .insert(identity.to_owned(), IdentityLog::default());
            self.recent.push_back(identity.to_owned());
        }
        let log = self.logs.get_mut(identity).expect("inserted above");
        match log.entries.get(&id) {
            Some(Some(r)) => Claim::Replay(r.clone()),
            Some(None) => Claim::InProgress,
            None => {
                if log.order.len() >= IDS_PER_IDENTITY {
                    if let Some(old) = log.order.pop_front() {
                        log.entries.remove(&old);
                    }
                }
                log.entries.insert(id, None);
                log.order.push_back(id);
                Claim::New
            }
        }
    }

    /// Records the response of a claimed id.
    pub fn record(&mut self, identity: &str, id: u64, response: &Response) {
        if let Some(slot) = self
            .logs
            .get_mut(identity)
            .and_then(|l| l.entries.get_mut(&id))
        {
            *slot = Some(response.clone());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_repeated_id_replays_the_first_response() {
        let mut l = RequestLedger::new();
        assert_eq!(l.claim("a", 1), Claim::New);
        assert_eq!(l.claim("a", 1), Claim::InProgress);
        let r = Response::ok(1, json!({"x": 1}));
        l.record("a", 1, &r);
        assert_eq!(l.claim("a", 1), Claim::Replay(r));
        // Another identity has its own ids.
        assert_eq!(l.claim("b", 1), Claim::New);
    }

    #[test]
    fn old_ids_are_forgotten_first() {
        let mut l = RequestLedger::new();
        for id in 0..(IDS_PER_IDENTITY as u64 + 1) {
            assert_eq!(l.claim("a", id), Claim::New);
            l.record("a", id, &Response::ok(id, json!({})));
        }
        assert_eq!(l.claim("a", 0), Claim::New);
        assert!(matches!(l.claim("a", 5), Claim::Replay(_)));
    }
}
