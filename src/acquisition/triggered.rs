//! Triggered runs: the stage controller pulses the camera's trigger input when each step has
//! settled and starts the next move as soon as the exposure is over (PROTOCOL.md section 5a),
//! so a frame costs its move, its settle and its exposure, and no round trip over the link.
//!
//! Frames are matched to pulses by time ([`matcher`]): the run begins with a clock step (one
//! pulse where the stage stands) whose frame gives the offset between the camera's clock and
//! the device's, told from the sweep's first frame by its gap; a run within seconds of the last
//! one takes the offset that one ended with instead ([`KnownClock`]). Where the plan's gaps would not
//! tell them apart (or the plan has one frame), the clock pulse is a run of its own before the
//! sweep's, paired with the first frame that comes, as before: one round trip and one frame's
//! delivery more. A pulse no frame falls on (a trigger the camera missed, a frame it dropped)
//! fails that frame, which is taken again in software after the run (the manifest's
//! `retaken_frames`); a frame no pulse explains is refused and fails the sweep; neither ever
//! lends its pose to another frame. Order alone would mislabel every frame after the first
//! missed one.

mod matcher;
mod run_state;
mod timing;

use super::event_body::{CameraNews, EventBody};
use super::metrics::Metrics;
use super::storage::{Manifest, TriggerSource};
use super::sweep::{FrameSink, SweepPlan, SweepTrigger};
use super::{lock, Acquisition, StopReason};
use crate::hardware::camera::{CameraError, CameraSettings, Frame, TriggerMode};
use crate::hardware::host_time_ms;
use crate::hardware::stage::{StageError, TriggerTiming};
use crate::optics::Axis;
use matcher::{clock_gap_is_distinct, Matcher};
use run_state::RunState;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use timing::trigger_timing;
use tokio::sync::{mpsc, watch};

/// How long the camera's thread waits for a frame before looking whether it is to stop,
/// while the stage still runs, and once the run is over: the sweep ends only when the thread
/// has put the camera's settings back, so the last wait is on every sweep's time (a 100 ms
/// poll throughout cost each sweep 100 ms, some 5 % of a 20-frame tilt sweep).
const POLL_RUNNING: Duration = Duration::from_millis(100);
const POLL_CLOSING: Duration = Duration::from_millis(5);

/// How long a clock pulse may wait for its frame: the exposure and 2 s. A frame that never
/// comes is a missing cable, not worth waiting for twice.
fn clock_wait(settings: &CameraSettings) -> Duration {
    Duration::from_secs_f64(settings.exposure_us * 1e-6) + Duration::from_secs(2)
}

/// Why no triggered run can be had when the clock pulse's frame never came.
fn no_clock_frame(wait: Duration) -> String {
    format!(
        "the camera exposed nothing within {wait:?} of the stage's pulse (is the trigger cable \
         connected?)"
    )
}

/// Where the clocks' offset comes from.
#[derive(Debug, Clone, Copy)]
enum ClockStep {
    /// The run's first step, a pulse where the stage stands ([`matcher`]).
    InRun,
    /// Known before the run (us, camera clock minus device clock): from a run of one pulse of
    /// its own, or from the last run's last match ([`KnownClock`]).
    Before(f64),
}

/// How long the offset a run ended with serves the next run without a clock step: a camera's
/// and a controller's crystals (some +-50 ppm each) drift apart by up to 100 ppm, 1 ms in
/// 10 s, a third of [`matcher::MATCH_TOLERANCE`]; each match of the next run follows the drift
/// again.
const CLOCK_KEPT: Duration = Duration::from_secs(10);

/// The clocks' offset the last triggered run ended with, kept for the next one: a run whose
/// offset is known needs no clock step (10 ms where the first frame does not move), and a
/// camera that misses its first pulse then fails frame 0 alone. Kept only from a run that went
/// through every step with every pulse paired; forgotten when the device resets (its clock
/// restarts, with a new boot nonce), when the camera fails (it may come back with a clock of
/// its own) and after [`CLOCK_KEPT`]. An offset that is wrong all the same pairs no frame
/// (each is missed or unexplained, taken again or failed), never another pulse's: the
/// pulses of a sweep lie further apart than any drift in [`CLOCK_KEPT`].
#[derive(Debug, Clone, Copy)]
pub(super) struct KnownClock {
    offset_us: f64,
    at: Instant,
    boot_nonce: u32,
}

