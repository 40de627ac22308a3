//! The controller: owns the hardware handles, runs long operations (moves, homing, sweeps) as
//! jobs, stores frames, and logs events. It knows nothing of HTTP; `api` is one client of it.
//!
//! Shape (after mini-redis's `Db`): [`Acquisition`] is a cheap clone around shared state. The
//! stage is itself a handle to the task that owns the serial link, the camera is behind one
//! mutex (each capture holds it for one frame), and each sweep is a task of its own that stops
//! on a watch channel.

pub mod bound;
mod camera_state;
pub mod event_body;
pub mod events;
pub mod frame_file;
pub mod lease;
pub mod metrics;
mod motion_gate;
mod operations;
pub mod products;
pub mod storage;
pub mod sweep;
mod triggered;

use crate::calibration::profile::ActiveCalibration;
use crate::hardware::camera::Camera;
use crate::hardware::stage::{Stage, StageError, StageStatus};
use crate::optics::{Axis, Imaging, Lens, Pose, RigGeometry, RigOptics, SensorGrid};
use event_body::{EventBody, LinkNews, StageNews, StageSummary, SweepNews};
use events::EventBus;
use lease::MotionLease;
use metrics::Metrics;
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use storage::SweepStore;
use tokio::sync::watch;

use camera_state::Captured;
pub use camera_state::{ConfigureError, FrameSource};
pub use motion_gate::{Motion, MotionError};
pub use operations::{Operation, OperationKind, OperationState};

/// Locks a mutex whether or not a panic poisoned it. Every critical section on the
/// controller's locks is one insert, remove, swap or clone, so the data behind a poisoned lock
/// is still whole; reading such a lock as empty would be worse than using it ("no sweep
/// running" would let a move start beside a sweep, and a stop would not reach the sweep).
pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// How often the link's retransmissions and damaged frames are reported ("link" events).
const LINK_REPORT_PERIOD: std::time::Duration = std::time::Duration::from_secs(1);

/// Why a running sweep or operation is told to stop: `POST /v1/sweeps/{id}/cancel`, a stop
/// or an emergency stop end it as cancelled (an operation as stopped), the daemon stopping
/// (SIGTERM) as interrupted; the manifest's and the operation's `stopped_by` names which.
pub use storage::StoppedBy as StopReason;

/// How long a shutdown waits for the stage to stop and for a sweep to write its final state,
/// whatever the hardware does (an unplugged stage answers nothing).
pub const SHUTDOWN_BUDGET: std::time::Duration = std::time::Duration::from_secs(5);

/// How long a stop waits for the device's answer before it is reported as unanswered.
const STOP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Axis targets checked against this rig: its axes, each once, finite, inside the soft limits.
/// What a move takes, so that nothing unchecked reaches the stage. Made by the API's
/// validation (`api::targets`), which names the field of any target it refuses; the stage
/// checks the limits again before a byte is sent.
#[derive(Debug, Clone, PartialEq)]
pub struct Validated(Vec<(Axis, f64)>);

impl Validated {
    /// For the validation that did the checks above.
    pub(crate) fn checked(targets: Vec<(Axis, f64)>) -> Validated {
        Validated(targets)
    }

    pub fn targets(&self) -> &[(Axis, f64)] {
        &self.0
    }

    pub fn into_inner(self) -> Vec<(Axis, f64)> {
        self.0
    }
}

/// Motion refused because something else owns it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MotionBusy {
    /// A sweep runs: it owns the motion until it ends; stop or emergency-stop it to move.
    Sweep(String),
    /// An operation runs that this one may not run beside (a sweep waits for any move; an
    /// autofocus or a focal search owns the motion).
    Operation { id: u64, kind: OperationKind },
}

