//! The bookkeeping of one triggered run's loop (`Acquisition::run_frames`): what the stage and
//! the camera have reported so far, when the loop may end, what the pairs the matcher makes
//! mean for the sweep, and how the run ended. The loop itself (the select over the stage's
//! run, its pulses, the camera's frames and a stop, and the calls to the stage, the viewers
//! and the storage) stays with the acquisition, which owns those.

use super::matcher::{Matcher, Paired};
use super::RunEnd;
use crate::acquisition::storage::FrameRecord;
use crate::acquisition::sweep::{FrameSink, SweepPlan};
use crate::acquisition::StopReason;
use crate::hardware::camera::Frame;
use crate::hardware::host_time_ms;
use crate::hardware::stage::{StageError, TriggerFired, TriggerTiming};
use crate::optics::Axis;
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// A frame's write to storage, under way on a blocking thread.
pub(super) type Write = JoinHandle<Result<FrameRecord, String>>;

/// Writes in flight the loop lets run ahead of the storage before it waits on the oldest.
const WRITES_AHEAD: usize = 2;

pub(super) struct RunState {
    matcher: Matcher,
    /// Run steps before the sweep's first frame: 1 with the clock step in the run, else 0.
    lead: usize,
    /// Where every axis stands, updated by each step's report (degrees or mm).
    measured: BTreeMap<Axis, f64>,
    writes: VecDeque<Write>,
    problems: Vec<String>,
    missed: Vec<usize>,
    /// Camera frames that came while the clocks' offset could not be told.
    unlabelled: Vec<u64>,
    stopped: Option<StopReason>,
    run_result: Option<Result<(), StageError>>,
    /// When the step of the next frame began moving (host ms): the previous pulse's pairing.
    last_pulse_ms: u64,
    /// After the run's end, how long the camera may go quiet before the pulses still without
    /// a frame count as missed (a camera may deliver behind the stage).
    tail: Duration,
    /// How long the clock step's pulse may wait for the camera's first frame: one that never
    /// comes is a missing cable (the run is stopped, the sweep may go on in software).
    clock_wait: Duration,
    clock_fired: Option<Instant>,
    /// Why the camera exposed nothing for the clock step, once it is known.
    silent: Option<String>,
    ended_at: Option<Instant>,
    last_frame: Instant,
    stop_sent: bool,
    /// Why the camera stopped delivering, when it did: the run is stopped, the sweep fails.
    camera_gone: Option<String>,
}

impl RunState {
    pub(super) fn new(
        matcher: Matcher,
        lead: usize,
        measured: BTreeMap<Axis, f64>,
        timing: &TriggerTiming,
        clock_wait: Duration,
    ) -> RunState {
        RunState {
            matcher,
            lead,
            measured,
            writes: VecDeque::new(),
            problems: Vec::new(),
            missed: Vec::new(),
            unlabelled: Vec::new(),
            stopped: None,
            run_result: None,
            last_pulse_ms: host_time_ms(),
            tail: timing.dwell + Duration::from_secs(2),
            clock_wait,
            clock_fired: None,
            silent: None,
            ended_at: None,
            last_frame: Instant::now(),
            stop_sent: false,
            camera_gone: None,
        }
    }

    /// Whether the loop is done: the run has ended and every pulse has its frame, or the last
    /// frames are overdue.
    pub(super) fn done(&self) -> bool {
        self.ended_at.is_some_and(|t| {
            // Stopped: the frames already exposed are stored if they come at once; a shutdown
            // waits for none (its budget is the whole daemon's).
            let patience = match self.stopped {
                _ if self.camera_gone.is_some() || self.silent.is_some() => Duration::ZERO,
                Some(StopReason::Shutdown) => Duration::ZERO,
                Some(_) => Duration::from_secs(1).min(self.tail),
                None => self.tail,
            };
            let quiet = match (self.stopped, &self.camera_gone) {
                (None, None) => t.max(self.last_frame).elapsed(),
                _ => t.elapsed(),
            };
            !self.matcher.pulses_pending() || quiet >= patience
        })
    }

    /// Whether the stage's run has ended (the loop stops polling it).
    pub(super) fn run_over(&self) -> bool {
        self.run_result.is_some()
    }

    /// Whether a stop has been taken (the loop stops waiting for one).
    pub(super) fn stop_taken(&self) -> bool {
        self.stopped.is_some()
    }

    /// The stage's run ended with `result`.
    pub(super) fn run_ended(&mut self, result: Result<(), StageError>) {
        self.run_result = Some(result);
        self.ended_at = Some(Instant::now());
    }

    /// A pulse the stage reported. The clock step's, while the run goes on, starts the wait
    /// for the camera's first frame (one drained from the channel at the run's end does not).
    pub(super) fn pulse(&mut self, p: TriggerFired) {
        if self.lead == 1 && p.step == 0 && self.run_result.is_none() {
            self.clock_fired = Some(Instant::now());
        }
        self.matcher.push_pulse(p, host_time_ms());
    }

    pub(super) fn frame(&mut self, f: Arc<Frame>) {
        self.last_frame = Instant::now();
        self.matcher.push_frame(f);
    }

    pub(super) fn camera_gone(&mut self, why: String) {
        self.camera_gone = Some(why);
    }

