//! The motion lease (SYSTEM.md "HTTP API conventions"): one client at a time may move the rig;
//! the others observe, and anyone may stop. A lease is taken with a time to live and renewed;
//! one that is not renewed lapses, so a crashed client does not lock the rig forever. While
//! nobody holds a lease, motion is open to every (authorised) client.

use serde::Serialize;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Longest time to live a lease may ask for.
pub const MAX_TTL: Duration = Duration::from_secs(3600);

#[derive(Debug, Clone, Serialize, PartialEq, schemars::JsonSchema)]
pub struct LeaseInfo {
    pub id: String,
    pub holder: String,
    /// Seconds until it lapses unless renewed.
    pub expires_in_s: f64,
}

#[derive(Debug, Clone)]
struct Lease {
    id: String,
    holder: String,
    expires: Instant,
}

impl Lease {
    fn info(&self, now: Instant) -> LeaseInfo {
        LeaseInfo {
            id: self.id.clone(),
            holder: self.holder.clone(),
            expires_in_s: self.expires.saturating_duration_since(now).as_secs_f64(),
        }
    }
}

/// Why a motion request was refused: somebody else holds the lease.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseConflict {
    pub holder: String,
    pub expires_in_s: f64,
}

#[derive(Clone, Default)]
pub struct MotionLease {
    current: Arc<Mutex<Option<Lease>>>,
    counter: Arc<std::sync::atomic::AtomicU64>,
}

impl MotionLease {
    fn live(&self, now: Instant) -> std::sync::MutexGuard<'_, Option<Lease>> {
        let mut g = self.current.lock().unwrap_or_else(|e| e.into_inner());
        if g.as_ref().is_some_and(|l| l.expires <= now) {
            *g = None;
        }
        g
    }

    /// Takes the lease for `holder`, or renews it when `holder` already has it.
    pub fn acquire(&self, holder: &str, ttl: Duration) -> Result<LeaseInfo, LeaseConflict> {
        let now = Instant::now();
        let mut g = self.live(now);
        match g.as_mut() {
            Some(l) if l.holder != holder => Err(LeaseConflict {
                holder: l.holder.clone(),
                expires_in_s: l.expires.saturating_duration_since(now).as_secs_f64(),
            }),
            Some(l) => {
                l.expires = now + ttl;
                Ok(l.info(now))
            }
            None => {
                let n = self
                    .counter
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let id = format!("lease-{:x}-{n}", crate::hardware::host_time_ms());
                let lease = Lease {
                    id,
                    holder: holder.into(),
                    expires: now + ttl,
                };
                let info = lease.info(now);
                *g = Some(lease);
                Ok(info)
            }
        }
    }

    /// Renews the lease `id`; `None` when it is not the current one.
    pub fn renew(&self, id: &str, ttl: Duration) -> Option<LeaseInfo> {
        let now = Instant::now();
        let mut g = self.live(now);
        let l = g.as_mut().filter(|l| l.id == id)?;
        l.expires = now + ttl;
        Some(l.info(now))
    }

    /// Gives the lease `id` back; false when it was not the current one.
    pub fn release(&self, id: &str) -> bool {
        let mut g = self.live(Instant::now());
        if g.as_ref().is_some_and(|l| l.id == id) {
            *g = None;
            true
        } else {
            false
        }
    }

    pub fn current(&self) -> Option<LeaseInfo> {
        let now = Instant::now();
        self.live(now).as_ref().map(|l| l.info(now))
    }

    /// May a request presenting `presented` (the `Motion-Lease` header) move the rig?
    pub fn check(&self, presented: Option<&str>) -> Result<(), LeaseConflict> {
        let now = Instant::now();
        match self.live(now).as_ref() {
            Some(l) if Some(l.id.as_str()) != presented => Err(LeaseConflict {
                holder: l.holder.clone(),
                expires_in_s: l.expires.saturating_duration_since(now).as_secs_f64(),
            }),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_holder_at_a_time_and_a_lapsed_lease_frees_the_rig() {
        let lease = MotionLease::default();
        assert!(lease.check(None).is_ok());
        let a = lease.acquire("a", Duration::from_millis(50)).unwrap();
        assert_eq!(
            lease
                .acquire("b", Duration::from_secs(5))
                .unwrap_err()
                .holder,
            "a"
        );
        assert!(lease.check(None).is_err());
        assert!(lease.check(Some("forged")).is_err());
        assert!(lease.check(Some(&a.id)).is_ok());
        std::thread::sleep(Duration::from_millis(80));
        assert!(lease.check(None).is_ok());
        let b = lease.acquire("b", Duration::from_secs(5)).unwrap();
        assert!(lease.renew(&a.id, Duration::from_secs(5)).is_none());
        assert!(!lease.release(&a.id));
        assert!(lease.release(&b.id));
        assert!(lease.current().is_none());
    }
}
