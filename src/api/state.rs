//! What every handler and layer shares: the controller, the security settings, the
//! idempotency cache and the live view. A leaf module: it imports no handler.

use super::error::ApiError;
use super::idempotency::IdempotencyCache;
use super::live::LiveView;
use crate::acquisition::Acquisition;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

#[derive(Clone)]
pub struct AppState {
    pub acq: Acquisition,
    pub security: Arc<Security>,
    pub idempotency: IdempotencyCache,
    pub live: LiveView,
    /// Calibration sessions (`/v1/calibration/sessions`).
    pub calibrations: super::calibration_session::CalibrationSessions,
    /// The simulated camera's scene, when the camera is simulated (`/v1/sim/scene`).
    pub sim_scene: Option<crate::hardware::sim_camera::SceneHandle>,
    /// Whether a sweep's products are being made (`/v1/sweeps/{id}/composite`).
    pub products: super::products::ProductJobs,
    /// The latest autofocus operations' curves and fits (`/v1/autofocus`).
    pub autofocus: super::autofocus::AutofocusResults,
    /// The single frames being encoded (`GET /v1/camera/frame`), bounded.
    pub frames: FrameRequests,
}

/// Single-frame requests in flight, bounded: each holds a frame, its encoding and, with
/// `quality=1`, the detector's buffers (some 2 MB at 1280 x 1024), so a crowd of clients could
/// otherwise hold the daemon's memory. At most [`FrameRequests::ENCODING`] are encoded at once
/// and [`FrameRequests::IN_FLIGHT`] held in all; one more is answered 503 at once.
#[derive(Debug, Clone)]
pub struct FrameRequests {
    pub in_flight: Arc<tokio::sync::Semaphore>,
    pub encoding: Arc<tokio::sync::Semaphore>,
}

impl FrameRequests {
    pub const IN_FLIGHT: usize = 32;
    pub const ENCODING: usize = 2;
}

impl Default for FrameRequests {
    fn default() -> Self {
        FrameRequests {
            in_flight: Arc::new(tokio::sync::Semaphore::new(Self::IN_FLIGHT)),
            encoding: Arc::new(tokio::sync::Semaphore::new(Self::ENCODING)),
        }
    }
}

impl AppState {
    pub fn new(acq: Acquisition, security: Security) -> AppState {
        AppState {
            live: LiveView::new(acq.clone()),
            acq,
            security: Arc::new(security),
            idempotency: IdempotencyCache::default(),
            calibrations: Default::default(),
            sim_scene: None,
            products: Default::default(),
            autofocus: Default::default(),
            frames: Default::default(),
        }
    }

    /// The state of a rig whose camera is simulated: its scene can be restaged.
    pub fn with_sim_scene(mut self, scene: crate::hardware::sim_camera::SceneHandle) -> AppState {
        self.sim_scene = Some(scene);
        self
    }
}

/// Who may ask what (SYSTEM.md: loopback by default, a bearer token off it).
#[derive(Debug, Clone)]
pub struct Security {
    /// Bearer token that mutating calls must present; `None` = open (loopback only).
    pub token: Option<Arc<str>>,
    pub hosts: HostPolicy,
}

impl Security {
    /// Open (no token), for the daemon bound to `bind`.
    pub fn open(bind: SocketAddr) -> Security {
        Security {
            token: None,
            hosts: HostPolicy::new(bind, Vec::new()),
        }
    }
}

/// The names under which this daemon may be addressed (`Host`, and the authority of an
/// `Origin`). A page on another site that has its DNS name rebound to this machine's address
/// reaches the daemon under that other name: refusing names that are not ours keeps such a page
/// from using the API as the operator's browser would.
#[derive(Debug)]
pub struct HostPolicy {
    /// The address listened on: known once the listener is bound ([`HostPolicy::bound`]).
    bind: std::sync::RwLock<SocketAddr>,
    names: Vec<String>,
}