impl KnownClock {
    /// The offset, if it still serves a run on the device that has `boot_nonce`.
    fn fresh(&self, boot_nonce: Option<u32>) -> Option<f64> {
        (self.at.elapsed() < CLOCK_KEPT && boot_nonce == Some(self.boot_nonce))
            .then_some(self.offset_us)
    }
}

/// How a sweep went.
pub(super) enum Ran {
    /// It ran triggered (or failed trying, when a triggered run was required).
    Done {
        outcome: Result<(), String>,
        stopped: Option<StopReason>,
    },
    /// No triggered run: the caller runs it in software.
    Software,
}

/// How the triggered run ended.
struct RunEnd {
    /// What went wrong beyond missed frames (the run failed, an unexplained exposure, a write).
    problems: Vec<String>,
    /// Frames whose pulse no exposure fell on, in step order.
    missed: Vec<usize>,
    stopped: Option<StopReason>,
    /// The stage went through every step.
    run_ok: bool,
    /// The camera exposed nothing for the run's clock step: why (the run was stopped, no frame
    /// stored, the sweep may go on in software).
    silent: Option<String>,
    /// The clocks' offset at the run's last match.
    offset_us: Option<f64>,
}

/// Frames from the camera's thread, with when they arrived.
type FrameFeed = mpsc::UnboundedReceiver<Result<Frame, CameraError>>;

/// The camera's side of a triggered run: a thread holding the camera in hardware-trigger
/// mode, passing on every frame it exposes until told to stop, then restoring its settings.
struct CameraRun {
    stop: Arc<AtomicBool>,
    /// The stage's run has ended: few frames, if any, are still to come.
    closing: Arc<AtomicBool>,
    thread: Option<tokio::task::JoinHandle<Result<(), CameraError>>>,
}

impl CameraRun {
    /// Arms the camera (hardware trigger, acquisition started) and starts passing frames on.
    async fn start(acq: &Acquisition) -> Result<(CameraRun, FrameFeed), CameraError> {
        let (tx, rx) = mpsc::unbounded_channel();
        let stop = Arc::new(AtomicBool::new(false));
        let closing = Arc::new(AtomicBool::new(false));
        let (armed_tx, armed_rx) = tokio::sync::oneshot::channel();
        let cam = acq.camera.clone();
        let intended = acq.settings_out_of_run();
        let flag = stop.clone();
        let last_frames = closing.clone();
        let thread = tokio::task::spawn_blocking(move || {
            let mut c = cam.lock().unwrap_or_else(|e| e.into_inner());
            // What to put back: the camera's settings, once a run before this one that could
            // not put back its own has had them put back (`out_of_run`).
            let armed = super::camera_state::out_of_run(c.as_mut(), &intended);
            let before: CameraSettings = c.settings();
            let armed = armed
                .and_then(|_| {
                    c.configure(&CameraSettings {
                        trigger: TriggerMode::Hardware,
                        ..before
                    })
                })
                .and_then(|_| c.start());
            let failed = armed.is_err();
            let _ = armed_tx.send(armed);
            if !failed {
                while !flag.load(Ordering::SeqCst) {
                    let poll = match last_frames.load(Ordering::SeqCst) {
                        true => POLL_CLOSING,
                        false => POLL_RUNNING,
                    };
                    match c.next_frame(poll) {
                        Err(CameraError::Timeout(_)) => continue,
                        Err(e @ CameraError::Disconnected(_)) => {
                            let _ = tx.send(Err(e));
                            break;
                        }
                        r => {
                            if tx.send(r).is_err() {
                                break;
                            }
                        }
                    }
                }
            }
            let _ = c.stop();
            c.configure(&before)
        });
        match armed_rx.await {
            Ok(Ok(())) => Ok((
                CameraRun {
                    stop,
                    closing,
                    thread: Some(thread),
                },
                rx,
            )),
            Ok(Err(e)) => {
                let _ = thread.await;
                Err(e)
            }
            Err(_) => Err(CameraError::Backend("the camera thread ended".into())),
        }
    }

