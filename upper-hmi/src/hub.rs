//! The browsers connected now, the link state they see, the latest telemetry, and the relay's counters.
//!
//! The master link writes into the hub and never waits on a browser: every
//! message lands in the browser's [`Outbox`] and its session task is woken.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use axum::extract::ws::Utf8Bytes;
use proto::hmi::AssemblyInfo;
use tokio::sync::Notify;

use crate::auth::SessionInfo;
use crate::console::{ConsoleMessage, ConsoleWelcome, LinkState};
use crate::outbox::Outbox;
use crate::requests::{BrowserId, CommandAudit};
use crate::store::{AuditEntry, AuditLog};

/// Telemetry rate to browsers unless configured (`--telemetry-hz`): enough for a smooth 3D view and plots.
pub const DEFAULT_TELEMETRY_HZ: f64 = 30.0;

/// Picks which of the master's telemetry samples go to browsers, for a lower display rate.
///
/// Samples are judged by the master-cycle time stamped in them, not by when
/// they arrive, so the transport's jitter does not cost slots; 50 Hz in gives
/// 30 Hz out as three of every five samples, and a rate at or above the
/// master's passes every sample.
#[derive(Debug, Clone)]
pub struct Decimator {
    /// Seconds between samples passed on.
    period: f64,
    /// Sample time from which the next sample may be passed on; `None` before the first.
    next_due: Option<f64>,
}

impl Decimator {
    /// A decimator passing at most `hz` samples per second (every sample for an infinite `hz`).
    pub fn new(hz: f64) -> Decimator {
        Decimator {
            period: if hz.is_finite() && hz > 0.0 {
                1.0 / hz
            } else {
                0.0
            },
            next_due: None,
        }
    }

    /// Whether the sample stamped `time` (s) is passed on.
    pub fn pass(&mut self, time: f64) -> bool {
        match self.next_due {
            // A sample up to half a period early takes its slot: slots advance by
            // exactly one period, so the rate out stays the configured one however
            // the master's stamps jitter.
            Some(due) if time + 0.5 * self.period < due && time > due - 2.0 * self.period - 1.0 => {
                false
            }
            Some(due) => {
                let next = due + self.period;
                // After a gap (link down, a stalled master) or a clock step back
                // start again from this sample instead of bursting to catch up.
                self.next_due = Some(
                    if next + self.period < time || time < due - self.period - 1.0 {
                        time + self.period
                    } else {
                        next
                    },
                );
                true
            }
            None => {
                self.next_due = Some(time + self.period);
                true
            }
        }
    }
}

/// Ordered messages a browser may have waiting before it counts as too slow.
pub const OUTBOX_CAPACITY: usize = 256;

/// One browser's side of the hub.
#[derive(Debug)]
pub struct BrowserSlot {
    /// Messages waiting to be written to this browser.
    outbox: Mutex<Outbox<Utf8Bytes>>,
    /// Wakes the session's writer when the outbox gains a message.
    ready: Notify,
}

impl BrowserSlot {
    /// The next message to write, if any.
    pub fn pop(&self) -> Option<Utf8Bytes> {
        lock(&self.outbox).pop()
    }

    /// Whether the browser fell too far behind and must be closed.
    pub fn is_overflowed(&self) -> bool {
        lock(&self.outbox).is_overflowed()
    }

    /// Resolves once a message has been added since the last call.
    pub async fn ready(&self) {
        self.ready.notified().await
    }

    fn push(&self, msg: Utf8Bytes) -> bool {
        let ok = lock(&self.outbox).push(msg);
        self.ready.notify_one();
        ok
    }

    fn offer_telemetry(&self, msg: Utf8Bytes) -> bool {
        let replaced = lock(&self.outbox).offer_telemetry(msg);
        self.ready.notify_one();
        replaced
    }
}

