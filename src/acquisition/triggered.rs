//! Triggered sweeps: the stage controller pulses the camera's trigger input when each step has
//! settled and starts the next move as soon as the exposure is over (PROTOCOL.md section 5a),
//! so a frame costs its move, its settle and its exposure, and no round trip over the link.
//!
//! Matching frames to pulses. The camera stamps each frame with its own clock, the device each
//! pulse with its own: before the sweep one pulse is fired where the stage stands (a step with
//! no axis), and its frame gives the offset between the two clocks. From then on a frame
//! belongs to the pulse its timestamp falls on, within [`MATCH_TOLERANCE`], the offset
//! following each match (a slow drift between the clocks). A pulse no frame falls on (a trigger
//! the camera missed, a frame it dropped) fails that frame, which is taken again in software
//! after the run (the manifest's `retaken_frames`); a frame no pulse explains is refused and
//! fails the sweep; neither ever lends its pose to another frame. Order alone would mislabel
//! every frame after the first missed one.

use super::event_body::{CameraNews, EventBody};
use super::metrics::Metrics;
use super::storage::{FrameRecord, Manifest, TriggerSource};
use super::sweep::{FrameSink, SweepPlan, SweepTrigger};
use super::{Acquisition, StopReason};
use crate::hardware::camera::{CameraError, CameraSettings, Frame, TriggerInput, TriggerMode};
use crate::hardware::host_time_ms;
use crate::hardware::stage::{StageError, TriggerFired, TriggerTiming};
use crate::optics::Axis;
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};

/// How far a frame's exposure start may lie from its pulse, once the clocks' offset is known:
/// the stage's step loop and the camera's timestamping, with room for drift between matches.
pub const MATCH_TOLERANCE: Duration = Duration::from_millis(3);

/// Held after the exposure (or the readout) beyond what the camera needs, against the step
/// loop's jitter: the next move must not start inside the exposure.
const DWELL_MARGIN: Duration = Duration::from_micros(500);

/// The trigger pulse's width.
const PULSE: Duration = Duration::from_micros(100);

