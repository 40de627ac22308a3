//! The controller's operations: what `POST /v1/stage/move`, `/home`, an autofocus, a
//! calibration's solve and focal search and a sweep's products run as, a registry of the last
//! [`OPERATIONS_KEPT`] (`GET /v1/operations/{id}`), and their events.
//!
//! Every operation that moves the rig runs here, in [`Acquisition::start_motion`], under two
//! rules kept in this one place rather than in each operation:
//!
//! - **Exclusivity**, declared per kind ([`OperationKind::moves`],
//!   [`OperationKind::owns_motion`]) and checked under the sweeps lock, which every start of
//!   motion takes: nothing moves under a sweep or under an operation that owns the motion (an
//!   autofocus, a focal search), and those start only on a rig nothing else moves; the refusal
//!   names the owner.
//! - **Stop means stop**: a stop or an emergency stop ends every motion operation at once,
//!   whatever phase it is in. The stop records it `stopped` (with `stopped_by`) before it
//!   answers, the operation's future is dropped at its next poll, and the commands it would
//!   still send are refused by the motion gate ([`super::motion_gate`]), so nothing it would
//!   have done after the stop (a move back, its next step) is done.

use super::event_body::EventBody;
use super::motion_gate::{Motion, MotionError};
use super::{lock, stage_error_kind, Acquisition, MotionBusy, StopReason};
use serde::{Deserialize, Serialize};
use std::sync::atomic::Ordering;

/// What an operation does: a move or a homing, or a calibration session's solve (which moves
/// nothing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OperationKind {
    Move,
    Home,
    Calibrate,
    /// A calibration view at best focus: a focal sweep over the board, then the view.
    Focus,
    /// Focus by the image (`POST /v1/autofocus`): a focus search along one axis, then a move
    /// to its peak.
    Autofocus,
    /// A sweep's products (`acquisition::products`), asked for as its composite.
    Composite,
    /// A sweep's products, asked for as its depth.
    Depth,
}

impl OperationKind {
    /// It moves an axis: a stop ends it, and a sweep waits for it.
    pub fn moves(self) -> bool {
        !matches!(
            self,
            OperationKind::Calibrate | OperationKind::Composite | OperationKind::Depth
        )
    }

    /// It owns the motion while it runs, as a sweep does: its steps assume that only it moves
    /// the rig, so no other motion starts beside it, and it starts only when nothing moves.
    pub fn owns_motion(self) -> bool {
        matches!(self, OperationKind::Autofocus | OperationKind::Focus)
    }

    /// Its name in messages.
    pub fn describe(self) -> &'static str {
        match self {
            OperationKind::Move => "a move",
            OperationKind::Home => "a homing",
            OperationKind::Calibrate => "a calibration solve",
            OperationKind::Focus => "a calibration focal search",
            OperationKind::Autofocus => "an autofocus",
            OperationKind::Composite => "a composite",
            OperationKind::Depth => "a depth map",
        }
    }
}

/// Where an operation is: running, then succeeded, failed (with the error), or stopped (by a
/// stop, an emergency stop or the daemon's shutdown, named in `stopped_by`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OperationState {
    Running,
    Succeeded,
    Failed,
    Stopped,
}

/// A long operation and how it ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Operation {
    pub id: u64,
    pub kind: OperationKind,
    pub state: OperationState,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The error's kind when it failed ("needs_home", "link_down", ...), "stopped" when a stop
    /// ended it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_kind: Option<String>,
    /// What ended it when it was stopped: `stop`, `emergency_stop` or `shutdown`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped_by: Option<StopReason>,
}

/// Operations kept for `GET /v1/operations/{id}`.
pub(super) const OPERATIONS_KEPT: usize = 1000;

impl Acquisition {
    pub(super) fn begin_operation(&self, kind: OperationKind) -> u64 {
        let id = self.next_op.fetch_add(1, Ordering::SeqCst);
        let mut ops = lock(&self.ops);
        while ops.len() >= OPERATIONS_KEPT {
            let Some(oldest) = ops.keys().next().copied() else {
                break;
            };
            ops.remove(&oldest);
        }
        let op = Operation {
            id,
            kind,
            state: OperationState::Running,
            error: None,
            error_kind: None,
            stopped_by: None,
        };
        ops.insert(id, op.clone());
        drop(ops);
        self.events.publish(EventBody::Operation(op));
        id
    }

    /// Starts an operation that moves nothing (a calibration's solve): `job` runs off the
    /// async workers, and its error (a message and a kind) is the operation's.
    pub fn start_job(
        &self,
        kind: OperationKind,
        job: impl FnOnce() -> Result<(), (String, String)> + Send + 'static,
    ) -> u64 {
        let id = self.begin_operation(kind);
        let acq = self.clone();
        tokio::spawn(async move {
            let r = tokio::task::spawn_blocking(job)
                .await
                .unwrap_or_else(|e| Err((format!("the job panicked: {e}"), "internal".into())));
            acq.end_operation(id, r);
        });
        id
    }