#[derive(Clone)]
pub struct Acquisition {
    stage: Arc<dyn Stage>,
    camera: Arc<Mutex<Box<dyn Camera>>>,
    /// The lens, the sensor's pixel grid and the map from the axes to the optical pose: as the
    /// config says, or as the active calibration measured them. Replaced whole (never while a
    /// sweep runs: its frames' planes of focus and cover lists must come from one rig).
    rig: Arc<std::sync::RwLock<Rig>>,
    /// The lens and sensor as configured: what a calibration is fitted against.
    nominal: (Lens, SensorGrid),
    store: SweepStore,
    events: EventBus,
    lease: MotionLease,
    metrics: Arc<Metrics>,
    ops: Arc<Mutex<BTreeMap<u64, Operation>>>,
    next_op: Arc<AtomicU64>,
    /// Every stop and every command of a motion operation pass it (`motion_gate`).
    gate: Arc<motion_gate::MotionGate>,
    sweeps: Arc<Mutex<HashMap<String, watch::Sender<Option<StopReason>>>>>,
    sweep_tasks: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>,
    /// The newest frame captured (for the live view), sent only while someone listens.
    latest: Arc<watch::Sender<Option<Arc<crate::hardware::camera::Frame>>>>,
    /// The newest frame captured by anyone, and when: what a viewer gets during a sweep.
    last_frame: Arc<Mutex<Option<Captured>>>,
    /// One capture for all the viewers that ask at once.
    viewer_gate: Arc<tokio::sync::Mutex<()>>,
    /// Set, under the sweeps lock, while the camera is being reconfigured: no sweep starts then.
    camera_busy: Arc<std::sync::atomic::AtomicBool>,
    /// The last capture failed for something other than a lost frame (the camera is gone,
    /// stopped or silent): cleared, with a "camera" event, by the next good frame.
    camera_failing: Arc<std::sync::atomic::AtomicBool>,
    /// The camera's description and its settings as last applied, kept apart from the camera:
    /// its lock is held for a whole frame, and `GET /v1/status` must not wait a readout for
    /// them (nor block a runtime worker doing so). Written only by `configure_camera`.
    camera_view: Arc<Mutex<CameraView>>,
    /// The clocks' offset the last triggered run ended with (`triggered::KnownClock`).
    known_clock: Arc<Mutex<Option<triggered::KnownClock>>>,
}

/// The rig the optics run with, and the calibration it came from (none: the config's).
#[derive(Debug, Clone)]
pub struct Rig {
    pub optics: RigOptics,
    pub calibration: Option<Arc<ActiveCalibration>>,
}

/// What [`Acquisition::camera_view`] answers.
pub type CameraView = (
    crate::hardware::camera::CameraInfo,
    crate::hardware::camera::CameraSettings,
);

impl Acquisition {
    /// Starts the controller: recovers the store, and begins logging the stage's state changes
    /// as events. Call inside a tokio runtime.
    pub fn new(
        stage: Arc<dyn Stage>,
        camera: Box<dyn Camera>,
        lens: Lens,
        sensor: SensorGrid,
        store: SweepStore,
    ) -> std::io::Result<Acquisition> {
        let interrupted = store.recover()?;
        let metrics = Arc::new(Metrics::default());
        for _ in &interrupted {
            Metrics::inc(&metrics.sweeps_interrupted);
        }
        let view = (camera.info(), camera.settings());
        let acq = Acquisition {
            stage,
            camera: Arc::new(Mutex::new(camera)),
            rig: Arc::new(std::sync::RwLock::new(Rig {
                optics: RigOptics {
                    lens,
                    sensor,
                    geometry: RigGeometry::nominal(),
                },
                calibration: None,
            })),
            nominal: (lens, sensor),
            store,
            events: EventBus::new(),
            lease: MotionLease::default(),
            metrics,
            ops: Arc::default(),
            // Operation ids are over the boot's base, as event ids are: `/v1/operations/{id}`
            // never names another boot's operation.
            next_op: Arc::new(AtomicU64::new(
                events::id_base(crate::hardware::host_time_ms()) + 1,
            )),
            gate: Arc::default(),
            sweeps: Arc::default(),
            sweep_tasks: Arc::default(),
            latest: Arc::new(watch::channel(None).0),
            last_frame: Arc::default(),
            viewer_gate: Arc::default(),
            camera_busy: Arc::default(),
            camera_failing: Arc::default(),
            known_clock: Arc::default(),
            camera_view: Arc::new(Mutex::new(view)),
        };
        for id in interrupted {
            tracing::warn!(sweep = %id, "sweep was interrupted by a restart");
            acq.events.publish(EventBody::Sweep(SweepNews::Recovered {
                id,
                state: storage::SweepState::Interrupted,
                recovered: true,
            }));
        }
        acq.spawn_stage_watch();
        Ok(acq)
    }

