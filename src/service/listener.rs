//! The HTTP listener: hyper's connections with a header-read timer and a bound on how many
//! are open (the idlest closed to admit a new one), and a graceful drain on shutdown.

use super::Error;
use super::metrics::Metrics;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What bounds the connections: slow or idle clients and their number.
pub(super) struct ConnLimits {
    /// A connection must deliver a request's whole header within this, from its start and from
    /// the end of each response (keep-alive): slow and idle clients are closed.
    pub(super) header_timeout: Duration,
    /// Connections served at once. A new one beyond it closes the connection idle the longest
    /// (no request in flight), so probes and real clients get in while idle keep-alive sockets
    /// hold every slot; when none is idle, it is closed at accept, and counted.
    pub(super) max_connections: usize,
    /// After the shutdown signal, how long connections still in flight may take.
    pub(super) drain_timeout: Duration,
}

/// One open connection as the accept loop sees it: requests in flight, idle since when, and
/// how to close it.
struct Conn {
    activity: Arc<Activity>,
    abort: tokio::task::AbortHandle,
}

struct Activity {
    busy: std::sync::atomic::AtomicUsize,
    /// Milliseconds since the server started, when the connection last became idle.
    idle_since_ms: AtomicU64,
}

/// The open connections, by id.
#[derive(Default)]
struct Conns {
    open: Mutex<std::collections::HashMap<u64, Conn>>,
}

/// Closes the connection idle the longest; `false` when every one has a request in flight.
fn evict_idlest(open: &mut std::collections::HashMap<u64, Conn>) -> bool {
    let idlest = open
        .iter()
        .filter(|(_, c)| c.activity.busy.load(Ordering::SeqCst) == 0)
        .min_by_key(|(id, c)| (c.activity.idle_since_ms.load(Ordering::SeqCst), **id))
        .map(|(id, _)| *id);
    match idlest.and_then(|id| open.remove(&id)) {
        Some(c) => {
            c.abort.abort();
            true
        }
        None => false,
    }
}

/// Leaves the registry and the gauge when its connection's task ends or is aborted.
struct ConnGuard {
    id: u64,
    conns: Arc<Conns>,
    gauge: prometheus::IntGauge,
}

impl Drop for ConnGuard {
    fn drop(&mut self) {
        self.gauge.dec();
        let mut open = self.conns.open.lock().unwrap_or_else(|p| p.into_inner());
        open.remove(&self.id);
    }
}

/// Marks its connection idle again when its request's response is ready.
struct Busy {
    activity: Arc<Activity>,
    epoch: std::time::Instant,
}

impl Drop for Busy {
    fn drop(&mut self) {
        let now = self.epoch.elapsed().as_millis() as u64;
        self.activity.idle_since_ms.store(now, Ordering::SeqCst);
        self.activity.busy.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Serves `router` on `listener` until `shutdown` completes, with hyper's header-read timer
/// (axum's own `serve` sets no timer, so a client that never finishes its headers would hold
/// its connection forever) and a connection limit that closes the idlest connection to admit a
/// new one; then closes the listener, lets the connections in flight finish (up to
/// `drain_timeout`) and returns.
pub(super) async fn serve(
    listener: tokio::net::TcpListener,
    router: axum::Router,
    limits: ConnLimits,
    metrics: &Metrics,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), Error> {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    use hyper_util::server::conn::auto::Builder;
    use hyper_util::server::graceful::GracefulShutdown;
    use hyper_util::service::TowerToHyperService;
    use tower::ServiceExt;
    let graceful = GracefulShutdown::new();
    let conns = Arc::new(Conns::default());
    let epoch = std::time::Instant::now();
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout);
    builder.http2().timer(TokioTimer::new());
    tokio::pin!(shutdown);
    for id in 0u64.. {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of file descriptors and the like: back off instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        // The slot is taken under the registry's lock: an evicted connection leaves the
        // registry at once (its socket closes as its task is aborted).
        let mut open = conns.open.lock().unwrap_or_else(|p| p.into_inner());
        if open.len() >= limits.max_connections {
            if evict_idlest(&mut open) {
                metrics.connections_evicted.inc();
            } else {
                drop(open);
                metrics.connections_refused.inc();
                drop(stream);
                continue;
            }
        }
        let activity = Arc::new(Activity {
            busy: std::sync::atomic::AtomicUsize::new(0),
            idle_since_ms: AtomicU64::new(epoch.elapsed().as_millis() as u64),
        });
        let tracked = {
            let activity = Arc::clone(&activity);
            let router = router.clone();
            tower::service_fn(move |req: axum::http::Request<hyper::body::Incoming>| {
                activity.busy.fetch_add(1, Ordering::SeqCst);
                let busy = Busy {
                    activity: Arc::clone(&activity),
                    epoch,
                };
                let router = router.clone();
                async move {
                    let resp = router.oneshot(req).await;
                    drop(busy);
                    resp
                }
            })
        };
        let conn = builder
            .serve_connection_with_upgrades(TokioIo::new(stream), TowerToHyperService::new(tracked))
            .into_owned();
        let conn = graceful.watch(conn);
        let guard = ConnGuard {
            id,
            conns: Arc::clone(&conns),
            gauge: metrics.connections.clone(),
        };
        metrics.connections.inc();
        let task = tokio::spawn(async move {
            let _guard = guard;
            let _ = conn.await;
        });
        open.insert(
            id,
            Conn {
                activity,
                abort: task.abort_handle(),
            },
        );
    }
    drop(listener);
    tokio::select! {
        () = graceful.shutdown() => {}
        () = tokio::time::sleep(limits.drain_timeout) => {
            tracing::warn!("connections still open after the drain timeout; closing them");
        }
    }
    Ok(())
}
