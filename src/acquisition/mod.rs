//! The controller: owns the hardware handles, runs long operations (moves, homing, sweeps) as
//! jobs, stores frames, and logs events. It knows nothing of HTTP; `api` is one client of it.
//!
//! Shape (after mini-redis's `Db`): [`Acquisition`] is a cheap clone around shared state. The
//! stage is itself a handle to the task that owns the serial link, the camera is behind one
//! mutex (each capture holds it for one frame), and each sweep is a task of its own that stops
//! on a watch channel.

pub mod events;
pub mod lease;
pub mod metrics;
pub mod storage;
pub mod sweep;

use crate::hardware::camera::Camera;
use crate::hardware::stage::{Stage, StageError, StageStatus};
use crate::hardware::SerialStage;
use crate::optics::{Axis, Imaging, Lens, PlaneSpec, Pose, SensorGrid};
use events::EventBus;
use lease::MotionLease;
use metrics::Metrics;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use storage::SweepStore;
use tokio::sync::watch;

/// A long operation (move or homing) and how it ended.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Operation {
    pub id: u64,
    pub kind: String,
    /// "running", "succeeded" or "failed".
    pub state: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The stage error's kind when it failed ("needs_home", "link_down", ...).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_kind: Option<String>,
}

/// Operations kept for `GET /v1/operations/{id}`.
const OPERATIONS_KEPT: usize = 1000;

/// Why a running sweep is told to stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// `DELETE /v1/sweeps/{id}`: the sweep ends as cancelled.
    Cancel,
    /// The daemon is stopping (SIGTERM): it ends as interrupted.
    Shutdown,
}

#[derive(Clone)]
pub struct Acquisition {
    pub stage: SerialStage,
    pub camera: Arc<Mutex<Box<dyn Camera>>>,
    pub lens: Lens,
    /// The camera's sensor as the optics sees it.
    pub sensor: SensorGrid,
    pub store: SweepStore,
    pub events: EventBus,
    pub lease: MotionLease,
    pub metrics: Arc<Metrics>,
    ops: Arc<Mutex<BTreeMap<u64, Operation>>>,
    next_op: Arc<AtomicU64>,
    sweeps: Arc<Mutex<HashMap<String, watch::Sender<Option<StopReason>>>>>,
    sweep_tasks: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>,
    /// The newest frame captured (for the live view), sent only while someone listens.
    latest: Arc<watch::Sender<Option<Arc<crate::hardware::camera::Frame>>>>,
}

impl Acquisition {
    /// Starts the controller: recovers the store, and begins logging the stage's state changes
    /// as events. Call inside a tokio runtime.
    pub fn new(
        stage: SerialStage,
        camera: Box<dyn Camera>,
        lens: Lens,
        sensor: SensorGrid,
        store: SweepStore,
    ) -> std::io::Result<Acquisition> {
        let interrupted = store.recover()?;
        let acq = Acquisition {
            stage,
            camera: Arc::new(Mutex::new(camera)),
            lens,
            sensor,
            store,
            events: EventBus::new(),
            lease: MotionLease::default(),
            metrics: Arc::new(Metrics::default()),
            ops: Arc::default(),
            next_op: Arc::new(AtomicU64::new(1)),
            sweeps: Arc::default(),
            sweep_tasks: Arc::default(),
            latest: Arc::new(watch::channel(None).0),
        };
        for id in interrupted {
            tracing::warn!(sweep = %id, "sweep was interrupted by a restart");
            acq.events.publish(
                "sweep",
                serde_json::json!({ "id": id, "state": "interrupted", "recovered": true }),
            );
        }
        acq.spawn_stage_watch();
        Ok(acq)
    }

    /// Publishes a "stage" event whenever the link, the faults, or an axis's state, homing or
    /// trust change (positions alone are not events: `GET /v1/status` has them).
    fn spawn_stage_watch(&self) {
        let mut rx = self.stage.subscribe();
        let events = self.events.clone();
        tokio::spawn(async move {
            let summary = |s: &StageStatus| {
                serde_json::json!({
                    "link_up": s.link_up,
                    "faults": s.faults,
                    "resets": s.resets,
                    "axes": s.axes.iter().map(|a| serde_json::json!({
                        "axis": a.axis, "state": a.state, "homed": a.homed,
                        "needs_home": a.needs_home,
                    })).collect::<Vec<_>>(),
                })
            };
            let mut last = serde_json::Value::Null;
            loop {
                let now = summary(&rx.borrow_and_update());
                if now != last {
                    let fault = now["faults"] != 0 && now["faults"] != last["faults"];
                    events.publish(if fault { "fault" } else { "stage" }, now.clone());
                    last = now;
                }
                if rx.changed().await.is_err() {
                    return;
                }
            }
        });
    }