    /// The motor stages. Moves go through [`Acquisition::start_move`] and the sweeps, which
    /// hold the one-motion rule; this is for status and the stops.
    pub fn stage(&self) -> &dyn Stage {
        self.stage.as_ref()
    }

    /// Runs the optics with `active`'s rig from now on (before serving: a calibration the
    /// config names).
    pub fn with_calibration(self, active: ActiveCalibration) -> Acquisition {
        *self.rig.write().unwrap_or_else(|e| e.into_inner()) = Rig {
            optics: active.rig,
            calibration: Some(Arc::new(active)),
        };
        self
    }

    /// Makes `active` the calibration the optics run with, while serving (a calibration
    /// session's apply). Refused while a sweep runs, checked under the lock that registers
    /// sweeps: a sweep's frames are described by one rig from its plan to its last frame.
    pub fn activate_calibration(&self, active: ActiveCalibration) -> Result<(), MotionBusy> {
        let running = lock(&self.sweeps);
        if let Some(id) = running.keys().next() {
            return Err(MotionBusy::Sweep(id.clone()));
        }
        *self.rig.write().unwrap_or_else(|e| e.into_inner()) = Rig {
            optics: active.rig,
            calibration: Some(Arc::new(active)),
        };
        drop(running);
        Ok(())
    }