    /// Starts an operation that moves the rig: `job` gets the controller and the [`Motion`]
    /// its commands must go through, and its error (a message and a kind) is the operation's.
    /// Refused, naming the owner, while a sweep runs or the kinds cannot run together
    /// ([`OperationKind::owns_motion`]). A stop ends it (see the module doc).
    pub fn start_motion<F, Fut>(&self, kind: OperationKind, job: F) -> Result<u64, MotionBusy>
    where
        F: FnOnce(Acquisition, Motion) -> Fut + Send + 'static,
        Fut: std::future::Future<Output = Result<(), (String, String)>> + Send + 'static,
    {
        // Under the sweeps lock, which every start of motion takes: two cannot both find the
        // rig free.
        let running = lock(&self.sweeps);
        if let Some(id) = running.keys().next() {
            return Err(MotionBusy::Sweep(id.clone()));
        }
        if let Some(owner) = self.conflicting_operation(kind) {
            return Err(owner);
        }
        let motion = self.gate.motion(self.stage.clone());
        let id = self.begin_operation(kind);
        drop(running);
        let acq = self.clone();
        tokio::spawn(async move {
            let until_stopped = motion.until_stopped();
            let job = job(acq.clone(), motion.clone());
            // Biased: a stop that has come is seen before the job is polled again.
            let r = tokio::select! {
                biased;
                reason = until_stopped => Err(reason),
                r = job => Ok(r),
            };
            // A job that failed after a stop failed because of it.
            match r.map(|r| (r.is_err(), r)) {
                Err(reason) => acq.stop_operation(id, reason),
                Ok((true, r)) => match motion.stopped() {
                    Some(reason) => acq.stop_operation(id, reason),
                    None => acq.end_operation(id, r),
                },
                Ok((false, r)) => acq.end_operation(id, r),
            }
        });
        Ok(id)
    }

    /// A move or a homing through the motion gate, as an operation.
    pub(super) fn start_stage_command<F, Fut>(
        &self,
        kind: OperationKind,
        command: F,
    ) -> Result<u64, MotionBusy>
    where
        F: FnOnce(Motion) -> Fut + Send + 'static,
        Fut: std::future::Future<Output = Result<(), MotionError>> + Send + 'static,
    {
        self.start_motion(kind, move |_, motion| async move {
            command(motion).await.map_err(|e| {
                let kind = match &e {
                    MotionError::Stage(s) => stage_error_kind(s),
                    MotionError::Stopped(_) => "stopped",
                };
                (e.to_string(), kind.to_string())
            })
        })
    }

    /// The running operation that `kind` may not run beside, as the refusal names it: an
    /// operation that owns the motion refuses all motion, and is refused while anything moves.
    fn conflicting_operation(&self, kind: OperationKind) -> Option<MotionBusy> {
        if !kind.moves() {
            return None;
        }
        self.running_motion(|o| o.owns_motion() || kind.owns_motion())
            .into_iter()
            .next()
    }

    /// The running operations that move the rig and whose kind `which` picks, oldest first.
    pub(super) fn running_motion(&self, which: impl Fn(OperationKind) -> bool) -> Vec<MotionBusy> {
        lock(&self.ops)
            .values()
            .filter(|o| o.state == OperationState::Running && o.kind.moves() && which(o.kind))
            .map(|o| MotionBusy::Operation {
                id: o.id,
                kind: o.kind,
            })
            .collect()
    }

    /// Ends every running operation that moves the rig as stopped by `reason` (the stop has
    /// been handed to the stage): what `GET /v1/operations/{id}` says once the stop has
    /// answered. Their jobs are dropped at their next poll.
    pub(super) fn stop_operations(&self, reason: StopReason) {
        for op in self.running_motion(|_| true) {
            if let MotionBusy::Operation { id, .. } = op {
                self.stop_operation(id, reason);
            }
        }
    }

    /// Ends a running operation as stopped by `reason`.
    fn stop_operation(&self, id: u64, reason: StopReason) {
        self.settle_operation(id, |op| {
            op.state = OperationState::Stopped;
            op.error = Some(format!("stopped by {}", stop_route(reason)));
            op.error_kind = Some("stopped".into());
            op.stopped_by = Some(reason);
        });
    }

    pub(super) fn end_operation(&self, id: u64, result: Result<(), (String, String)>) {
        self.settle_operation(id, |op| match result {
            Ok(()) => op.state = OperationState::Succeeded,
            Err((error, kind)) => {
                op.state = OperationState::Failed;
                op.error = Some(error);
                op.error_kind = Some(kind);
            }
        });
    }

    /// Gives a running operation its end, once: an operation a stop has ended stays stopped
    /// whatever its job returns afterwards.
    fn settle_operation(&self, id: u64, end: impl FnOnce(&mut Operation)) {
        let mut ops = lock(&self.ops);
        let Some(op) = ops.get_mut(&id) else {
            return;
        };
        if op.state != OperationState::Running {
            return;
        }
        end(op);
        let event = EventBody::Operation(op.clone());
        drop(ops);
        self.events.publish(event);
    }

    pub fn operation(&self, id: u64) -> Option<Operation> {
        lock(&self.ops).get(&id).cloned()
    }

    pub fn running_operations(&self) -> usize {
        let moves = lock(&self.ops)
            .values()
            .filter(|o| o.state == OperationState::Running)
            .count();
        moves + self.running_sweeps().len()
    }
}

/// The request behind a stop, for messages.
fn stop_route(reason: StopReason) -> &'static str {
    match reason {
        StopReason::Stop => "POST /v1/stage/stop",
        StopReason::EmergencyStop => "POST /v1/stage/emergency-stop",
        StopReason::Shutdown => "the daemon's shutdown",
        StopReason::Cancel => "a cancel",
    }
}
