//! A request line too long for hyper to parse (over 64 KiB of target) is answered by hyper
//! itself, before any layer of ours sees a request: `414 URI Too Long` with an empty body. Every
//! other error of the API is a problem document, so the connection's writes are watched for
//! that one answer, which hyper writes whole as the connection's last, and it is replaced by
//! the same status as a problem document. Nothing of ours ever answers 414 (no route, layer or
//! handler makes one), so an answer that starts with hyper's status line is hyper's.

use std::pin::Pin;
use std::task::{Context, Poll};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};

/// The status line hyper writes for a request line it cannot parse for its length.
const HYPERS_414: &[u8] = b"HTTP/1.1 414 URI Too Long\r\n";

/// The problem document sent instead.
fn problem() -> Vec<u8> {
    let body = r#"{"type":"https://scheimd.dev/problems/uri-too-long","title":"The request target is too long","status":414,"detail":"the path and query are over the 64 KiB a request line may have"}"#;
    format!(
        "HTTP/1.1 414 URI Too Long\r\nContent-Type: application/problem+json\r\n\
         Connection: close\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// A connection whose hyper-made 414 is sent as a problem document.
pub(super) struct ProblemOn414<S> {
    inner: S,
    /// The replacement, and how much of it has been written.
    pending: Option<(Vec<u8>, usize)>,
}

impl<S> ProblemOn414<S> {
    pub(super) fn new(inner: S) -> Self {
        ProblemOn414 {
            inner,
            pending: None,
        }
    }
}

impl<S: AsyncWrite + Unpin> ProblemOn414<S> {
    /// Writes what is left of the replacement; ready once it is all written.
    fn poll_pending(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        while let Some((bytes, at)) = &mut self.pending {
            if *at >= bytes.len() {
                self.pending = None;
                break;
            }
            match Pin::new(&mut self.inner).poll_write(cx, &bytes[*at..]) {
                Poll::Ready(Ok(0)) => {
                    return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()))
                }
                Poll::Ready(Ok(n)) => *at += n,
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return Poll::Pending,
            }
        }
        Poll::Ready(Ok(()))
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for ProblemOn414<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for ProblemOn414<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let this = &mut *self;
        if this.pending.is_some() {
            // Hyper writes nothing after its 414 but the rest of it: swallowed.
            return match this.poll_pending(cx) {
                Poll::Ready(Ok(())) => Poll::Ready(Ok(buf.len())),
                Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
                Poll::Pending => Poll::Pending,
            };
        }
        if buf.starts_with(HYPERS_414) {
            this.pending = Some((problem(), 0));
            return match this.poll_pending(cx) {
                Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
                // Taken: what is left goes out with the next write or the flush.
                _ => Poll::Ready(Ok(buf.len())),
            };
        }
        Pin::new(&mut this.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        match this.poll_pending(cx) {
            Poll::Ready(Ok(())) => Pin::new(&mut this.inner).poll_flush(cx),
            other => other,
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        match this.poll_pending(cx) {
            Poll::Ready(Ok(())) => Pin::new(&mut this.inner).poll_shutdown(cx),
            other => other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncWriteExt;

    #[tokio::test]
    async fn hypers_414_becomes_a_problem_and_everything_else_passes() {
        let mut out = ProblemOn414::new(Vec::new());
        out.write_all(b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\nok")
            .await
            .unwrap();
        assert_eq!(out.inner, b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\nok");
        let mut out = ProblemOn414::new(Vec::new());
        out.write_all(b"HTTP/1.1 414 URI Too Long\r\ncontent-length: 0\r\n\r\n")
            .await
            .unwrap();
        out.flush().await.unwrap();
        let text = String::from_utf8(out.inner).unwrap();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        assert!(head.contains("application/problem+json"), "{head}");
        let v: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(v["status"], 414);
    }
}