    /// The rig the optics run with now, and its calibration: one snapshot, so that the two
    /// always belong together.
    pub fn rig(&self) -> Rig {
        self.rig.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The lens and sensor as configured, whatever calibration is active: what a calibration
    /// is fitted against.
    pub fn nominal(&self) -> (Lens, SensorGrid) {
        self.nominal
    }

    /// Lens, sensor and the map from axes to the optical pose.
    pub fn rig_optics(&self) -> RigOptics {
        self.rig().optics
    }

    /// The model at the reported axis positions `axes`: the optical pose they give (through
    /// the calibration's zeros and sensor mount), or `None` if the model refuses it.
    pub fn imaging_at(&self, axes: &Pose) -> Option<Imaging> {
        self.rig_optics().imaging_at(axes)
    }

    pub fn store(&self) -> &SweepStore {
        &self.store
    }

    pub fn events(&self) -> &EventBus {
        &self.events
    }

    pub fn lease(&self) -> &MotionLease {
        &self.lease
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    /// Publishes a "stage" event whenever the link, the faults, or an axis's state, homing or
    /// trust change (positions alone are not events: `GET /v1/status` has them), and a "link"
    /// event each period in which frames were sent again or arrived damaged.
    fn spawn_stage_watch(&self) {
        let mut rx = self.stage.subscribe();
        let events = self.events.clone();
        tokio::spawn(async move {
            let mut last: Option<StageSummary> = None;
            let mut tick = tokio::time::interval(LINK_REPORT_PERIOD);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut reported = rx.borrow().link;
            loop {
                let status = rx.borrow_and_update().clone();
                let now = StageSummary::of(&status);
                if !last.as_ref().is_some_and(|l| l.same_state(&now)) {
                    let fault =
                        now.faults != 0 && last.as_ref().is_none_or(|l| l.faults != now.faults);
                    let news = StageNews::Summary(now.clone());
                    events.publish(if fault {
                        EventBody::Fault(news)
                    } else {
                        EventBody::Stage(news)
                    });
                    last = Some(now);
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() {
                        return;
                    },
                    _ = tick.tick() => {
                        // A damaged or lossy link is a fault too, though the protocol hides
                        // it: said at most once a period, with what happened in it.
                        let link = rx.borrow().link;
                        let retransmits = link.retransmits.saturating_sub(reported.retransmits);
                        let bad_frames = link.bad_frames.saturating_sub(reported.bad_frames);
                        if retransmits > 0 || bad_frames > 0 {
                            events.publish(EventBody::Link(LinkNews {
                                retransmits,
                                bad_frames,
                                period_s: LINK_REPORT_PERIOD.as_secs_f64(),
                                retransmits_total: link.retransmits,
                                bad_frames_total: link.bad_frames,
                            }));
                        }
                        reported = link;
                    }
                }
            }
        });
    }

    pub fn running_sweeps(&self) -> Vec<String> {
        lock(&self.sweeps).keys().cloned().collect()
    }

    /// Moves the rig (an operation); the targets were validated by the caller. Refused while
    /// a sweep or an operation that owns the motion runs (`operations`).
    pub fn start_move(&self, targets: Validated) -> Result<u64, MotionBusy> {
        self.start_stage_command(OperationKind::Move, move |motion| async move {
            motion.move_to(targets.targets()).await.map(|_| ())
        })
    }

    /// Homes the axes (an operation); refused as a move is.
    pub fn start_home(&self, axes: Vec<Axis>) -> Result<u64, MotionBusy> {
        self.start_stage_command(OperationKind::Home, move |motion| async move {
            motion.home(&axes).await.map(|_| ())
        })
    }

    /// The first operation still running that moves the rig.
    pub(crate) fn running_operation(&self) -> Option<MotionBusy> {
        self.running_motion(|_| true).into_iter().next()
    }

    /// Tells the running sweep (if any) to end, for `reason`.
    fn end_sweeps(&self, reason: StopReason) {
        let senders: Vec<_> = lock(&self.sweeps).values().cloned().collect();
        for tx in senders {
            let _ = tx.send(Some(reason));
        }
    }

    /// A decelerated stop of every axis, which also ends a running sweep (`stopped_by:
    /// stop`) and every operation that moves the rig (`stopped`). Anyone may stop. Waits at
    /// most [`STOP_TIMEOUT`] for the device's answer.
    pub async fn stop(&self) -> Result<(), StageError> {
        self.end_sweeps(StopReason::Stop);
        let stopping = self.gate.stop(StopReason::Stop, || self.stage.stop());
        self.stop_operations(StopReason::Stop);
        match tokio::time::timeout(STOP_TIMEOUT, stopping.answer()).await {
            Ok(r) => r,
            Err(_) => Err(StageError::LinkDown),
        }
    }

    /// Stops every axis dead (sent at once, outside the link's queue), latches the device's
    /// ESTOP fault, and ends a running sweep (`stopped_by: emergency_stop`). Anyone may.
    pub fn emergency_stop(&self) {
        // The sweep is told first: the moves the stop cuts short fail, and a sweep that sees
        // its move fail looks for a stop before it calls that a failure (it must find this).
        self.end_sweeps(StopReason::EmergencyStop);
        self.gate.stop(StopReason::EmergencyStop, || {
            self.stage.emergency_stop();
            std::future::ready(())
        });
        self.stop_operations(StopReason::EmergencyStop);
        self.events
            .publish(EventBody::Fault(StageNews::EmergencyStop {
                emergency_stop: true,
            }));
        tracing::warn!("emergency stop");
    }

    /// Clears the device's latched faults (after an emergency stop, say) so that the axes can
    /// be homed again; they still need homing. Refused while a sweep runs.
    pub async fn clear_faults(&self) -> Result<(), ClearError> {
        if let Some(id) = self.running_sweeps().into_iter().next() {
            return Err(ClearError::Busy(MotionBusy::Sweep(id)));
        }
        let r = tokio::time::timeout(STOP_TIMEOUT, self.stage.clear_faults())
            .await
            .unwrap_or(Err(StageError::LinkDown));
        r.map_err(ClearError::Stage)?;
        self.events
            .publish(EventBody::Stage(StageNews::FaultsCleared {
                faults_cleared: true,
            }));
        tracing::info!("faults cleared");
        Ok(())
    }

    /// The axes this rig has.
    pub fn axes(&self) -> Vec<Axis> {
        self.stage.status().axes.iter().map(|a| a.axis).collect()
    }

    /// Stops everything for a shutdown: running sweeps end as interrupted, operations as
    /// stopped, the stage stops.
    /// Bounded by [`SHUTDOWN_BUDGET`] whatever the hardware does: a sweep whose final state is
    /// not written by then is left for recovery to mark interrupted at the next start.
    pub async fn shutdown(&self) {
        self.end_sweeps(StopReason::Shutdown);
        let deadline = tokio::time::Instant::now() + SHUTDOWN_BUDGET;
        let stopping = self.gate.stop(StopReason::Shutdown, || self.stage.stop());
        self.stop_operations(StopReason::Shutdown);
        if tokio::time::timeout_at(deadline, stopping.answer())
            .await
            .is_err()
        {
            tracing::warn!("the stage did not answer the stop");
        }
        let tasks: Vec<_> = lock(&self.sweep_tasks).drain(..).collect();
        for t in tasks {
            if tokio::time::timeout_at(deadline, t).await.is_err() {
                tracing::warn!("a sweep did not end within the shutdown budget");
            }
        }
    }
}

/// Why faults were not cleared.
#[derive(Debug)]
pub enum ClearError {
    Busy(MotionBusy),
    Stage(StageError),
}

/// The measured pose, when every configured axis has a position; axes the rig lacks keep
/// their fronto-parallel value.
pub fn measured_pose(s: &StageStatus) -> Option<Pose> {
    let mut pose = Pose::fronto_parallel(f64::NAN);
    for a in &s.axes {
        if !a.measured.is_finite() {
            return None;
        }
        pose.set(a.axis, a.axis.to_internal(a.measured));
    }
    pose.sensor_distance_mm.is_finite().then_some(pose)
}

/// A stable name for each stage error, used in problem types and operation records.
pub fn stage_error_kind(e: &StageError) -> &'static str {
    match e {
        StageError::SoftLimit { .. } => "soft_limit",
        StageError::NotFinite { .. } => "not_finite",
        StageError::NeedsHome { .. } => "needs_home",
        StageError::UnknownAxis { .. } => "unknown_axis",
        StageError::DuplicateAxis { .. } => "duplicate_axis",
        StageError::LinkDown => "link_down",
        StageError::DeviceReset => "device_reset",
        StageError::Rejected { .. } => "rejected",
        StageError::Timeout { .. } => "timeout",
        StageError::Faulted { .. } => "faulted",
        StageError::Busy { .. } => "busy",
        StageError::Shutdown => "shutdown",
        StageError::ConfigMismatch { .. } => "config_mismatch",
        StageError::NoTriggerOutput(_) => "no_trigger_output",
    }
}

#[cfg(test)]
mod lock_tests {
    use super::*;

