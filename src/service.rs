//! Running under systemd (config/scheimd.service, `Type=notify`): `READY=1` once the API is
//! bound, `WATCHDOG=1` at half the `WatchdogSec=` interval while the controller answers, and
//! `STOPPING=1` on the way out. The notification protocol is one datagram to the socket named
//! by `$NOTIFY_SOCKET` (a path, or `@name` in the abstract namespace); without it these are
//! no-ops, so the daemon runs the same outside systemd.

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

/// Sends one notification; false when there is no socket or the send failed.
pub fn notify(state: &str) -> bool {
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return false;
    };
    let Ok(sock) = UnixDatagram::unbound() else {
        return false;
    };
    // Never block the caller: a receiver that is not reading (its queue holds ten datagrams
    // by default) must not stall the runtime; such a notification is dropped instead.
    if sock.set_nonblocking(true).is_err() {
        return false;
    }
    let path = path.to_string_lossy().to_string();
    let sent = if let Some(name) = path.strip_prefix('@') {
        use std::os::linux::net::SocketAddrExt;
        std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())
            .and_then(|addr| sock.send_to_addr(state.as_bytes(), &addr))
    } else {
        sock.send_to(state.as_bytes(), &path)
    };
    sent.is_ok()
}

/// Half the watchdog interval systemd asked for (`$WATCHDOG_USEC`, for this process when
/// `$WATCHDOG_PID` is set), or `None` without a watchdog.
pub fn watchdog_interval() -> Option<Duration> {
    if let Some(pid) = std::env::var_os("WATCHDOG_PID") {
        if pid.to_string_lossy() != std::process::id().to_string() {
            return None;
        }
    }
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    (usec > 0).then(|| Duration::from_micros(usec / 2))
}
