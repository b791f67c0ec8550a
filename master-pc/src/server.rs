//! The NDJSON listener: accepts clients, one task each, at most a fixed number at once.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::{mpsc, Semaphore};
use tokio_util::sync::CancellationToken;

use crate::session::{serve_connection, Shared};

/// Clients served at once; more wait in the listen backlog.
pub const MAX_CLIENTS: usize = 64;

/// Accepts clients until `shutdown`; each connection task holds a clone of
/// `done`, so the caller knows every handler finished when it closes.
pub async fn accept_loop(
    listener: TcpListener,
    shared: Arc<Shared>,
    shutdown: CancellationToken,
    done: mpsc::Sender<()>,
) {
    let limit = Arc::new(Semaphore::new(MAX_CLIENTS));
    loop {
        let permit = tokio::select! {
            _ = shutdown.cancelled() => break,
            p = limit.clone().acquire_owned() => p.expect("the semaphore is never closed"),
        };
        let accepted = tokio::select! {
            _ = shutdown.cancelled() => break,
            a = listener.accept() => a,
        };
        let stream = match accepted {
            Ok((s, _)) => s,
            Err(e) => {
                // Out of file descriptors and the like: wait, the condition may pass.
                tracing::warn!("accepting a client failed: {e}; retrying");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        shared.metrics.connections.fetch_add(1, Relaxed);
        shared.metrics.clients.fetch_add(1, Relaxed);
        let shared = shared.clone();
        let shutdown = shutdown.clone();
        let done = done.clone();
        tokio::spawn(async move {
            serve_connection(stream, shared.clone(), shutdown).await;
            shared.metrics.clients.fetch_sub(1, Relaxed);
            drop(permit);
            drop(done);
        });
    }
}