/// Counters behind `/metrics`.
#[derive(Debug, Default)]
pub struct Counters {
    /// Browser WebSocket sessions opened.
    pub browsers_opened: AtomicU64,
    /// Browser sessions closed because their outbox overflowed.
    pub browsers_too_slow: AtomicU64,
    /// Messages handed to browsers' outboxes (every kind, every browser).
    pub messages_to_browsers: AtomicU64,
    /// Telemetry samples a slow browser never got because a newer one replaced them.
    pub telemetry_stale_dropped: AtomicU64,
    /// Browser requests forwarded to master-pc.
    pub requests_forwarded: AtomicU64,
    /// master-pc responses routed back to their browser.
    pub responses_relayed: AtomicU64,
    /// Telemetry samples not sent to browsers to keep to the display rate.
    pub telemetry_decimated: AtomicU64,
    /// Requests answered `unavailable` because the link was down or dropped.
    pub requests_unavailable: AtomicU64,
    /// Browser messages refused as malformed.
    pub browser_bad_requests: AtomicU64,
    /// Lines from master-pc that could not be read or routed.
    pub master_bad_lines: AtomicU64,
    /// Connection attempts to master-pc.
    pub link_attempts: AtomicU64,
    /// Times the link came up after having been up before.
    pub link_reconnects: AtomicU64,
    /// Times the link went down after having been up.
    pub link_losses: AtomicU64,
}

impl Counters {
    /// Adds one to `counter`.
    pub fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Reads `counter`.
    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Ordering::Relaxed)
    }
}

/// Shared state between the master link and the browser sessions.
#[derive(Debug)]
pub struct Hub {
    /// Browsers connected now.
    browsers: Mutex<HashMap<BrowserId, Arc<BrowserSlot>>>,
    /// Source of browser ids.
    next_browser: AtomicU64,
    /// The link as browsers and `/healthz` see it.
    link: Mutex<LinkState>,
    /// The assembly from the last welcome, kept while the link is down.
    assembly: Mutex<Option<AssemblyInfo>>,
    /// The last telemetry message as sent to browsers, for `/api/state` and new browsers.
    latest_telemetry: Mutex<Option<Utf8Bytes>>,
    /// What `/metrics` reports.
    pub counters: Counters,
    /// Browsers connected now, watched by the master link: the console asks for
    /// the operator role only while someone is at it.
    occupancy: tokio::sync::watch::Sender<usize>,
    /// Where completed browser commands are recorded; `None` in unit tests.
    audit: Option<AuditLog>,
    /// Which telemetry samples go to browsers.
    decimator: Mutex<Decimator>,
}

impl Hub {
    /// A hub with no browsers and the link not yet connected to `master`.
    pub fn new(master: &str) -> Self {
        Self {
            browsers: Mutex::new(HashMap::new()),
            next_browser: AtomicU64::new(1),
            link: Mutex::new(LinkState {
                connected: false,
                detail: format!("connecting to master-pc at {master}"),
                role: None,
                assembly: None,
            }),
            assembly: Mutex::new(None),
            latest_telemetry: Mutex::new(None),
            counters: Counters::default(),
            occupancy: tokio::sync::watch::Sender::new(0),
            audit: None,
            decimator: Mutex::new(Decimator::new(DEFAULT_TELEMETRY_HZ)),
        }
    }

    /// The same hub, sending browsers at most `hz` telemetry samples per second.
    pub fn with_telemetry_hz(self, hz: f64) -> Self {
        *lock(&self.decimator) = Decimator::new(hz);
        self
    }

    /// The same hub, recording every completed browser command in `audit`.
    pub fn with_audit(mut self, audit: AuditLog) -> Self {
        self.audit = Some(audit);
        self
    }