    /// A panic while the sweeps lock was held used to read as "no sweep running" (and an
    /// emergency stop would not have reached the sweep).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_poisoned_sweeps_lock_still_shows_the_running_sweep() {
        let dir = std::env::temp_dir().join(format!("scheimd-poison-{}", std::process::id()));
        let rig = crate::rig::SimRig::start(crate::rig::SimRigOptions::new(&dir)).expect("rig");
        let acq = rig.state.acq.clone();
        let (tx, mut rx) = watch::channel(None);
        lock(&acq.sweeps).insert("s1".to_string(), tx);
        let sweeps = acq.sweeps.clone();
        let _ = std::thread::spawn(move || {
            let _held = sweeps.lock();
            panic!("poisons the sweeps lock (expected in this test)");
        })
        .join();
        assert!(acq.sweeps.is_poisoned());
        assert_eq!(acq.running_sweeps(), vec!["s1".to_string()]);
        assert_eq!(acq.running_operations(), 1);
        assert!(acq.cancel_sweep("s1"), "the cancel did not reach the sweep");
        assert_eq!(*rx.borrow_and_update(), Some(StopReason::Cancel));
        assert!(matches!(
            acq.start_move(Validated::checked(vec![(Axis::LensTilt, 1.0)])),
            Err(MotionBusy::Sweep(_))
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