    /// The stage's run is over: the camera's thread looks for its stop more often.
    fn closing(&self) {
        self.closing.store(true, Ordering::SeqCst);
    }

    /// No frame is waited for any more: the camera's thread stops the camera and puts its
    /// settings back while the last frames are still being written ([`CameraRun::finish`]
    /// waits for it).
    fn done(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Stops passing frames on and puts the camera's settings back.
    async fn finish(mut self) -> Result<(), CameraError> {
        self.stop.store(true, Ordering::SeqCst);
        match self.thread.take() {
            Some(t) => t
                .await
                .unwrap_or_else(|e| Err(CameraError::Backend(e.to_string()))),
            None => Ok(()),
        }
    }
}

impl Drop for CameraRun {
    /// A sweep task dropped mid-run (a shutdown past its budget) lets the camera go too.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

impl Acquisition {
    /// Runs `plan` as a triggered run when it asks for one (or leaves the choice to the daemon
    /// and both the stage's output and the camera's input are there); otherwise says so, and
    /// the caller runs it in software.
    pub(super) async fn triggered_sweep(
        &self,
        manifest: &mut Manifest,
        plan: &SweepPlan,
        sink: &FrameSink,
        stop: &mut watch::Receiver<Option<StopReason>>,
    ) -> Ran {
        let required = plan.trigger == SweepTrigger::Hardware;
        let software = |manifest: &mut Manifest, why: String| {
            if required {
                Ran::Done {
                    outcome: Err(format!("no triggered run: {why}")),
                    stopped: None,
                }
            } else {
                tracing::info!(sweep = %manifest.id, "software trigger: {why}");
                manifest.triggered_by = Some(TriggerSource::Software);
                Ran::Software
            }
        };
        if plan.trigger == SweepTrigger::Software {
            manifest.triggered_by = Some(TriggerSource::Software);
            return Ran::Software;
        }
        let input = {
            let c = self.camera.lock().unwrap_or_else(|e| e.into_inner());
            c.trigger_input().map(|i| (i, c.settings()))
        };
        let Some((input, settings)) = input else {
            return software(manifest, "the camera has no trigger input".into());
        };
        let (camera, mut frames) = match CameraRun::start(self).await {
            Ok(c) => c,
            Err(e) => return software(manifest, format!("the camera cannot be armed: {e}")),
        };
        let start = self.measured_now();
        let moves = super::bound::frame_moves(
            &start,
            plan.frames.iter().map(|f| f.iter().copied()),
            self.stage.axes(),
        );
        let (timing, gaps_s) =
            trigger_timing(self.run_settle(plan), &input, settings.exposure_us, &moves);
        // The last run's offset, while it holds; else the clock step goes into the run when
        // its gap tells its frame from the sweep's; otherwise the clocks' offset comes first,
        // from a run of one pulse of its own.
        let kept = lock(&self.known_clock).and_then(|k| k.fresh(self.stage.status().boot_nonce));
        let clock = if let Some(offset_us) = kept {
            ClockStep::Before(offset_us)
        } else if clock_gap_is_distinct(&gaps_s) {
            ClockStep::InRun
        } else {
            let asked = Instant::now();
            let offset = self.clock_offset(timing, &settings, &mut frames).await;
            tracing::debug!(sweep = %manifest.id, took = ?asked.elapsed(), "triggered run: the clocks' offset");
            match offset {
                Ok(o) => ClockStep::Before(o),
                Err(why) => {
                    let _ = camera.finish().await;
                    return software(manifest, why);
                }
            }
        };
        // Stored with the first frame's record: a save of its own would delay the run's start.
        manifest.triggered_by = Some(TriggerSource::Hardware);
        let end = self
            .run_frames(
                manifest,
                plan,
                sink,
                (timing, clock, &settings),
                (&camera, &mut frames),
                stop,
            )
            .await;
        if let Some(why) = end.silent {
            // The camera exposed nothing for the clock's pulse: no frame was stored.
            let _ = camera.finish().await;
            return software(manifest, why);
        }
        let whole = end.run_ok && end.stopped.is_none() && end.missed.is_empty();
        *lock(&self.known_clock) = match (whole && end.problems.is_empty(), end.offset_us) {
            (true, Some(offset_us)) => self.stage.status().boot_nonce.map(|n| KnownClock {
                offset_us,
                at: Instant::now(),
                boot_nonce: n,
            }),
            _ => None,
        };
        let mut problems = end.problems;
        if let Err(e) = camera.finish().await {
            problems.push(format!("the camera's settings could not be restored: {e}"));
        }
        // Missed frames are taken again in software once the run is over, unless it was
        // stopped or failed (then they are reported missing).
        if !end.missed.is_empty() {
            tracing::warn!(sweep = %manifest.id, missed = ?end.missed, "triggered run: frames without an exposure");
            if end.stopped.is_none() && end.run_ok && problems.is_empty() {
                if let Err(e) = self.retake(manifest, plan, sink, &end.missed).await {
                    problems.push(e);
                }
            } else {
                for k in &end.missed {
                    problems.push(format!(
                        "frame {k}: no exposure for its trigger pulse (a missed trigger or a \
                         dropped frame)"
                    ));
                }
            }
        }
        let outcome = match problems.is_empty() {
            true => Ok(()),
            false => Err(problems.join("; ")),
        };
        Ran::Done {
            outcome,
            stopped: end.stopped,
        }
    }

