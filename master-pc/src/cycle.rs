//! The master cycle task: one Modbus FC23 transaction per period on absolute deadlines, with reconnection.
//!
//! Thin async wrapper around [`Controller`]: wait for the deadline (woken by
//! [`Ticker`]'s thread), apply the operator's commands, plan the setpoints,
//! write them and read the feedback in one transaction, take the feedback
//! in, publish the snapshot and the state changes.

use std::sync::atomic::Ordering::{Acquire, Relaxed, Release};
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use proto::hmi::{ErrorBody, Event, OperatorState};
use proto::modbus::{feedback, CommandWord, Feedback, UNIT_ID};
use tokio::sync::{broadcast, mpsc, oneshot, watch, Notify};
use tokio::task::JoinHandle;
use tokio::time::{sleep_until, timeout, Instant};
use tokio_modbus::client::{Client, Context, Reader};
use tokio_modbus::Slave;
use tokio_util::sync::CancellationToken;

use crate::controller::{ControlOp, Controller, LinkInput, Reply, Snapshot};
use crate::metrics::Metrics;
use crate::supervisor::{state_name, Transition};

/// First wait before reconnecting to motion-ctrl; it doubles up to [`MAX_BACKOFF`].
pub const INITIAL_BACKOFF: Duration = Duration::from_millis(50);
/// Longest wait between connection attempts.
pub const MAX_BACKOFF: Duration = Duration::from_secs(1);
/// Longest a connection attempt may take.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(1);
/// A cycle further behind than this many periods gives up catching up.
const MAX_BURST: u32 = 10;

