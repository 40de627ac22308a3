//! Stop means stop: the one gate that every command of an operation that moves the rig and
//! every stop pass through.
//!
//! An operation that moves an axis (a move, a homing, an autofocus, a calibration's focal
//! search) is handed a [`Motion`] when it starts, and sends its stage commands through it only.
//! A `Motion` remembers how many stops the gate had counted when its operation began (its
//! epoch). The gate is one lock around that count:
//!
//! - a stop or an emergency stop takes the lock, counts itself, and hands its command to the
//!   stage before letting go;
//! - a `Motion` takes the lock, checks that no stop has been counted since its operation began,
//!   and hands its command to the stage before letting go; else it refuses with the stop's
//!   reason.
//!
//! So the stage's queue has each operation's command either before the stop (which then stops
//! it) or not at all: nothing an operation asks for, however its code is ordered and whatever
//! phase it is in (moving, settling, capturing, computing between moves), can follow a stop.
//! The operations registry ([`super::operations`]) ends the operation itself at the stop and
//! drops its future, so nothing it would have done afterwards (a move back, the next step) is
//! even asked for.
//!
//! "Hands its command to the stage" is the stage future's first poll, which is where every
//! [`Stage`] backend posts its command to its queue (the trait's contract); the rest of the
//! future, the device's answer, is awaited outside the lock.

use super::{lock, StopReason};
use crate::hardware::stage::{MoveReport, Stage, StageError};
use crate::optics::Axis;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use tokio::sync::watch;

/// The count of stops and the reason of the last, behind the lock that commands pass.
pub(crate) struct MotionGate {
    /// Stops counted so far. Held while a command is handed to the stage.
    stops: Mutex<u64>,
    /// The same count and the last stop's reason, for operations waiting to be told.
    news: watch::Sender<(u64, Option<StopReason>)>,
}

impl Default for MotionGate {
    fn default() -> Self {
        MotionGate {
            stops: Mutex::new(0),
            news: watch::channel((0, None)).0,
        }
    }
}

/// A stage command that has been handed to the stage (polled once), with its answer to come.
pub(crate) enum Handed<F: Future> {
    Answered(F::Output),
    Waiting(Pin<Box<F>>),
}

impl<F: Future> Handed<F> {
    /// Polls `command` once, so that it reaches the stage's queue now, in this order. The
    /// waker is a no-op: a future polled again wakes the waker of its latest poll only.
    fn now(command: F) -> Handed<F> {
        let mut command = Box::pin(command);
        let mut cx = Context::from_waker(Waker::noop());
        match command.as_mut().poll(&mut cx) {
            Poll::Ready(out) => Handed::Answered(out),
            Poll::Pending => Handed::Waiting(command),
        }
    }

    /// The command's answer.
    pub(crate) async fn answer(self) -> F::Output {
        match self {
            Handed::Answered(out) => out,
            Handed::Waiting(command) => command.await,
        }
    }
}

impl MotionGate {
    /// Counts a stop for `reason` and hands `command` (the stage's stop, or its emergency
    /// stop) to the stage under the same lock: every operation's command handed before it is
    /// stopped by it, and none is handed after.
    pub(crate) fn stop<F: Future>(
        &self,
        reason: StopReason,
        command: impl FnOnce() -> F,
    ) -> Handed<F> {
        let mut stops = lock(&self.stops);
        *stops += 1;
        self.news.send_replace((*stops, Some(reason)));
        Handed::now(command())
    }

    /// A handle for an operation starting now: its commands pass until the next stop.
    pub(crate) fn motion(self: &Arc<Self>, stage: Arc<dyn Stage>) -> Motion {
        let epoch = *lock(&self.stops);
        Motion {
            stage,
            gate: self.clone(),
            epoch,
        }
    }
}

/// Why an operation's command was not carried out.
#[derive(Debug, Clone, PartialEq)]
pub enum MotionError {
    /// A stop came after the operation began: nothing more of it reaches the stage.
    Stopped(StopReason),
    /// The stage refused or failed the command.
    Stage(StageError),
}

impl std::fmt::Display for MotionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MotionError::Stopped(reason) => write!(f, "stopped ({})", reason.as_str()),
            MotionError::Stage(e) => e.fmt(f),
        }
    }
}

/// What an operation moves the rig through: its commands reach the stage only until the next
/// stop (see the module doc).
#[derive(Clone)]
pub struct Motion {
    stage: Arc<dyn Stage>,
    gate: Arc<MotionGate>,
    /// The gate's count of stops when the operation began.
    epoch: u64,
}

impl Motion {
    /// Hands `command` to the stage if no stop has come since the operation began.
    fn hand<F: Future>(&self, command: impl FnOnce() -> F) -> Result<Handed<F>, StopReason> {
        let stops = lock(&self.gate.stops);
        if *stops != self.epoch {
            return Err(self.gate.news.borrow().1.unwrap_or(StopReason::Stop));
        }
        Ok(Handed::now(command()))
    }

    /// The stop that ended the operation, if one has come since it began.
    pub fn stopped(&self) -> Option<StopReason> {
        let (stops, reason) = *self.gate.news.borrow();
        (stops != self.epoch).then(|| reason.unwrap_or(StopReason::Stop))
    }

    /// Resolves at the first stop after the operation began, with its reason.
    pub async fn until_stopped(&self) -> StopReason {
        let mut rx = self.gate.news.subscribe();
        let epoch = self.epoch;
        let reason = rx
            .wait_for(|(stops, _)| *stops != epoch)
            .await
            .map(|news| news.1.unwrap_or(StopReason::Stop));
        // The gate lives as long as the controller: gone, nothing can move either.
        reason.unwrap_or(StopReason::Shutdown)
    }

    /// Moves the axes to `targets` (degrees or mm), unless a stop came first.
    pub async fn move_to(&self, targets: &[(Axis, f64)]) -> Result<MoveReport, MotionError> {
        let handed = self
            .hand(|| self.stage.move_to(targets))
            .map_err(MotionError::Stopped)?;
        self.answer(handed).await
    }

    /// Homes `axes`, unless a stop came first.
    pub async fn home(&self, axes: &[Axis]) -> Result<MoveReport, MotionError> {
        let handed = self
            .hand(|| self.stage.home(axes))
            .map_err(MotionError::Stopped)?;
        self.answer(handed).await
    }

    /// The stage's answer; a failure after a stop is the stop's (the move it cut short).
    async fn answer<F>(&self, handed: Handed<F>) -> Result<MoveReport, MotionError>
    where
        F: Future<Output = Result<MoveReport, StageError>>,
    {
        handed.answer().await.map_err(|e| match self.stopped() {
            Some(reason) => MotionError::Stopped(reason),
            None => MotionError::Stage(e),
        })
    }
}