    /// Records a browser command's outcome in the audit log.
    pub fn settle(&self, ticket: Option<CommandAudit>, response: &proto::hmi::Response) {
        let (Some(t), Some(log)) = (ticket, &self.audit) else {
            return;
        };
        let (ok, outcome) = match &response.error {
            None => (true, "ok".to_string()),
            Some(e) => (
                false,
                format!(
                    "{}: {}",
                    serde_json::to_value(e.code)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_string))
                        .unwrap_or_default(),
                    e.message
                ),
            ),
        };
        log.record(AuditEntry {
            id: None,
            time: t.time,
            user: Some(t.user),
            kind: "command".into(),
            op: Some(t.op),
            args: Some(t.args),
            outcome,
            ok,
        });
    }

    /// A receiver that sees the number of browsers change.
    pub fn watch_occupancy(&self) -> tokio::sync::watch::Receiver<usize> {
        self.occupancy.subscribe()
    }

    /// Registers a browser logged in as `who`; its outbox already holds the welcome and the latest telemetry.
    pub fn attach(&self, who: Option<&SessionInfo>) -> (BrowserId, Arc<BrowserSlot>) {
        let id = self.next_browser.fetch_add(1, Ordering::Relaxed);
        let slot = Arc::new(BrowserSlot {
            outbox: Mutex::new(Outbox::new(OUTBOX_CAPACITY)),
            ready: Notify::new(),
        });
        // The browsers lock is held while the welcome is built so that a link
        // change either shows in the welcome or follows it as a `link` message.
        let mut browsers = lock(&self.browsers);
        let mut link = lock(&self.link).clone();
        link.assembly = None;
        let welcome = ConsoleMessage::Welcome(ConsoleWelcome {
            server: format!("upper-hmi {}", env!("CARGO_PKG_VERSION")),
            browser: id,
            user: who.map(|w| w.user.clone()),
            role: who.map(|w| w.role),
            assembly: lock(&self.assembly).clone(),
            link,
        });
        slot.push(encode(&welcome));
        if let Some(t) = lock(&self.latest_telemetry).clone() {
            slot.offer_telemetry(t);
        }
        browsers.insert(id, slot.clone());
        self.occupancy.send_replace(browsers.len());
        Counters::bump(&self.counters.browsers_opened);
        (id, slot)
    }

    /// Forgets a browser whose session ended.
    pub fn detach(&self, id: BrowserId) {
        let mut browsers = lock(&self.browsers);
        browsers.remove(&id);
        self.occupancy.send_replace(browsers.len());
    }

    /// Browsers connected now.
    pub fn browser_count(&self) -> usize {
        lock(&self.browsers).len()
    }

    /// Queues `msg` for one browser; false when that browser is gone.
    pub fn send_to(&self, id: BrowserId, msg: &ConsoleMessage) -> bool {
        let slot = lock(&self.browsers).get(&id).cloned();
        match slot {
            Some(slot) => {
                self.queue(id, &slot, encode(msg));
                true
            }
            None => false,
        }
    }

    /// Queues `msg` for every browser.
    pub fn broadcast(&self, msg: &ConsoleMessage) {
        let text = encode(msg);
        for (id, slot) in self.slots() {
            self.queue(id, &slot, text.clone());
        }
    }

    /// Keeps a telemetry message for `/api/state` and new browsers, and offers it
    /// to every browser (latest value wins) when the display rate allows.
    pub fn publish_telemetry(&self, msg: &ConsoleMessage) {
        let text = encode(msg);
        *lock(&self.latest_telemetry) = Some(text.clone());
        let time = match msg {
            ConsoleMessage::Telemetry(t) => t.time,
            _ => 0.0,
        };
        if !lock(&self.decimator).pass(time) {
            Counters::bump(&self.counters.telemetry_decimated);
            return;
        }
        for (_, slot) in self.slots() {
            Counters::bump(&self.counters.messages_to_browsers);
            if slot.offer_telemetry(text.clone()) {
                Counters::bump(&self.counters.telemetry_stale_dropped);
            }
        }
    }

    /// Records a new link state and tells every browser.
    ///
    /// When the link goes down the kept telemetry is dropped: a position from
    /// a lost link is history, and `/api/state` must not present it as the arm's.
    pub fn set_link(&self, state: LinkState) {
        if !state.connected {
            *lock(&self.latest_telemetry) = None;
        }
        if let Some(a) = &state.assembly {
            *lock(&self.assembly) = Some(a.clone());
        }
        {
            let mut link = lock(&self.link);
            *link = state.clone();
            link.assembly = None;
        }
        self.broadcast(&ConsoleMessage::Link(state));
    }

    /// The assembly from master-pc's last welcome.
    pub fn assembly(&self) -> Option<AssemblyInfo> {
        lock(&self.assembly).clone()
    }

    /// The link state now (without the assembly).
    pub fn link(&self) -> LinkState {
        lock(&self.link).clone()
    }

    /// The last telemetry message, as JSON text.
    pub fn latest_telemetry(&self) -> Option<Utf8Bytes> {
        lock(&self.latest_telemetry).clone()
    }

    fn slots(&self) -> Vec<(BrowserId, Arc<BrowserSlot>)> {
        lock(&self.browsers)
            .iter()
            .map(|(id, s)| (*id, s.clone()))
            .collect()
    }

    fn queue(&self, id: BrowserId, slot: &BrowserSlot, text: Utf8Bytes) {
        Counters::bump(&self.counters.messages_to_browsers);
        if !slot.push(text) {
            tracing::warn!(
                browser = id,
                "browser is too slow: {OUTBOX_CAPACITY} messages waiting; closing its session"
            );
        }
    }
}

