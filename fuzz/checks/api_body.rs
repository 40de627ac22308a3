//! The check behind the `api_body` fuzz target, shared with `tests/fuzz_api_corpus.rs`, which
//! replays the committed corpus on the stable toolchain against `scheimd serve`'s router on the
//! built-in rig, over a real loopback socket.
//!
//! An input is a route selector (its first byte, modulo [`ROUTES`]) and a request body (the
//! rest). What every answer must be (SYSTEM.md "HTTP API conventions"):
//! - never a 5xx: a body is input we can validate;
//! - a 4xx is `application/problem+json` whose `status` is the HTTP status, with a title; an
//!   `invalid-field` problem names its `field`, and a named field is never empty;
//! - a 2xx is JSON (or empty, for 204).
//!
//! The caller checks, besides, that no motor has left its soft limits (from the simulator's
//! truth, not from the daemon's answer).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// Every route that takes a JSON body, with a method and a path a client would use.
pub const ROUTES: [(&str, &str); 10] = [
    ("POST", "/v1/stage/move"),
    ("POST", "/v1/stage/home"),
    ("POST", "/v1/optics/focus"),
    ("POST", "/v1/optics/volume"),
    ("POST", "/v1/optics/project"),
    ("POST", "/v1/lease"),
    ("PUT", "/v1/lease/1"),
    ("PUT", "/v1/camera/settings"),
    ("POST", "/v1/sweeps"),
    ("POST", "/v1/sweeps/1/cancel"),
];

/// The route and the body an input stands for; `None` for an empty input.
pub fn split(data: &[u8]) -> Option<((&'static str, &'static str), &[u8])> {
    let (&first, body) = data.split_first()?;
    Some((ROUTES[first as usize % ROUTES.len()], body))
}

/// An answer: status, Content-Type, body.
pub struct Reply {
    pub status: u16,
    pub content_type: String,
    pub body: Vec<u8>,
}

/// One request over a fresh connection (`Connection: close`), the body sent as JSON; `None`
/// when the server closed without an answer (itself a failure for the caller to report).
pub fn send(addr: SocketAddr, method: &str, path: &str, body: &[u8]) -> Option<Reply> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(60))).ok()?;
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).ok()?;
    s.write_all(body).ok()?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).ok()?;
    let end = raw.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&raw[..end]).to_string();
    let status = head.split_whitespace().nth(1)?.parse().ok()?;
    let mut content_type = String::new();
    let mut chunked = false;
    for line in head.lines().skip(1) {
        let (k, v) = line.split_once(':')?;
        if k.eq_ignore_ascii_case("content-type") {
            content_type = v.trim().to_string();
        }
        if k.eq_ignore_ascii_case("transfer-encoding") && v.to_ascii_lowercase().contains("chunked")
        {
            chunked = true;
        }
    }
    let mut body = raw[end + 4..].to_vec();
    if chunked {
        body = dechunk(&body);
    }
    Some(Reply {
        status,
        content_type,
        body,
    })
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = b.windows(2).position(|w| w == b"\r\n") {
        let size = std::str::from_utf8(&b[..eol])
            .ok()
            .and_then(|s| usize::from_str_radix(s.trim(), 16).ok())
            .unwrap_or(0);
        if size == 0 || b.len() < eol + 2 + size {
            break;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + size]);
        b = &b[(eol + 4 + size).min(b.len())..];
    }
    out
}

/// Panics, naming the request, when `reply` breaks a rule of the module doc.
pub fn check_reply(route: (&str, &str), body: &[u8], reply: &Reply) {
    let what = || {
        format!(
            "{} {} with {:?} -> {} {} {}",
            route.0,
            route.1,
            String::from_utf8_lossy(&body[..body.len().min(200)]),
            reply.status,
            reply.content_type,
            String::from_utf8_lossy(&reply.body[..reply.body.len().min(300)])
        )
    };
    assert!(reply.status < 500, "a server error: {}", what());
    if reply.status >= 400 {
        assert!(
            reply.content_type.starts_with("application/problem+json"),
            "not a problem document: {}",
            what()
        );
        let doc: serde_json::Value = serde_json::from_slice(&reply.body)
            .unwrap_or_else(|e| panic!("problem document not JSON ({e}): {}", what()));
        assert_eq!(
            doc["status"].as_u64(),
            Some(reply.status as u64),
            "{}",
            what()
        );
        assert!(doc["title"].is_string(), "no title: {}", what());
        // A field, when named, is a real path; a value refused as invalid names one.
        if let Some(field) = doc.get("field") {
            assert!(
                field.as_str().is_some_and(|f| !f.is_empty()),
                "an empty or non-string field: {}",
                what()
            );
        }
        if doc["type"]
            .as_str()
            .is_some_and(|t| t.ends_with("/invalid-field"))
        {
            assert!(
                doc.get("field").is_some(),
                "an invalid field not named: {}",
                what()
            );
        }
    } else if reply.status != 204 {
        assert!(
            reply.content_type.starts_with("application/json"),
            "a success that is not JSON: {}",
            what()
        );
        serde_json::from_slice::<serde_json::Value>(&reply.body)
            .unwrap_or_else(|e| panic!("success body not JSON ({e}): {}", what()));
    }
}