impl Clone for HostPolicy {
    fn clone(&self) -> Self {
        HostPolicy {
            bind: std::sync::RwLock::new(self.addr()),
            names: self.names.clone(),
        }
    }
}

impl HostPolicy {
    /// `names`: further host names (`http.allowed_hosts`), matched case-insensitively.
    pub fn new(bind: SocketAddr, names: Vec<String>) -> HostPolicy {
        HostPolicy {
            bind: std::sync::RwLock::new(bind),
            names: names.into_iter().map(|n| n.to_ascii_lowercase()).collect(),
        }
    }

    /// The listener is bound to `addr` (its port may have been chosen by the system).
    pub fn bound(&self, addr: SocketAddr) {
        *self.bind.write().unwrap_or_else(|e| e.into_inner()) = addr;
    }

    fn addr(&self) -> SocketAddr {
        *self.bind.read().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether the daemon listens on a loopback address only.
    pub fn loopback_only(&self) -> bool {
        self.addr().ip().is_loopback()
    }

    /// Whether `authority` (`host[:port]`) names this daemon. Allowed: IP literals this daemon
    /// listens on (any IP when bound to all interfaces: a literal cannot be rebound), any
    /// loopback address and `localhost` when it listens on loopback or everywhere, and the
    /// configured names; with the port it listens on (or none, meaning 80).
    pub fn allows(&self, authority: &str) -> bool {
        let Some((host, port)) = split_authority(authority) else {
            return false;
        };
        let bind = self.addr();
        if port.unwrap_or(80) != bind.port() {
            return false;
        }
        let ip = bind.ip();
        let local = ip.is_loopback() || ip.is_unspecified();
        if let Ok(h) = host.parse::<IpAddr>() {
            return h == ip || ip.is_unspecified() || (h.is_loopback() && local);
        }
        let host = host.to_ascii_lowercase();
        (local && (host == "localhost" || host.ends_with(".localhost")))
            || self.names.contains(&host)
    }
}

/// `host[:port]`, the host of an IPv6 literal in brackets.
fn split_authority(a: &str) -> Option<(&str, Option<u16>)> {
    if a.is_empty() || a.contains(['/', '@', ' ']) {
        return None;
    }
    if let Some(rest) = a.strip_prefix('[') {
        let (host, after) = rest.split_once(']')?;
        let port = match after {
            "" => None,
            p => Some(p.strip_prefix(':')?.parse().ok()?),
        };
        return Some((host, port));
    }
    match a.rsplit_once(':') {
        Some((h, p)) => Some((h, Some(p.parse().ok()?))),
        None => Some((a, None)),
    }
}

/// Runs blocking work (planning, file IO, a camera call) off the async workers; a panic in it
/// is a 500 whose detail goes to the log.
pub async fn blocking<T: Send + 'static>(
    what: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::internal(what, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_our_names_are_allowed() {
        let lo = HostPolicy::new("127.0.0.1:8080".parse().unwrap(), vec!["rig-1.lab".into()]);
        for ok in [
            "127.0.0.1:8080",
            "localhost:8080",
            "[::1]:8080",
            "Rig-1.Lab:8080",
        ] {
            assert!(lo.allows(ok), "{ok}");
        }
        for bad in [
            "evil.example:8080",
            "127.0.0.1:9090",
            "127.0.0.1",
            "localhost.evil.example:8080",
            "192.168.1.5:8080",
            "",
            "a/b:8080",
            "[::1:8080",
        ] {
            assert!(!lo.allows(bad), "{bad}");
        }
        let any = HostPolicy::new("0.0.0.0:80".parse().unwrap(), vec![]);
        assert!(any.allows("192.168.1.5") && any.allows("localhost"));
        assert!(!any.allows("rebound.example"));
        let one = HostPolicy::new("192.168.1.5:8080".parse().unwrap(), vec![]);
        assert!(one.allows("192.168.1.5:8080") && !one.allows("localhost:8080"));
    }
}