/// A console message as WebSocket text.
pub fn encode(msg: &ConsoleMessage) -> Utf8Bytes {
    Utf8Bytes::from(serde_json::to_string(msg).expect("console messages serialize"))
}

/// Locks `m`, recovering from a panic elsewhere: every critical section here leaves the data consistent.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    fn kinds(slot: &BrowserSlot) -> Vec<String> {
        std::iter::from_fn(|| slot.pop())
            .map(|t| {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                v["type"].as_str().unwrap().to_string()
            })
            .collect()
    }

    #[test]
    fn fifty_hertz_in_gives_thirty_out_and_a_gap_does_not_burst() {
        let mut d = Decimator::new(30.0);
        let t0 = 1.765e9;
        let passed = (0..500)
            .filter(|i| d.pass(t0 + 0.02 * f64::from(*i)))
            .count();
        assert_eq!(passed, 300);
        // Stamps jittering by ±4 ms still give 30 Hz.
        let mut d = Decimator::new(30.0);
        let jitter = [0.0, 0.004, -0.004, 0.002, -0.003];
        let passed = (0..500)
            .filter(|i| d.pass(t0 + 0.02 * f64::from(*i) + jitter[*i as usize % 5]))
            .count();
        assert!((299..=301).contains(&passed), "{passed}");
        // Two seconds of silence, then samples again: one passes, not a catch-up burst.
        let t1 = t0 + 12.0;
        let burst = (0..3)
            .filter(|i| d.pass(t1 + 0.001 * f64::from(*i)))
            .count();
        assert_eq!(burst, 1);
        // A clock stepped back an hour does not stop the stream.
        assert!(d.pass(t0 - 3600.0));
        // At the master's rate or above every sample passes.
        let mut all = Decimator::new(50.0);
        assert!((0..100).all(|i| all.pass(t0 + 0.02 * f64::from(i))));
    }

    #[test]
    fn a_new_browser_gets_the_welcome_first() {
        let hub = Hub::new("127.0.0.1:7100");
        let (_, slot) = hub.attach(None);
        assert_eq!(kinds(&slot), vec!["welcome"]);
    }

    #[test]
    fn a_message_for_one_browser_reaches_only_that_browser() {
        let hub = Hub::new("m:1");
        let (a, sa) = hub.attach(None);
        let (_, sb) = hub.attach(None);
        kinds(&sa);
        kinds(&sb);
        let msg = ConsoleMessage::Link(hub.link());
        assert!(hub.send_to(a, &msg));
        assert_eq!(kinds(&sa), vec!["link"]);
        assert!(kinds(&sb).is_empty());
        hub.detach(a);
        assert!(!hub.send_to(a, &msg));
        assert_eq!(hub.browser_count(), 1);
    }

    fn down() -> LinkState {
        LinkState {
            connected: false,
            detail: "lost".into(),
            role: None,
            assembly: None,
        }
    }

    #[test]
    fn telemetry_goes_to_every_browser_and_is_forgotten_when_the_link_drops() {
        let hub = Hub::new("m:1").with_telemetry_hz(f64::INFINITY);
        let (_, sa) = hub.attach(None);
        let (_, sb) = hub.attach(None);
        kinds(&sa);
        kinds(&sb);
        let t: ConsoleMessage = serde_json::from_value(serde_json::json!({
            "type":"telemetry","seq":1,"time":0.0,"state":"disabled","joints":[],
            "tcp":{"position":[0.0,0.0,0.0],"rpy":[0.0,0.0,0.0]},"faults":[]
        }))
        .unwrap();
        hub.publish_telemetry(&t);
        hub.publish_telemetry(&t);
        assert_eq!(kinds(&sa), vec!["telemetry"]);
        assert_eq!(kinds(&sb), vec!["telemetry"]);
        assert_eq!(Counters::get(&hub.counters.telemetry_stale_dropped), 2);
        assert!(hub.latest_telemetry().is_some());
        hub.set_link(down());
        assert!(hub.latest_telemetry().is_none());
        assert_eq!(kinds(&sa), vec!["link"]);
        // A browser that arrives now gets no stale sample.
        let (_, sc) = hub.attach(None);
        assert_eq!(kinds(&sc), vec!["welcome"]);
    }
}