/// Wakes the cycle at its deadlines through the operating system's precise
/// sleep on a thread of its own. tokio's timer has a millisecond grain: with
/// it, the master's cycles started up to a millisecond after their deadlines
/// (period jitter p99 908 µs, 42 % of the cycles over half a period late, in
/// a quick bench run).
struct Ticker {
    /// The deadline to wake at, ns after `origin`; `u64::MAX` for none.
    deadline_ns: Arc<AtomicU64>,
    /// Woken at each deadline.
    notify: Arc<Notify>,
    /// Ends the thread.
    stop: Arc<AtomicBool>,
    /// The clock's origin.
    origin: std::time::Instant,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Ticker {
    fn start(origin: std::time::Instant) -> Ticker {
        let deadline_ns = Arc::new(AtomicU64::new(u64::MAX));
        let notify = Arc::new(Notify::new());
        let stop = Arc::new(AtomicBool::new(false));
        let (d, n, halt) = (deadline_ns.clone(), notify.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("master-ticker".into())
            .spawn(move || {
                let mut woken_for = u64::MAX;
                while !halt.load(Acquire) {
                    let deadline = d.load(Acquire);
                    if deadline == u64::MAX || deadline == woken_for {
                        // Until the cycle sets its next deadline (it unparks).
                        std::thread::park_timeout(Duration::from_millis(10));
                        continue;
                    }
                    let now = origin.elapsed().as_nanos().min(u128::from(u64::MAX - 1)) as u64;
                    if now < deadline {
                        // Deadlines only move on: one set meanwhile is seen after this.
                        std::thread::sleep(Duration::from_nanos(deadline - now));
                        continue;
                    }
                    n.notify_one();
                    woken_for = deadline;
                }
            })
            .ok();
        if thread.is_none() {
            tracing::warn!("could not start the master cycle's ticker thread; the cycle wakes on tokio's millisecond timer");
        }
        Ticker {
            deadline_ns,
            notify,
            stop,
            origin,
            thread,
        }
    }

    /// Sets the next deadline.
    fn set(&self, deadline: std::time::Instant) {
        let ns = deadline
            .saturating_duration_since(self.origin)
            .as_nanos()
            .min(u128::from(u64::MAX - 1)) as u64;
        self.deadline_ns.store(ns, Release);
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }

    /// Returns at `deadline`: woken by the thread, with tokio's timer a
    /// millisecond later as the fallback should it fail.
    async fn until(&self, deadline: Instant) {
        while Instant::now() < deadline {
            tokio::select! {
                _ = self.notify.notified() => {}
                _ = sleep_until(deadline + Duration::from_millis(1)) => return,
            }
        }
    }
}

impl Drop for Ticker {
    fn drop(&mut self) {
        self.stop.store(true, Release);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// A command for the cycle, with the channel its answer goes back on.
#[derive(Debug)]
pub struct ControlRequest {
    /// The command.
    pub op: ControlOp,
    /// Where the controller's answer goes.
    pub reply: oneshot::Sender<Result<Reply, ErrorBody>>,
}

/// What one transaction brought back.
enum Outcome {
    Feedback(Feedback),
    Exception(u8),
    Lost(String),
}

/// How long master-pc waits for motion-ctrl's answer: twice motion-ctrl's
/// watchdog window (`watchdog_cycles` periods), at least 10 periods and 20 ms.
pub fn reply_timeout(period: Duration, watchdog_cycles: u32) -> Duration {
    (period * watchdog_cycles.max(1) * 2)
        .max(period * 10)
        .max(Duration::from_millis(20))
}

/// The cycle task and everything it owns.
pub struct CycleTask {
    /// The update step.
    pub controller: Controller,
    /// Cycle period.
    pub period: Duration,
    /// How long a Modbus answer may take before the link counts as lost ([`reply_timeout`]).
    pub reply_timeout: Duration,
    /// motion-ctrl's Modbus address (`host:port`).
    pub modbus: String,
    /// Counters.
    pub metrics: Arc<Metrics>,
    /// Operator commands from the connections.
    pub commands: mpsc::Receiver<ControlRequest>,
    /// The latest snapshot, for telemetry, health and waiting requests.
    pub snapshot: watch::Sender<Snapshot>,
    /// State changes, to every connection.
    pub events: broadcast::Sender<Event>,
}

async fn connect(addr: String) -> Result<Context, String> {
    let sa = tokio::net::lookup_host(addr.as_str())
        .await
        .map_err(|e| format!("cannot resolve {addr}: {e}"))?
        .next()
        .ok_or_else(|| format!("{addr} resolves to no address"))?;
    match timeout(
        CONNECT_TIMEOUT,
        tokio_modbus::client::tcp::connect_slave(sa, Slave(UNIT_ID)),
    )
    .await
    {
        Ok(Ok(ctx)) => Ok(ctx),
        Ok(Err(e)) => Err(format!("cannot connect to motion-ctrl at {sa}: {e}")),
        Err(_) => Err(format!(
            "connecting to motion-ctrl at {sa} took longer than {CONNECT_TIMEOUT:?}"
        )),
    }
}

/// The event for one transition: kind names the stop or fault where it is one.
pub fn event_of(t: &Transition) -> Event {
    let kind = match t.to {
        OperatorState::EmergencyStop => "emergency_stop",
        OperatorState::ProtectiveStop => "protective_stop",
        OperatorState::Fault => "fault",
        _ => "state",
    };
    Event {
        kind: kind.into(),
        message: format!("{} → {}: {}", state_name(t.from), state_name(t.to), t.cause),
        state: Some(t.to),
    }
}

impl CycleTask {
    async fn transact(&self, ctx: &mut Context, tx_timeout: Duration) -> Outcome {
        let regs = self.controller.setpoints().to_registers();
        let t0 = Instant::now();
        let r = timeout(
            tx_timeout,
            ctx.read_write_multiple_registers(feedback::MIRROR_BASE, feedback::LEN, 0, &regs),
        )
        .await;
        self.metrics.modbus_latency.observe(t0.elapsed());
        match r {
            Ok(Ok(Ok(words))) => match Feedback::from_registers(&words) {
                Some(fb) => {
                    self.metrics.modbus_transactions.fetch_add(1, Relaxed);
                    Outcome::Feedback(fb)
                }
                None => {
                    self.metrics.modbus_transport_errors.fetch_add(1, Relaxed);
                    Outcome::Lost(format!(
                        "motion-ctrl answered {} registers instead of {}",
                        words.len(),
                        feedback::LEN
                    ))
                }
            },
            Ok(Ok(Err(code))) => {
                self.metrics.modbus_exceptions.fetch_add(1, Relaxed);
                Outcome::Exception(u8::from(code))
            }
            Ok(Err(e)) => {
                self.metrics.modbus_transport_errors.fetch_add(1, Relaxed);
                Outcome::Lost(format!("the Modbus transaction failed: {e}"))
            }
            Err(_) => {
                self.metrics.modbus_timeouts.fetch_add(1, Relaxed);
                Outcome::Lost(format!("motion-ctrl did not answer within {tx_timeout:?}"))
            }
        }
    }

    /// Runs cycles until `shutdown`; then writes one last disabling setpoint.
    pub async fn run(mut self, shutdown: CancellationToken) {
        let period = self.period;
        let dt = period.as_secs_f64();
        let tx_timeout = self.reply_timeout;
        let mut link: Option<Context> = None;
        let mut connecting: Option<JoinHandle<Result<Context, String>>> = None;
        let mut next_attempt = Instant::now();
        let mut backoff = INITIAL_BACKOFF;
        let mut reported_failure = false;
        let mut next = Instant::now();
        let origin = next;
        let ticker = Ticker::start(origin.into_std());
        tracing::info!(
            period_us = period.as_micros() as u64,
            modbus = %self.modbus,
            "master cycle started"
        );
        loop {
            tokio::select! {
                biased;
                _ = shutdown.cancelled() => break,
                _ = ticker.until(next) => {}
                Some(req) = self.commands.recv() => {
                    // A command between two cycles is taken at once. One that
                    // raises the quick stop (an emergency stop) also goes out
                    // at once, in a transaction of its own, rather than at the
                    // next cycle: the cycle's own transaction then takes the
                    // feedback in as usual.
                    let quick = |c: &Controller| c.setpoints().command.has(CommandWord::QUICK_STOP);
                    let before = quick(&self.controller);
                    let r = self.controller.command(req.op);
                    let _ = req.reply.send(r);
                    self.controller.refresh_command_word();
                    if !before && quick(&self.controller) {
                        if let Some(ctx) = link.as_mut() {
                            self.metrics.urgent_transactions.fetch_add(1, Relaxed);
                            if let Outcome::Lost(why) = self.transact(ctx, tx_timeout).await {
                                tracing::warn!("the emergency stop's own transaction failed ({why}); the next cycle sends it again");
                            }
                        }
                    }
                    continue;
                }
            }
            let start = Instant::now();
            // A cycle over half a period late is a missed deadline, as in
            // motion-ctrl (which skips the periods it lost; this loop runs
            // them back to back, up to MAX_BURST); the jitter is each
            // period's deviation.
            self.metrics
                .timing
                .record_catching_up(next.duration_since(origin), start.duration_since(origin));
            next += period;
            if start > next + period * MAX_BURST {
                tracing::warn!(
                    behind_ms = (start - next).as_millis() as u64,
                    "master cycle fell far behind; skipping ahead"
                );
                next = start + period;
            }
            ticker.set(next.into_std());

            if link.is_none() {
                if connecting.as_ref().is_some_and(|h| h.is_finished()) {
                    let h = connecting.take().expect("checked above");
                    match h.await {
                        Ok(Ok(ctx)) => {
                            tracing::info!(modbus = %self.modbus, "connected to motion-ctrl");
                            self.metrics.modbus_connects.fetch_add(1, Relaxed);
                            link = Some(ctx);
                            reported_failure = false;
                        }
                        Ok(Err(e)) => {
                            if !reported_failure {
                                tracing::warn!(
                                    "{e}; retrying every {MAX_BACKOFF:?} at most until it answers"
                                );
                                reported_failure = true;
                            } else {
                                tracing::debug!("{e}");
                            }
                            next_attempt = Instant::now() + backoff;
                            backoff = (backoff * 2).min(MAX_BACKOFF);
                        }
                        Err(e) => {
                            tracing::error!("the Modbus connect task failed: {e}");
                            next_attempt = Instant::now() + backoff;
                        }
                    }
                } else if connecting.is_none() && Instant::now() >= next_attempt {
                    connecting = Some(tokio::spawn(connect(self.modbus.clone())));
                }
            }

            // Commands before the transaction, so that what they change in
            // the command word (an estop's quick stop) goes out in it.
            while let Ok(req) = self.commands.try_recv() {
                let r = self.controller.command(req.op);
                let _ = req.reply.send(r);
            }
            // The setpoints are computed now, just before they are written,
            // from the feedback the last transaction brought: a command that
            // came since is in this transaction, not the next one, and the
            // feedback's way to a reaction is as short as before (taken in
            // when it comes, acted on in the next transaction).
            self.controller.plan(dt);

            let outcome = match link.as_mut() {
                Some(ctx) => Some(self.transact(ctx, tx_timeout).await),
                None => None,
            };

            match outcome {
                Some(Outcome::Feedback(fb)) => {
                    // Backoff resets only once motion-ctrl really answers, so a
                    // server that accepts but hangs is not hammered every cycle.
                    backoff = INITIAL_BACKOFF;
                    self.controller.take_in(LinkInput::Feedback(&fb), dt);
                }
                Some(Outcome::Exception(code)) => {
                    tracing::warn!(
                        code,
                        "motion-ctrl answered the cycle's FC23 with a Modbus exception"
                    );
                    self.controller.take_in(LinkInput::Exception(code), dt);
                }
                Some(Outcome::Lost(why)) => {
                    tracing::warn!("{why}; reconnecting to motion-ctrl");
                    link = None;
                    next_attempt = Instant::now() + backoff;
                    backoff = (backoff * 2).min(MAX_BACKOFF);
                    self.controller.take_in(LinkInput::Down, dt);
                }
                None => {
                    self.controller.take_in(LinkInput::Down, dt);
                }
            }
            self.publish();
        }

        if let Some(h) = connecting.take() {
            h.abort();
        }
        if let Some(mut ctx) = link.take() {
            let regs = self.controller.shutdown_setpoints().to_registers();
            let r = timeout(
                tx_timeout,
                ctx.read_write_multiple_registers(feedback::MIRROR_BASE, feedback::LEN, 0, &regs),
            )
            .await;
            if !matches!(r, Ok(Ok(Ok(_)))) {
                tracing::warn!("could not write the disabling setpoints at shutdown; motion-ctrl's watchdog stops the drives");
            }
            let _ = ctx.disconnect().await;
        }
        tracing::info!("master cycle stopped");
    }

    fn publish(&mut self) {
        for t in self.controller.drain_transitions() {
            let ev = event_of(&t);
            if matches!(
                t.to,
                OperatorState::Fault | OperatorState::EmergencyStop | OperatorState::ProtectiveStop
            ) {
                tracing::warn!(kind = %ev.kind, "{}", ev.message);
            } else {
                tracing::info!(kind = %ev.kind, "{}", ev.message);
            }
            let _ = self.events.send(ev);
        }
        let mut snap = self.controller.snapshot();
        snap.cycles = self.metrics.timing.cycles.load(Relaxed);
        snap.misses = self.metrics.timing.misses();
        snap.time = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        self.snapshot.send_replace(snap);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reply_timeout_follows_the_watchdog_window_with_a_floor() {
        let ms = Duration::from_millis;
        // The design's 3 cycles of 2 ms: the 20 ms floor.
        assert_eq!(reply_timeout(ms(2), 3), ms(20));
        // A relaxed watchdog of 25 cycles: twice its 50 ms.
        assert_eq!(reply_timeout(ms(2), 25), ms(100));
        // A slow cycle: ten periods.
        assert_eq!(reply_timeout(ms(10), 1), ms(100));
    }
}