    /// The settle of the run's steps: the slowest-settling axis the sweep moves (the device
    /// has one settle for every step).
    fn run_settle(&self, plan: &SweepPlan) -> Duration {
        let used: Vec<Axis> = plan
            .frames
            .iter()
            .flat_map(|f| f.iter().map(|t| t.0))
            .collect();
        let settle_ms = self
            .stage
            .axes()
            .iter()
            .filter(|c| used.contains(&c.axis))
            .map(|c| c.settle_ms)
            .max()
            .unwrap_or(0);
        Duration::from_millis(settle_ms)
    }

    /// Fires one pulse where the stage stands and pairs it with its frame: the camera's clock
    /// minus the device's (us). The error says why a triggered run cannot be had.
    async fn clock_offset(
        &self,
        timing: TriggerTiming,
        settings: &CameraSettings,
        frames: &mut FrameFeed,
    ) -> Result<f64, String> {
        // A frame the camera drops is asked for again (a few times); one that never comes
        // is a missing cable, not worth waiting for twice.
        let mut last = String::new();
        for _ in 0..3 {
            let (tx, mut pulses) = mpsc::unbounded_channel();
            let steps: Vec<Vec<(Axis, f64)>> = vec![Vec::new()];
            self.stage
                .run_triggered(timing, &steps, tx)
                .await
                .map_err(|e| match e {
                    StageError::NoTriggerOutput(why) => {
                        format!("the stage has no trigger output: {why}")
                    }
                    e => format!("the stage's trigger output did not fire: {e}"),
                })?;
            let pulse = pulses
                .recv()
                .await
                .ok_or("the stage reported no pulse for its trigger")?;
            let wait = clock_wait(settings);
            match tokio::time::timeout(wait, frames.recv()).await {
                Ok(Some(Ok(f))) => {
                    return Ok(f.camera_timestamp_ns as f64 / 1e3 - pulse.device_time_us as f64);
                }
                Ok(Some(Err(e))) => last = format!("the camera lost the clock's frame: {e}"),
                _ => return Err(no_clock_frame(wait)),
            }
        }
        Err(last)
    }

