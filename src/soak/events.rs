//! Following `/v1/events`: what each event says about the faults injected.

use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What an event from `/v1/events` says, as far as the faults go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Signal {
    DeviceReset,
    LinkDown,
    LinkUp,
    DeviceFault,
    LinkDamaged,
    FrameLost,
    CameraSilent,
    CameraBack,
    /// The stream said events were skipped (a `gap` or `reset` marker).
    Missed,
}

/// Reads an event's meaning; `resets` is the device-reset count seen so far.
pub(super) fn signals(kind: &str, event: &Value, resets: &mut u64, out: &mut Vec<Signal>) {
    let data = &event["data"];
    match kind {
        "stage" | "fault" => {
            if let Some(r) = data["resets"].as_u64() {
                if r > *resets {
                    out.push(Signal::DeviceReset);
                }
                *resets = r;
            }
            match data["link_up"].as_bool() {
                Some(false) => out.push(Signal::LinkDown),
                Some(true) => out.push(Signal::LinkUp),
                None => {}
            }
            if kind == "fault" {
                out.push(Signal::DeviceFault);
            }
        }
        "link" if data["bad_frames"].as_u64().unwrap_or(0) > 0 => out.push(Signal::LinkDamaged),
        "camera" => {
            if data.get("frame_lost").is_some() {
                out.push(Signal::FrameLost);
            }
            match data["delivering"].as_bool() {
                Some(false) => out.push(Signal::CameraSilent),
                Some(true) => out.push(Signal::CameraBack),
                None => {}
            }
        }
        "gap" | "reset" => out.push(Signal::Missed),
        _ => {}
    }
}

/// Follows `/v1/events` (reconnecting with `Last-Event-ID`) and sends what it means.
pub(super) fn follow_events(addr: SocketAddr, tx: mpsc::Sender<Signal>, done: Arc<AtomicBool>) {
    let mut last_id: Option<u64> = None;
    let mut resets = 0u64;
    while !done.load(Ordering::SeqCst) {
        let Ok(mut s) = TcpStream::connect(addr) else {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        };
        let _ = s.set_read_timeout(Some(Duration::from_millis(500)));
        let resume = last_id
            .map(|id| format!("Last-Event-ID: {id}\r\n"))
            .unwrap_or_default();
        if write!(s, "GET /v1/events HTTP/1.1\r\nHost: {addr}\r\n{resume}\r\n").is_err() {
            continue;
        }
        let mut r = BufReader::new(s);
        let mut line = String::new();
        // The head, then a chunked body of SSE lines.
        loop {
            line.clear();
            match r.read_line(&mut line) {
                Ok(0) => break,
                Ok(_) if line == "\r\n" => break,
                Ok(_) => {}
                Err(_) if !done.load(Ordering::SeqCst) => {}
                Err(_) => return,
            }
        }
        let mut text = String::new();
        let mut kind = String::new();
        'chunks: while !done.load(Ordering::SeqCst) {
            line.clear();
            match r.read_line(&mut line) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => break,
            }
            let Ok(size) = usize::from_str_radix(line.trim(), 16) else {
                continue;
            };
            let mut chunk = vec![0; size + 2];
            let mut got = 0;
            while got < chunk.len() {
                match r.read(&mut chunk[got..]) {
                    Ok(0) => break 'chunks,
                    Ok(n) => got += n,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        if done.load(Ordering::SeqCst) {
                            return;
                        }
                    }
                    Err(_) => break 'chunks,
                }
            }
            text.push_str(&String::from_utf8_lossy(&chunk[..size]));
            while let Some(end) = text.find('\n') {
                let l: String = text.drain(..=end).collect();
                let l = l.trim_end();
                if let Some(k) = l.strip_prefix("event:") {
                    kind = k.trim().to_string();
                } else if let Some(id) = l.strip_prefix("id:") {
                    last_id = id.trim().parse().ok().or(last_id);
                } else if let Some(d) = l.strip_prefix("data:") {
                    let v: Value = serde_json::from_str(d.trim()).unwrap_or(Value::Null);
                    let mut out = Vec::new();
                    signals(&kind, &v, &mut resets, &mut out);
                    for s in out {
                        let _ = tx.send(s);
                    }
                }
            }
        }
    }
}

/// Waits for `want` among the signals, at most `within`.
pub(super) fn wait_signal(rx: &mpsc::Receiver<Signal>, want: Signal, within: Duration) -> bool {
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(s) if s == want => return true,
            Ok(_) => {}
            Err(_) => return false,
        }
    }
}
