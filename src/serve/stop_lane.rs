//! The stop lane: where a connection goes when the connection table is full, so that a person
//! at the rig can always stop it over the API.
//!
//! A connection over the table's limit gets at most [`LANE_CONNECTIONS`] places of its own.
//! Its request head is read here (at most [`MAX_HEAD`] bytes, within [`LANE_HEAD_TIMEOUT`]);
//! if it is `POST /v1/stage/stop` or `POST /v1/stage/emergency-stop`, that one request is
//! served by the same router as any other (Host, Origin and token checks included), and the
//! connection closed; anything else is answered 503 `too-many-connections`, as before.
//!
//! A stop's client sends its head as soon as it connects; a client that takes a place and
//! sends nothing is the one to lose it: when the lane is full, a new connection closes the
//! oldest one still reading its head. So a client that reconnects whenever it is closed, or
//! holds the lane full of half-sent heads, only ever holds places that the next stop takes.
//! Whatever the lane does not serve (closed for room, a head too slow or too long) is answered
//! 503 before it is closed.

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{Notify, Semaphore};

/// Connections the lane holds at once, beyond the table.
pub const LANE_CONNECTIONS: usize = 16;

/// How long a lane connection may take to send its whole head: a stop's client sends it as
/// it connects.
pub const LANE_HEAD_TIMEOUT: Duration = Duration::from_secs(1);

/// The largest head the lane reads: a stop's is a few hundred bytes.
pub const MAX_HEAD: usize = 8 * 1024;

/// The routes the lane serves.
const STOP_ROUTES: [&str; 2] = ["/v1/stage/stop", "/v1/stage/emergency-stop"];

#[derive(Clone)]
pub(super) struct StopLane(Arc<Lane>);

struct Lane {
    app: Router,
    places: Arc<Semaphore>,
    /// Lane connections still reading their heads, oldest first: the ones to close for room.
    reading: Mutex<VecDeque<(u64, Arc<Notify>)>>,
    next: AtomicU64,
}

/// The time a stop, once read, has to be answered (it waits at most 2 s for the device).
const LANE_REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

impl StopLane {
    pub(super) fn new(app: Router) -> StopLane {
        StopLane(Arc::new(Lane {
            app,
            places: Arc::new(Semaphore::new(LANE_CONNECTIONS)),
            reading: Mutex::new(VecDeque::new()),
            next: AtomicU64::new(0),
        }))
    }

    /// Takes a connection the table had no room for (see the module doc).
    pub(super) fn admit(&self, stream: TcpStream) {
        let lane = self.0.clone();
        tokio::spawn(async move {
            let place = match lane.places.clone().try_acquire_owned() {
                Ok(place) => Some(place),
                Err(_) => {
                    // Room from the oldest that has sent no head yet; its task lets go of
                    // its place as it ends.
                    lane.close_oldest_reader();
                    tokio::time::timeout(
                        Duration::from_millis(200),
                        lane.places.clone().acquire_owned(),
                    )
                    .await
                    .ok()
                    .and_then(|p| p.ok())
                }
            };
            let Some(_place) = place else {
                refuse(stream).await;
                return;
            };
            lane.serve(stream).await;
        });
    }
}

impl Lane {
    fn readers(&self) -> std::sync::MutexGuard<'_, VecDeque<(u64, Arc<Notify>)>> {
        self.reading.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn close_oldest_reader(&self) {
        if let Some((_, closed)) = self.readers().pop_front() {
            closed.notify_one();
        }
    }

    async fn serve(&self, mut stream: TcpStream) {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        let closed = Arc::new(Notify::new());
        self.readers().push_back((id, closed.clone()));
        let head = tokio::select! {
            head = tokio::time::timeout(LANE_HEAD_TIMEOUT, read_head(&mut stream)) => head.ok().flatten(),
            _ = closed.notified() => None,
        };
        self.readers().retain(|(i, _)| *i != id);
        let Some(head) = head else {
            // Closed for room, too slow, or too long: told why, as any other over the limit.
            refuse(stream).await;
            return;
        };
        if !is_stop(&head) {
            refuse(stream).await;
            return;
        }
        let _ = stream.set_nodelay(true);
        let mut http = hyper::server::conn::http1::Builder::new();
        http.timer(TokioTimer::new())
            .header_read_timeout(LANE_HEAD_TIMEOUT)
            .keep_alive(false);
        let conn = http.serve_connection(
            TokioIo::new(Replayed {
                head,
                at: 0,
                stream,
            }),
            TowerToHyperService::new(self.app.clone()),
        );
        let _ = tokio::time::timeout(LANE_REQUEST_TIMEOUT, conn).await;
    }
}

/// Answers 503 `too-many-connections` and closes, within a second.
async fn refuse(mut stream: TcpStream) {
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        let _ = stream.write_all(&super::refusal()).await;
        let _ = stream.shutdown().await;
    })
    .await;
}

/// The bytes up to and including the blank line that ends a request head, or `None` if the
/// client closes first or sends more than [`MAX_HEAD`] without one. Bytes past the head (a
/// body) are kept: they are replayed with it.
async fn read_head(stream: &mut TcpStream) -> Option<Vec<u8>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk).await.ok()?;
        if n == 0 {
            return None;
        }
        let searched_from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if buf[searched_from..].windows(4).any(|w| w == b"\r\n\r\n") {
            return Some(buf);
        }
        if buf.len() > MAX_HEAD {
            return None;
        }
    }
}

/// A head whose request line is a POST to one of the stop routes (a query string allowed).
fn is_stop(head: &[u8]) -> bool {
    let Some(line) = head.split(|&b| b == b'\r').next() else {
        return false;
    };
    let Ok(line) = std::str::from_utf8(line) else {
        return false;
    };
    let mut words = line.split(' ');
    let (Some("POST"), Some(target), Some(version)) = (words.next(), words.next(), words.next())
    else {
        return false;
    };
    let path = target.split('?').next().unwrap_or(target);
    version.starts_with("HTTP/1.") && STOP_ROUTES.contains(&path)
}

/// A connection whose first bytes were already read: they are read again, then the rest.
struct Replayed {
    head: Vec<u8>,
    at: usize,
    stream: TcpStream,
}

impl AsyncRead for Replayed {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        if this.at < this.head.len() {
            let n = (this.head.len() - this.at).min(buf.remaining());
            buf.put_slice(&this.head[this.at..this.at + n]);
            this.at += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut this.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Replayed {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::is_stop;

    #[test]
    fn only_a_post_to_a_stop_route_is_a_stop() {
        assert!(is_stop(b"POST /v1/stage/stop HTTP/1.1\r\nHost: x\r\n\r\n"));
        assert!(is_stop(
            b"POST /v1/stage/emergency-stop?x=1 HTTP/1.1\r\n\r\n"
        ));
        assert!(!is_stop(b"GET /v1/stage/stop HTTP/1.1\r\n\r\n"));
        assert!(!is_stop(b"POST /v1/stage/move HTTP/1.1\r\n\r\n"));
        assert!(!is_stop(b"POST /v1/stage/stopx HTTP/1.1\r\n\r\n"));
        assert!(!is_stop(b"POST /v1/stage/stop\r\n\r\n"));
        assert!(!is_stop(b"\xff\xfe\r\n\r\n"));
    }
}