    pub fn begin_operation(&self, kind: &str) -> u64 {
        let id = self.next_op.fetch_add(1, Ordering::SeqCst);
        let mut ops = self.ops.lock().unwrap_or_else(|e| e.into_inner());
        while ops.len() >= OPERATIONS_KEPT {
            let Some(oldest) = ops.keys().next().copied() else {
                break;
            };
            ops.remove(&oldest);
        }
        ops.insert(
            id,
            Operation {
                id,
                kind: kind.into(),
                state: "running".into(),
                error: None,
                error_kind: None,
            },
        );
        drop(ops);
        self.events.publish(
            "operation",
            serde_json::json!({ "id": id, "kind": kind, "state": "running" }),
        );
        id
    }

    pub fn finish_operation(&self, id: u64, result: Result<(), StageError>) {
        let mut ops = self.ops.lock().unwrap_or_else(|e| e.into_inner());
        let Some(op) = ops.get_mut(&id) else {
            return;
        };
        match result {
            Ok(()) => op.state = "succeeded".into(),
            Err(e) => {
                op.state = "failed".into();
                op.error = Some(e.to_string());
                op.error_kind = Some(stage_error_kind(&e).into());
            }
        }
        let event = serde_json::to_value(&*op).unwrap_or_default();
        drop(ops);
        self.events.publish("operation", event);
    }

    pub fn operation(&self, id: u64) -> Option<Operation> {
        self.ops.lock().ok()?.get(&id).cloned()
    }

    pub fn running_operations(&self) -> usize {
        let ops = self
            .ops
            .lock()
            .map(|o| o.values().filter(|o| o.state == "running").count());
        ops.unwrap_or(0) + self.running_sweeps().len()
    }

    pub fn running_sweeps(&self) -> Vec<String> {
        self.sweeps
            .lock()
            .map(|s| s.keys().cloned().collect())
            .unwrap_or_default()
    }

    /// Moves the rig (an operation); the targets were validated by the caller.
    pub fn start_move(&self, targets: Vec<(Axis, f64)>) -> u64 {
        let id = self.begin_operation("move");
        let acq = self.clone();
        tokio::spawn(async move {
            let r = acq.stage.move_to(&targets).await.map(|_| ());
            acq.finish_operation(id, r);
        });
        id
    }

    pub fn start_home(&self, axes: Vec<Axis>) -> u64 {
        let id = self.begin_operation("home");
        let acq = self.clone();
        tokio::spawn(async move {
            let r = acq.stage.home(&axes).await.map(|_| ());
            acq.finish_operation(id, r);
        });
        id
    }

    /// Follows the newest captured frame.
    pub fn latest_frame(&self) -> watch::Receiver<Option<Arc<crate::hardware::camera::Frame>>> {
        self.latest.subscribe()
    }

    pub(crate) fn show(&self, frame: &crate::hardware::camera::Frame) {
        if self.latest.receiver_count() > 0 {
            self.latest.send_replace(Some(Arc::new(frame.clone())));
        }
    }

    /// The model's plane of sharp focus at a pose.
    pub fn plane_of_sharp_focus(&self, pose: &Pose) -> Option<PlaneSpec> {
        Imaging::new(&self.lens, pose)
            .ok()?
            .plane_of_sharp_focus()
            .map(|p| p.api_spec())
    }

    /// The axes this rig has.
    pub fn axes(&self) -> Vec<Axis> {
        self.stage.status().axes.iter().map(|a| a.axis).collect()
    }

    /// Stops everything for a shutdown: running sweeps end as interrupted, the stage stops.
    pub async fn shutdown(&self) {
        let senders: Vec<_> = self
            .sweeps
            .lock()
            .map(|s| s.values().cloned().collect())
            .unwrap_or_default();
        for tx in senders {
            let _ = tx.send(Some(StopReason::Shutdown));
        }
        let _ = self.stage.stop().await;
        let tasks: Vec<_> = self
            .sweep_tasks
            .lock()
            .map(|mut t| t.drain(..).collect())
            .unwrap_or_default();
        for t in tasks {
            let _ = tokio::time::timeout(std::time::Duration::from_secs(5), t).await;
        }
    }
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
    }
}
