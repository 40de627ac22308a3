//! What the daemon's own loopback tools (`bench-daemon`, `soak`) share: a minimal HTTP/1.1
//! client (keep-alive requests with a Content-Length body), and the process's resident memory.
//! They serve the API with [`crate::serve::serve_on_loopback`].

use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// One keep-alive HTTP/1.1 connection.
pub struct Conn {
    reader: BufReader<TcpStream>,
    addr: SocketAddr,
    /// When the last answer was read: the daemon closes a keep-alive connection idle for its
    /// header timeout (10 s by default), so one idle for half that is opened afresh first.
    last_used: std::time::Instant,
    idle_reopen: Duration,
}

/// How long a kept connection may sit idle before [`Conn::call`] opens a new one: half the
/// daemon's keep-alive timeout, so a starved client never writes into a closed socket (a
/// request must not be resent: it may not be idempotent).
const IDLE_REOPEN: Duration = Duration::from_secs(5);

impl Conn {
    pub fn open(addr: SocketAddr) -> std::io::Result<Conn> {
        let s = TcpStream::connect(addr)?;
        s.set_nodelay(true)?;
        s.set_read_timeout(Some(Duration::from_secs(60)))?;
        Ok(Conn {
            reader: BufReader::new(s),
            addr,
            last_used: std::time::Instant::now(),
            idle_reopen: IDLE_REOPEN,
        })
    }

    /// The same connection, opened afresh before a request once idle for `idle` (against a
    /// daemon whose keep-alive timeout is not the default).
    pub fn reopening_after(mut self, idle: Duration) -> Conn {
        self.idle_reopen = idle;
        self
    }

    /// Sends a request and reads the whole response; returns status and body.
    pub fn call(
        &mut self,
        method: &str,
        path: &str,
        body: &str,
    ) -> std::io::Result<(u16, Vec<u8>)> {
        let addr = self.addr;
        if self.last_used.elapsed() >= self.idle_reopen {
            let idle = self.idle_reopen;
            *self = Conn::open(addr)?.reopening_after(idle);
        }
        write!(
            self.reader.get_mut(),
            "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        )?;
        let mut line = String::new();
        if self.reader.read_line(&mut line)? == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "the daemon closed the connection before answering",
            ));
        }
        let status = line
            .split_whitespace()
            .nth(1)
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        let mut length = 0usize;
        loop {
            line.clear();
            self.reader.read_line(&mut line)?;
            if line == "\r\n" || line.is_empty() {
                break;
            }
            if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                length = v.trim().parse().unwrap_or(0);
            }
        }
        let mut body = vec![0; length];
        self.reader.read_exact(&mut body)?;
        self.last_used = std::time::Instant::now();
        Ok((status, body))
    }

    pub fn json(&mut self, method: &str, path: &str, body: &str) -> std::io::Result<Value> {
        let (_, b) = self.call(method, path, body)?;
        Ok(serde_json::from_slice(&b).unwrap_or(Value::Null))
    }
}

pub fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

/// CPU time (user + system, in clock ticks) of this process's thread with this name, from
/// /proc/self/task/*/stat; `None` if there is no such thread.
pub fn thread_cpu_ticks(name: &str) -> Option<u64> {
    for task in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.trim() != name {
            continue;
        }
        let stat = std::fs::read_to_string(task.path().join("stat")).ok()?;
        // Fields after the parenthesised name: utime and stime are the 12th and 13th.
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        let utime: u64 = fields.get(11)?.parse().ok()?;
        let stime: u64 = fields.get(12)?.parse().ok()?;
        return Some(utime + stime);
    }
    None
}

/// Clock ticks per second of the `/proc` CPU times.
pub fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}