    /// The sweep proper: the stage's run (after its clock step, when it has one) and the
    /// camera's frames, paired and stored as they come. Missed pulses fail their frames and
    /// the sweep, after the rest are stored.
    async fn run_frames(
        &self,
        manifest: &mut Manifest,
        plan: &SweepPlan,
        sink: &FrameSink,
        (timing, clock, settings): (TriggerTiming, ClockStep, &CameraSettings),
        (camera, frames): (&CameraRun, &mut FrameFeed),
        stop: &mut watch::Receiver<Option<StopReason>>,
    ) -> RunEnd {
        let (tx, mut pulses) = mpsc::unbounded_channel();
        // Run steps: the clock step's pulse is step 0, frame k's step k + lead.
        let (steps, lead, matcher) = match clock {
            ClockStep::InRun => {
                let mut steps = Vec::with_capacity(plan.frames.len() + 1);
                steps.push(Vec::new());
                steps.extend(plan.frames.iter().cloned());
                (steps, 1, Matcher::with_clock_step())
            }
            ClockStep::Before(o) => (plan.frames.clone(), 0, Matcher::with_offset(o)),
        };
        let run = self.stage.run_triggered(timing, &steps, tx);
        tokio::pin!(run);
        let mut state = RunState::new(
            matcher,
            lead,
            self.measured_now(),
            &timing,
            clock_wait(settings),
        );
        let mut paired = Vec::new();
        loop {
            let done = state.done();
            if !done {
                tokio::select! {
                    r = &mut run, if !state.run_over() => {
                        state.run_ended(r.map(|_| ()));
                        camera.closing();
                        // Every pulse is sent before the run's end.
                        while let Ok(p) = pulses.try_recv() {
                            state.pulse(p);
                        }
                    }
                    Some(p) = pulses.recv() => state.pulse(p),
                    Some(f) = frames.recv() => match f {
                        Ok(f) => {
                            if self.camera_failing.swap(false, Ordering::SeqCst) {
                                self.events.publish(EventBody::Camera(CameraNews::Delivering {
                                    delivering: true,
                                }));
                            }
                            let f = Arc::new(f);
                            self.show(&f);
                            state.frame(f);
                        }
                        Err(e @ CameraError::Disconnected(_)) => {
                            self.camera_failed(&e);
                            state.camera_gone(e.to_string());
                        }
                        Err(e) => {
                            // Taken again after the run (its pulse goes unmatched).
                            Metrics::inc(&self.metrics.frames_retried);
                            self.events.publish(EventBody::Camera(CameraNews::FrameLost {
                                frame_lost: e.to_string(),
                                retrying: true,
                            }));
                        }
                    },
                    r = stop.wait_for(|s| s.is_some()), if !state.stop_taken() => {
                        state.stop_requested(r.ok().and_then(|s| *s));
                    }
                    _ = tokio::time::sleep(Duration::from_millis(50)) => {}
                }
                if state.must_stop_stage(stop) {
                    // The run fails with the stop; the frames already exposed are still stored.
                    let _ = self.stage.stop().await;
                }
            }
            state.pair(done, &mut paired);
            state.take(&mut paired, done, plan, sink);
            // Stored in order, a few writes behind the run at most.
            while let Some(w) = state.next_ready_write() {
                if let Err(e) = self.record(manifest, w).await {
                    state.problem(e);
                }
            }
            if done {
                camera.done();
                break;
            }
        }
        for w in state.close(&manifest.id, manifest.frames.len()) {
            if let Err(e) = self.record(manifest, w).await {
                state.problem(e);
            }
        }
        state.end(manifest.frames.len())
    }

    /// Every axis's measured position now (degrees or mm).
    pub(super) fn measured_now(&self) -> BTreeMap<Axis, f64> {
        self.stage
            .status()
            .axes
            .iter()
            .map(|a| (a.axis, a.measured))
            .collect()
    }

    /// Takes again, in software, the frames a triggered run missed: to the frame's pose,
    /// settled, captured (a dropped frame retried), stored under its own index. Each is one
    /// round trip and one readout, as any software frame.
    async fn retake(
        &self,
        manifest: &mut Manifest,
        plan: &SweepPlan,
        sink: &FrameSink,
        missed: &[usize],
    ) -> Result<(), String> {
        for &k in missed {
            let setpoints = &plan.frames[k];
            let move_started_ms = host_time_ms();
            self.stage
                .move_to(setpoints)
                .await
                .map_err(|e| format!("frame {k}: retaking it, the move failed: {e}"))?;
            let settled_ms = host_time_ms();
            let measured = self.measured_now();
            let frame = self
                .capture()
                .await
                .map_err(|e| format!("frame {k}: retaking it: {e}"))?;
            let write = sink.write(
                k,
                setpoints.iter().copied().collect(),
                measured,
                frame,
                move_started_ms,
                settled_ms,
            );
            self.record(manifest, write).await?;
            manifest.retaken_frames.push(k);
        }
        // The manifest lists frames by index, retaken ones in their place.
        manifest.frames.sort_by_key(|f| f.index);
        self.store
            .save(manifest)
            .map_err(|e| format!("manifest: {e}"))
    }
}
