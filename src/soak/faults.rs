//! The faults: which, how each is injected through the simulator's controls, and what the
//! daemon must say (events) and do (come back) for each.

use super::events::{wait_signal, Signal};
use super::Handles;
use serde_json::Value;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::time::Duration;

/// The faults injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Fault {
    Reset,
    Unplug,
    Stall,
    CorruptionBurst,
    CameraDrop,
    CameraUnplug,
}

pub(super) const FAULTS: [Fault; 6] = [
    Fault::Reset,
    Fault::Unplug,
    Fault::Stall,
    Fault::CorruptionBurst,
    Fault::CameraDrop,
    Fault::CameraUnplug,
];

impl Fault {
    pub(super) fn name(self) -> &'static str {
        match self {
            Fault::Reset => "reset",
            Fault::Unplug => "unplug",
            Fault::Stall => "stall",
            Fault::CorruptionBurst => "corruption_burst",
            Fault::CameraDrop => "camera_drop",
            Fault::CameraUnplug => "camera_unplug",
        }
    }
}

/// xorshift64*: the soak's choices, reproducible from `--seed`.
pub(super) struct Rng(pub(super) u64);

impl Rng {
    pub(super) fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub(super) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub(super) fn pick<T: Copy>(&mut self, of: &[T]) -> T {
        of[(self.next() % of.len() as u64) as usize]
    }
}

#[derive(Debug, Default, Clone, Copy)]
pub(super) struct FaultTally {
    pub(super) injected: u64,
    pub(super) surfaced: u64,
    /// The way back was seen (the link or the camera came back), where there is one to see.
    pub(super) recovered: u64,
    pub(super) recoverable: u64,
}

/// Injects one fault, waits for its event and undoes it; returns (surfaced, recovered).
pub(super) fn inject(
    fault: Fault,
    rig: &Handles,
    rx: &mpsc::Receiver<Signal>,
    rng: &mut Rng,
) -> FaultTally {
    while rx.try_recv().is_ok() {}
    let mut t = FaultTally {
        injected: 1,
        ..FaultTally::default()
    };
    let seen = |ok: bool| u64::from(ok);
    match fault {
        Fault::Reset => {
            rig.stage.control("reset");
            t.surfaced = seen(wait_signal(
                rx,
                Signal::DeviceReset,
                Duration::from_secs(10),
            ));
            t.recoverable = 1;
            t.recovered = seen(wait_signal(rx, Signal::LinkUp, Duration::from_secs(15)));
        }
        Fault::Unplug => {
            let ms = rng.uniform(300.0, 2000.0).round();
            rig.stage.control(&format!("unplug {ms}"));
            t.surfaced = seen(wait_signal(rx, Signal::LinkDown, Duration::from_secs(10)));
            t.recoverable = 1;
            t.recovered = seen(wait_signal(rx, Signal::LinkUp, Duration::from_secs(20)));
        }
        Fault::Stall => {
            // The stall shows when the axis next moves: a sweep's or a homing's move.
            let axis = rng.pick(&[0u8, 4]);
            rig.stage.control(&format!("stall {axis}"));
            t.surfaced = seen(wait_signal(
                rx,
                Signal::DeviceFault,
                Duration::from_secs(30),
            ));
            rig.stage.control(&format!("unstall {axis}"));
        }
        Fault::CorruptionBurst => {
            let corrupted = || {
                rig.stage
                    .query("stats")
                    .and_then(|j| serde_json::from_str::<Value>(&j).ok())
                    .and_then(|v| v["bytes_corrupted"].as_u64())
            };
            let before = corrupted();
            let p = rng.uniform(0.005, 0.05);
            rig.stage.control(&format!("corrupt-rate {p:.4}"));
            std::thread::sleep(Duration::from_secs_f64(rng.uniform(0.5, 2.0)));
            rig.stage.control("corrupt-rate 0");
            // A short, light burst on a quiet link can hit no byte at all (the simulator says
            // so): then nothing was injected and nothing is owed an event.
            if before.is_some() && corrupted() == before {
                t.injected = 0;
            } else {
                // Reported once a second.
                t.surfaced = seen(wait_signal(rx, Signal::LinkDamaged, Duration::from_secs(3)));
            }
        }
        Fault::CameraDrop => {
            set_drop_rate(rig, rng.uniform(0.1, 0.4));
            t.surfaced = seen(wait_signal(rx, Signal::FrameLost, Duration::from_secs(30)));
            set_drop_rate(rig, 0.0);
        }
        Fault::CameraUnplug => {
            rig.camera.disconnected.store(true, Ordering::SeqCst);
            t.surfaced = seen(wait_signal(
                rx,
                Signal::CameraSilent,
                Duration::from_secs(30),
            ));
            std::thread::sleep(Duration::from_secs_f64(rng.uniform(0.2, 1.5)));
            rig.camera.disconnected.store(false, Ordering::SeqCst);
            t.recoverable = 1;
            t.recovered = seen(wait_signal(rx, Signal::CameraBack, Duration::from_secs(60)));
        }
    }
    t
}

pub(super) fn set_drop_rate(rig: &Handles, p: f64) {
    *rig.camera
        .drop_rate
        .lock()
        .unwrap_or_else(|e| e.into_inner()) = p;
}