/// How long the camera's thread waits for a frame before looking whether it is to stop,
/// while the stage still runs, and once the run is over: the sweep ends only when the thread
/// has put the camera's settings back, so the last wait is on every sweep's time (a 100 ms
/// poll throughout cost each sweep 100 ms, some 5 % of a 20-frame tilt sweep).
const POLL_RUNNING: Duration = Duration::from_millis(100);
const POLL_CLOSING: Duration = Duration::from_millis(5);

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
        let flag = stop.clone();
        let last_frames = closing.clone();
        let thread = tokio::task::spawn_blocking(move || {
            let mut c = cam.lock().unwrap_or_else(|e| e.into_inner());
            let before: CameraSettings = c.settings();
            let armed = c
                .configure(&CameraSettings {
                    trigger: TriggerMode::Hardware,
                    ..before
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

/// The stage's pulses and the camera's frames, paired by time.
struct Matcher {
    /// Camera clock minus device clock (us), from the last match.
    offset_us: f64,
    pulses: VecDeque<(TriggerFired, u64)>,
    frames: VecDeque<Arc<Frame>>,
}

/// What the matcher made of what it holds.
enum Paired {
    Frame(TriggerFired, u64, Arc<Frame>),
    /// A pulse no frame fell on.
    Missed(TriggerFired),
    /// A frame no pulse explains.
    Unexplained(Arc<Frame>),
}

impl Matcher {
    /// Pairs what can be paired now.
    fn pair(&mut self, out: &mut Vec<Paired>) {
        let tol = MATCH_TOLERANCE.as_micros() as f64;
        while let (Some((p, _)), Some(f)) = (self.pulses.front(), self.frames.front()) {
            let camera_us = f.camera_timestamp_ns as f64 / 1e3;
            let d = camera_us - (p.device_time_us as f64 + self.offset_us);
            if d.abs() <= tol {
                self.offset_us = camera_us - p.device_time_us as f64;
                let (p, at) = self.pulses.pop_front().expect("a pulse");
                let f = self.frames.pop_front().expect("a frame");
                out.push(Paired::Frame(p, at, f));
            } else if d > tol {
                let (p, _) = self.pulses.pop_front().expect("a pulse");
                out.push(Paired::Missed(p));
            } else {
                let f = self.frames.pop_front().expect("a frame");
                out.push(Paired::Unexplained(f));
            }
        }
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
        let timing = self.trigger_timing(plan, &input, &settings);
        let (camera, mut frames) = match CameraRun::start(self).await {
            Ok(c) => c,
            Err(e) => return software(manifest, format!("the camera cannot be armed: {e}")),
        };
        // The clocks' offset, from one pulse where the stage stands.
        let asked = Instant::now();
        let offset = self.clock_offset(timing, &settings, &mut frames).await;
        tracing::debug!(sweep = %manifest.id, took = ?asked.elapsed(), "triggered run: the clocks' offset");
        let offset_us = match offset {
            Ok(o) => o,
            Err(why) => {
                let _ = camera.finish().await;
                return software(manifest, why);
            }
        };
        manifest.triggered_by = Some(TriggerSource::Hardware);
        let _ = self.store.save(manifest);
        let end = self
            .run_frames(
                manifest,
                plan,
                sink,
                timing,
                offset_us,
                (&camera, &mut frames),
                stop,
            )
            .await;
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

    /// The device holds each step's axes still for the slowest axis's settle time, then holds
    /// the pose through the exposure, and through the readout too on a rolling shutter.
    fn trigger_timing(
        &self,
        plan: &SweepPlan,
        input: &TriggerInput,
        settings: &CameraSettings,
    ) -> TriggerTiming {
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
        let hold_us = settings.exposure_us
            + if input.global_shutter {
                0.0
            } else {
                input.readout_us
            };
        TriggerTiming {
            settle: Duration::from_millis(settle_ms),
            dwell: Duration::from_secs_f64(hold_us * 1e-6) + DWELL_MARGIN,
            pulse: PULSE,
        }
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
            let wait =
                Duration::from_secs_f64(settings.exposure_us * 1e-6) + Duration::from_secs(2);
            match tokio::time::timeout(wait, frames.recv()).await {
                Ok(Some(Ok(f))) => {
                    return Ok(f.camera_timestamp_ns as f64 / 1e3 - pulse.device_time_us as f64);
                }
                Ok(Some(Err(e))) => last = format!("the camera lost the clock's frame: {e}"),
                _ => {
                    return Err(format!(
                        "the camera exposed nothing within {wait:?} of the stage's pulse (is \
                         the trigger cable connected?)"
                    ))
                }
            }
        }
        Err(last)
    }

    /// The sweep proper: the stage's run and the camera's frames, paired and stored as they
    /// come. Missed pulses fail their frames and the sweep, after the rest are stored.
    #[allow(clippy::too_many_arguments)]
    async fn run_frames(
        &self,
        manifest: &mut Manifest,
        plan: &SweepPlan,
        sink: &FrameSink,
        timing: TriggerTiming,
        offset_us: f64,
        (camera, frames): (&CameraRun, &mut FrameFeed),
        stop: &mut watch::Receiver<Option<StopReason>>,
    ) -> RunEnd {
        let (tx, mut pulses) = mpsc::unbounded_channel();
        let run = self.stage.run_triggered(timing, &plan.frames, tx);
        tokio::pin!(run);
        let mut matcher = Matcher {
            offset_us,
            pulses: VecDeque::new(),
            frames: VecDeque::new(),
        };
        // Where every axis stands, updated by each step's report.
        let mut measured = self.measured_now();
        let mut writes: VecDeque<tokio::task::JoinHandle<Result<FrameRecord, String>>> =
            VecDeque::new();
        let mut problems: Vec<String> = Vec::new();
        let mut missed: Vec<usize> = Vec::new();
        let mut stopped = None;
        let mut run_result: Option<Result<(), StageError>> = None;
        let mut last_pulse_ms = host_time_ms();
        // After the run's end, how long the camera may go quiet before the pulses still
        // without a frame count as missed (a camera may deliver behind the stage).
        let tail = timing.dwell + Duration::from_secs(2);
        let mut ended_at: Option<Instant> = None;
        let mut last_frame = Instant::now();
        let mut paired = Vec::new();
        let mut stop_sent = false;
        // Why the camera stopped delivering, when it did: the run is stopped, the sweep fails.
        let mut camera_gone: Option<String> = None;
        loop {
            // Done when the run has ended and every pulse has its frame, or the last frames
            // are overdue.
            if let Some(t) = ended_at {
                // Stopped: the frames already exposed are stored if they come at once; a
                // shutdown waits for none (its budget is the whole daemon's).
                let patience = match stopped {
                    _ if camera_gone.is_some() => Duration::ZERO,
                    Some(StopReason::Shutdown) => Duration::ZERO,
                    Some(_) => Duration::from_secs(1).min(tail),
                    None => tail,
                };
                let quiet = match (stopped, &camera_gone) {
                    (None, None) => t.max(last_frame).elapsed(),
                    _ => t.elapsed(),
                };
                if matcher.pulses.is_empty() || quiet >= patience {
                    break;
                }
            }
            tokio::select! {
                r = &mut run, if run_result.is_none() => {
                    run_result = Some(r.map(|_| ()));
                    ended_at = Some(Instant::now());
                    camera.closing();
                    // Every pulse is sent before the run's end.
                    while let Ok(p) = pulses.try_recv() {
                        matcher.pulses.push_back((p, host_time_ms()));
                    }
                }
                Some(p) = pulses.recv() => {
                    let at = host_time_ms();
                    matcher.pulses.push_back((p, at));
                }
                Some(f) = frames.recv() => match f {
                    Ok(f) => {
                        last_frame = Instant::now();
                        if self.camera_failing.swap(false, Ordering::SeqCst) {
                            self.events.publish(EventBody::Camera(CameraNews::Delivering {
                                delivering: true,
                            }));
                        }
                        let f = Arc::new(f);
                        self.show(&f);
                        matcher.frames.push_back(f);
                    }
                    Err(e @ CameraError::Disconnected(_)) => {
                        if !self.camera_failing.swap(true, Ordering::SeqCst) {
                            self.events.publish(EventBody::Camera(CameraNews::Failing {
                                delivering: false,
                                error: e.to_string(),
                            }));
                        }
                        camera_gone = Some(e.to_string());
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
                r = stop.wait_for(|s| s.is_some()), if stopped.is_none() => {
                    stopped = r.ok().and_then(|s| *s).or(Some(StopReason::Shutdown));
                }
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
            if (stopped.is_some() || camera_gone.is_some()) && run_result.is_none() && !stop_sent {
                // The run fails with the stop; the frames already exposed are still stored.
                stop_sent = true;
                let _ = self.stage.stop().await;
            }
            matcher.pair(&mut paired);
            for p in paired.drain(..) {
                match p {
                    Paired::Frame(pulse, at, frame) => {
                        for &(axis, v) in &pulse.measured {
                            measured.insert(axis, v);
                        }
                        let setpoints = plan.frames[pulse.step].iter().copied().collect();
                        writes.push_back(sink.write(
                            pulse.step,
                            setpoints,
                            measured.clone(),
                            frame,
                            last_pulse_ms,
                            at,
                        ));
                        last_pulse_ms = at;
                    }
                    Paired::Missed(pulse) => {
                        for &(axis, v) in &pulse.measured {
                            measured.insert(axis, v);
                        }
                        missed.push(pulse.step);
                    }
                    Paired::Unexplained(f) => problems.push(format!(
                        "camera frame {}: an exposure no trigger pulse explains",
                        f.sequence
                    )),
                }
            }
            // Stored in order, a few writes behind the run at most.
            while writes.len() > 2 || writes.front().is_some_and(|w| w.is_finished()) {
                let Some(w) = writes.pop_front() else { break };
                if let Err(e) = self.record(manifest, w).await {
                    problems.push(e);
                }
            }
        }
        // Pulses no frame came for, by the end (after a stop, frames not waited for).
        for (p, _) in matcher.pulses.drain(..) {
            if stopped.is_none() {
                missed.push(p.step);
            }
        }
        if let Some(e) = camera_gone {
            // No frame comes any more: the run's missing frames are the camera's loss.
            missed.clear();
            let k = manifest.frames.len();
            problems.insert(0, format!("frame {k}: {e}"));
        }
        for f in matcher.frames.drain(..) {
            problems.push(format!(
                "camera frame {}: an exposure no trigger pulse explains",
                f.sequence
            ));
        }
        for w in writes {
            if let Err(e) = self.record(manifest, w).await {
                problems.push(e);
            }
        }
        let run_ok = matches!(run_result, Some(Ok(())));
        if let Some(Err(e)) = run_result {
            if stopped.is_none() && problems.is_empty() {
                let k = manifest.frames.len();
                problems.insert(0, format!("the triggered run failed after {k} frames: {e}"));
            }
        }
        RunEnd {
            problems,
            missed,
            stopped,
            run_ok,
        }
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
