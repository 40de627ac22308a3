//! The controller's operations: what `POST /v1/stage/move`, `/home`, a calibration's solve, a
//! focus search and a sweep's products run as, a registry of the last [`OPERATIONS_KEPT`]
//! (`GET /v1/operations/{id}`), and their events. A motion job is refused while a sweep or
//! another motion runs: checked under the sweeps lock, which every start of motion takes.

use super::event_body::EventBody;
use super::{lock, stage_error_kind, Acquisition, MotionBusy};
use crate::hardware::stage::StageError;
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
    /// A move, a homing or a focal search: a sweep waits for it.
    pub fn moves(self) -> bool {
        !matches!(
            self,
            OperationKind::Calibrate | OperationKind::Composite | OperationKind::Depth
        )
    }
}

/// Where an operation is: running, then succeeded or failed (with the error).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OperationState {
    Running,
    Succeeded,
    Failed,
}

/// A long operation (move or homing) and how it ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Operation {
    pub id: u64,
    pub kind: OperationKind,
    pub state: OperationState,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The stage error's kind when it failed ("needs_home", "link_down", ...).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_kind: Option<String>,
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
        };
        ops.insert(id, op.clone());
        drop(ops);
        self.events.publish(EventBody::Operation(op));
        id
    }

    pub(super) fn finish_operation(&self, id: u64, result: Result<(), StageError>) {
        self.end_operation(
            id,
            result.map_err(|e| (e.to_string(), stage_error_kind(&e).to_string())),
        );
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

    /// Starts an operation that moves the rig by steps of its own (a focal search): refused
    /// while a sweep runs, as a move is, and while a move, homing or another such job runs;
    /// `job` gets the controller and its error (a message
    /// and a kind) is the operation's.
    pub fn start_motion_job<F, Fut>(&self, kind: OperationKind, job: F) -> Result<u64, MotionBusy>
    where
        F: FnOnce(Acquisition) -> Fut + Send + 'static,
        Fut: std::future::Future<Output = Result<(), (String, String)>> + Send + 'static,
    {
        // Under the sweeps lock, which every motion job also takes: two cannot both find the
        // rig free.
        let running = lock(&self.sweeps);
        if let Some(id) = running.keys().next() {
            return Err(MotionBusy::Sweep(id.clone()));
        }
        if let Some(op) = self.running_operation() {
            return Err(MotionBusy::Operation(op));
        }
        let id = self.begin_operation(kind);
        drop(running);
        let acq = self.clone();
        tokio::spawn(async move {
            let r = job(acq.clone()).await;
            acq.end_operation(id, r);
        });
        Ok(id)
    }

    pub(super) fn end_operation(&self, id: u64, result: Result<(), (String, String)>) {
        let mut ops = lock(&self.ops);
        let Some(op) = ops.get_mut(&id) else {
            return;
        };
        match result {
            Ok(()) => op.state = OperationState::Succeeded,
            Err((error, kind)) => {
                op.state = OperationState::Failed;
                op.error = Some(error);
                op.error_kind = Some(kind);
            }
        }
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
