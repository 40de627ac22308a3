//! The serve loop: the listener, the connections (bounded, with a header-read timeout that also
//! closes idle keep-alive connections), sd_notify, and a shutdown that ends whatever the
//! hardware does.
//!
//! axum's own `serve` sets neither a connection limit nor a header timeout (hyper's needs a
//! timer, which it does not give), so an idle or half-sent connection was held for ever and a
//! few hundred of them starved the daemon of file descriptors, a running sweep included. Here
//! hyper's HTTP/1 connection is driven directly: at most [`ServeLimits::max_connections`] at
//! once (one more is answered 503 and closed, at once), and a client that has not sent a whole
//! request head within [`ServeLimits::header_read_timeout`] (hyper starts that clock whenever it
//! waits for a head, so it also ends idle keep-alive connections) is dropped. A request's body
//! and handler are bounded by the request timeout layer ([`crate::api::guard::timeout`]).
//!
//! The stops always get through ([`stop_lane`]): a connection over the limit is not refused
//! before its head is read, but goes to a small lane of its own that serves the two stop
//! routes and refuses everything else, and a client that holds a lane connection without
//! sending a head loses it to the next one to arrive. A full table (of event streams, or of
//! clients that never finish their heads and reconnect when they are closed) keeps no one from
//! stopping the rig.

mod stop_lane;
mod uri_too_long;

use crate::api::{router, AppState};
use crate::service;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Semaphore;

/// Connections served at once by default: far below the unit's `LimitNOFILE`, so that a full
/// house of clients leaves the sweep its files.
pub const DEFAULT_MAX_CONNECTIONS: usize = 256;

/// Default time a client has to send its request head (and an idle connection stays open).
pub const DEFAULT_HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);

/// How long open streams (events, live view) may hold the exit up after a shutdown signal.
const DRAIN: Duration = Duration::from_secs(2);

/// What a client may hold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServeLimits {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
}

impl Default for ServeLimits {
    fn default() -> Self {
        ServeLimits {
            max_connections: DEFAULT_MAX_CONNECTIONS,
            header_read_timeout: DEFAULT_HEADER_READ_TIMEOUT,
        }
    }
}

/// Resolves on SIGTERM or Ctrl-C.
async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}

/// The answer to a connection over the limit that is not a stop.
pub(crate) fn refusal() -> Vec<u8> {
    let body = r#"{"type":"https://scheimd.dev/problems/too-many-connections","title":"Too many connections","status":503,"detail":"the connection limit is reached"}"#;
    format!(
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/problem+json\r\n\
         Connection: close\r\nRetry-After: 1\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Serves the API of `state` on `bind` until SIGTERM or Ctrl-C, reporting the bound address
/// through `on_bound` and to systemd. On the signal: stop accepting, stop motion, mark the
/// running sweep interrupted (both within [`crate::acquisition::SHUTDOWN_BUDGET`]), let the
/// requests in flight finish (streams get [`DRAIN`]), return `Ok`. A second signal exits at once.
pub async fn serve(
    state: AppState,
    bind: SocketAddr,
    limits: ServeLimits,
    on_bound: impl FnOnce(SocketAddr),
) -> std::io::Result<()> {
    let listener = tokio::net::TcpListener::bind(bind).await?;
    let addr = listener.local_addr()?;
    state.security.hosts.bound(addr);
    on_bound(addr);
    service::notify(&format!("READY=1\nSTATUS=serving on http://{addr}"));
    tracing::info!(%addr, max_connections = limits.max_connections, "serving");
    if let Some(every) = service::watchdog_interval() {
        tokio::spawn(async move {
            loop {
                service::notify("WATCHDOG=1");
                tokio::time::sleep(every).await;
            }
        });
    }
    let acq = state.acq.clone();
    let metrics = acq.metrics().clone();
    let app = router(state);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let lane = stop_lane::StopLane::new(app.clone());
    let graceful = GracefulShutdown::new();
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout)
        .keep_alive(true);
    let signal = shutdown_signal();
    tokio::pin!(signal);
    loop {
        tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _peer)) => {
                    let Ok(slot) = slots.clone().try_acquire_owned() else {
                        crate::acquisition::metrics::Metrics::inc(&metrics.connections_refused);
                        lane.admit(stream);
                        continue;
                    };
                    let _ = stream.set_nodelay(true);
                    let conn = http.serve_connection(
                        TokioIo::new(uri_too_long::ProblemOn414::new(stream)),
                        TowerToHyperService::new(app.clone()),
                    );
                    let conn = graceful.watch(conn);
                    let open = metrics.clone();
                    crate::acquisition::metrics::Metrics::inc(&open.connections_open);
                    tokio::spawn(async move {
                        let _ = conn.await;
                        crate::acquisition::metrics::Metrics::dec(&open.connections_open);
                        drop(slot);
                    });
                }
                // Out of file descriptors, say: wait a little rather than spin or give up.
                Err(e) => {
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
            _ = &mut signal => break,
        }
    }
    drop(listener);
    tokio::spawn(async {
        shutdown_signal().await;
        tracing::warn!("second signal: exiting now");
        std::process::exit(130);
    });
    tracing::info!("stopping: motion stops, a running sweep is marked interrupted");
    service::notify("STOPPING=1");
    acq.shutdown().await;
    if tokio::time::timeout(DRAIN, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::info!("streams still open after {} s: closed", DRAIN.as_secs());
    }
    Ok(())
}

/// Serves `state` on 127.0.0.1 at a port the system picks, on `rt`; returns the address once
/// the listener is bound. (The soak, bench-daemon, the tests and the fuzz target serve the
/// built-in rig this way.)
pub fn serve_on_loopback(
    rt: &tokio::runtime::Runtime,
    state: AppState,
    limits: ServeLimits,
) -> Result<std::net::SocketAddr, String> {
    let (tx, rx) = std::sync::mpsc::channel();
    rt.spawn(async move {
        let addr = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
        let _ = serve(state, addr, limits, |a| {
            let _ = tx.send(a);
        })
        .await;
    });
    rx.recv_timeout(std::time::Duration::from_secs(5))
        .map_err(|e| format!("the API did not bind: {e}"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_refusal_is_a_whole_http_answer() {
        let bytes = super::refusal();
        let text = std::str::from_utf8(&bytes).unwrap();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        let len: usize = head
            .lines()
            .find_map(|l| l.strip_prefix("Content-Length: "))
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(body.len(), len);
        let v: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(v["status"], 503);
    }
}
