//! Connections: the accept loop, the bounds on connections per server and per client address, hyper's header
//! timeout, and the bounded drain on shutdown (issue 18).
//!
//! `axum::serve` sets no hyper timer (so headers trickled a byte at a time were never timed out), bounds no
//! connection count, and drains without a deadline (a client stalled mid-body kept the process alive after
//! SIGTERM). This loop is axum's, with those three added: every connection is served by hyper's HTTP/1.1
//! connection (as `axum::serve` with axum's default features) with a header-read timeout that also covers the
//! wait for the next request on a kept-alive connection, and shutdown stops accepting, lets requests in flight
//! finish for `drain_timeout`, then returns, closing what is left.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::extract::ConnectInfo;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use tower::Service;

use crate::config::TransportLimits;

/// Counts of something (connections, requests) per client IP address, with a bound.
#[derive(Debug, Clone, Default)]
pub(crate) struct PerClient {
    counts: Arc<Mutex<HashMap<IpAddr, usize>>>,
}

/// One counted unit; dropping it gives the place back.
#[derive(Debug)]
pub(crate) struct PerClientGuard {
    counts: Arc<Mutex<HashMap<IpAddr, usize>>>,
    address: IpAddr,
}

impl PerClient {
    /// Takes a place for `address`, or `None` when it already holds `bound` (no bound: always a place).
    pub(crate) fn try_take(&self, address: IpAddr, bound: Option<usize>) -> Option<PerClientGuard> {
        let mut counts = self.counts.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let count = counts.entry(address).or_insert(0);
        if bound.is_some_and(|bound| *count >= bound) {
            return None;
        }
        *count += 1;
        Some(PerClientGuard { counts: self.counts.clone(), address })
    }
}

impl Drop for PerClientGuard {
    fn drop(&mut self) {
        let mut counts = self.counts.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(count) = counts.get_mut(&self.address) {
            *count -= 1;
            if *count == 0 {
                counts.remove(&self.address);
            }
        }
    }
}

/// Serves `router` on `listener` until `shutdown` resolves, then drains for at most `limits.drain_timeout`.
/// `on_shutdown` runs once when shutdown begins (readiness turns 503). Returns how many connections were
/// still open when the drain ended (closed by the return).
pub(crate) async fn serve_connections(
    listener: tokio::net::TcpListener,
    router: Router,
    limits: &TransportLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_shutdown: impl FnOnce(),
) -> usize {
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder.timer(TokioTimer::new()).header_read_timeout(limits.header_timeout);
    let per_client = PerClient::default();
    let graceful = GracefulShutdown::new();
    // The connection tasks: their number (finished ones reaped) is the open connections, and those still open
    // when the drain ends are aborted (closing their sockets) rather than left running on the runtime.
    let mut tasks = tokio::task::JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let (socket, remote) = tokio::select! {
            () = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(error) => {
                    // Out of file descriptors and the like: back off instead of spinning (axum does the same).
                    tracing::warn!(%error, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        // Over a bound, the connection is closed at once: cheaper for the server than an answer, and a client
        // that opens that many connections is not waiting for one.
        while tasks.try_join_next().is_some() {}
        if tasks.len() >= limits.max_connections {
            tracing::debug!(%remote, "connection refused: max_connections reached");
            continue;
        }
        let Some(client_place) = per_client.try_take(remote.ip(), limits.max_connections_per_client) else {
            tracing::debug!(%remote, "connection refused: max_connections_per_client reached");
            continue;
        };
        let _ = socket.set_nodelay(true);
        let router = router.clone();
        let service = hyper::service::service_fn(move |mut request: hyper::Request<Incoming>| {
            request.extensions_mut().insert(ConnectInfo(remote));
            router.clone().call(request)
        });
        let connection = graceful.watch(builder.serve_connection(TokioIo::new(socket), service));
        tasks.spawn(async move {
            let _place = client_place;
            if let Err(error) = connection.await {
                tracing::debug!(%remote, %error, "connection ended with an error");
            }
        });
    }
    on_shutdown();
    drop(listener);
    if tokio::time::timeout(limits.drain_timeout, graceful.shutdown()).await.is_ok() {
        return 0;
    }
    while tasks.try_join_next().is_some() {}
    let open = tasks.len();
    tracing::warn!(
        open,
        timeout_ms = limits.drain_timeout.as_millis() as u64,
        "drain timed out; closing connections"
    );
    tasks.abort_all();
    open
}

/// The client address of a request served by [`serve_connections`] (absent when a test serves the router
/// another way).
pub(crate) fn client_address<B>(request: &axum::http::Request<B>) -> Option<SocketAddr> {
    request.extensions().get::<ConnectInfo<SocketAddr>>().map(|ConnectInfo(address)| *address)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_client_bound_counts_and_releases() {
        let table = PerClient::default();
        let a: IpAddr = [127, 0, 0, 1].into();
        let b: IpAddr = [127, 0, 0, 2].into();
        let first = table.try_take(a, Some(2)).expect("first");
        let _second = table.try_take(a, Some(2)).expect("second");
        assert!(table.try_take(a, Some(2)).is_none(), "third over the bound");
        assert!(table.try_take(b, Some(2)).is_some(), "another address has its own count");
        drop(first);
        assert!(table.try_take(a, Some(2)).is_some(), "a released place is free again");
        let unbounded: Vec<_> = (0..100).map_while(|_| table.try_take(a, None)).collect();
        assert_eq!(unbounded.len(), 100, "no bound");
    }
}