    pub(super) fn stop_requested(&mut self, reason: Option<StopReason>) {
        self.stopped = reason.or(Some(StopReason::Shutdown));
    }

    /// After each event: the reasons to stop the run, looked at. True once, when the stage is
    /// to be told to stop now (a stop, the camera gone, or silent on the clock step, while the
    /// run goes on; the frames already exposed are still stored).
    pub(super) fn must_stop_stage(&mut self, stop: &watch::Receiver<Option<StopReason>>) -> bool {
        // A stop fails the run it cuts short, and the select may take the run's end first:
        // the stop, sent before the device was told, is the reason.
        if self.run_result.is_some() && self.stopped.is_none() {
            self.stopped = *stop.borrow();
        }
        if self.silent.is_none()
            && self.matcher.no_frame_yet()
            && self
                .clock_fired
                .is_some_and(|t| t.elapsed() >= self.clock_wait)
        {
            self.silent = Some(super::no_clock_frame(self.clock_wait));
        }
        let reason = self.stopped.is_some() || self.camera_gone.is_some() || self.silent.is_some();
        if reason && self.run_result.is_none() && !self.stop_sent {
            self.stop_sent = true;
            return true;
        }
        false
    }

    /// The pulses and frames the matcher can pair now (`done`: all that are left).
    pub(super) fn pair(&mut self, done: bool, out: &mut Vec<Paired>) {
        if done {
            self.matcher.finish(out);
        } else {
            self.matcher.pair(self.run_result.is_some(), out);
        }
    }

    /// What the pairs mean: each step's measured pose noted, each frame with its pulse sent to
    /// storage (`sink`) under its index in `plan`, a missed pulse's frame noted for a retake, an
    /// exposure no pulse explains a problem.
    pub(super) fn take(
        &mut self,
        paired: &mut Vec<Paired>,
        done: bool,
        plan: &SweepPlan,
        sink: &FrameSink,
    ) {
        for p in paired.drain(..) {
            match p {
                Paired::Clock(pulse, at) => {
                    self.note_pose(&pulse);
                    self.last_pulse_ms = at;
                }
                Paired::Frame(pulse, at, frame) => {
                    self.note_pose(&pulse);
                    let Some(k) = pulse.step.checked_sub(self.lead) else {
                        continue;
                    };
                    let setpoints = plan.frames[k].iter().copied().collect();
                    self.writes.push_back(sink.write(
                        k,
                        setpoints,
                        self.measured.clone(),
                        frame,
                        self.last_pulse_ms,
                        at,
                    ));
                    self.last_pulse_ms = at;
                }
                Paired::Missed(pulse) => {
                    self.note_pose(&pulse);
                    // After a stop, the frames not come by the end were not waited for.
                    if !(done && self.stopped.is_some()) {
                        self.missed.extend(pulse.step.checked_sub(self.lead));
                    }
                }
                Paired::Unexplained(f) => self.problems.push(format!(
                    "camera frame {}: an exposure no trigger pulse explains",
                    f.sequence
                )),
                Paired::Unlabelled(f) => self.unlabelled.push(f.sequence),
            }
        }
    }

    fn note_pose(&mut self, pulse: &TriggerFired) {
        for &(axis, v) in &pulse.measured {
            self.measured.insert(axis, v);
        }
    }

    /// The oldest write, to be recorded now: when it has finished, or when more than
    /// [`WRITES_AHEAD`] are in flight (frames are stored in order, a few behind the run).
    pub(super) fn next_ready_write(&mut self) -> Option<Write> {
        if self.writes.len() > WRITES_AHEAD || self.writes.front().is_some_and(|w| w.is_finished())
        {
            self.writes.pop_front()
        } else {
            None
        }
    }

    pub(super) fn problem(&mut self, p: String) {
        self.problems.push(p);
    }

    /// The loop is over: the camera's loss, if it went away, accounted with `stored` frames
    /// in the manifest; the writes still in flight, handed back to be recorded.
    pub(super) fn close(&mut self, sweep: &str, stored: usize) -> VecDeque<Write> {
        if !self.unlabelled.is_empty() {
            tracing::warn!(sweep, camera_frames = ?self.unlabelled, "triggered run: the clock step's frame could not be told; no frame of the run is labelled");
        }
        if let Some(e) = self.camera_gone.take() {
            // No frame comes any more: the run's missing frames are the camera's loss.
            self.missed.clear();
            self.problems.insert(0, format!("frame {stored}: {e}"));
        }
        std::mem::take(&mut self.writes)
    }

    /// How the run ended, with `stored` frames in the manifest once every write is recorded.
    pub(super) fn end(mut self, stored: usize) -> RunEnd {
        let run_ok = matches!(self.run_result, Some(Ok(())));
        if let Some(Err(e)) = &self.run_result {
            if self.stopped.is_none() && self.silent.is_none() && self.problems.is_empty() {
                self.problems.insert(
                    0,
                    format!("the triggered run failed after {stored} frames: {e}"),
                );
            }
        }
        RunEnd {
            problems: self.problems,
            missed: self.missed,
            stopped: self.stopped,
            run_ok,
            silent: self.silent,
            offset_us: self.matcher.offset_us(),
        }
    }
}
