//! Triggered runs in the motion core (PROTOCOL.md section 5a): the steps are streamed to the
//! device's queue ahead of time, at most [`IN_DEVICE`] queued and not yet fired, so no round
//! trip sits between two frames; each `Triggered` event is reported in order; a step whose
//! pulse does not come by its deadline fails the run, and a failed run stops the device so
//! that it does not go on through its queue.
//!
//! Invariants kept here, beside the core's:
//! * A run's axes belong to it from its start to its end, as a move's do; its `MotionDone`
//!   events only update positions (the run ends with its last pulse, not with a settle).
//! * Pulses are reported in step order, each once: a `Triggered` for any step but the next
//!   expected one is a device out of step, and fails the run (a frame is never labelled with
//!   another step's pose).

use super::{MotionCore, Ticket, MOVE_DEADLINE_SLACK};
use crate::hardware::stage::{MoveReport, MoveState, StageError, TriggerTiming};
use firmware_protocol::message::{Event, Request, TriggerConfig, STEP_AXES, STEP_QUEUE};
use std::time::{Duration, Instant};

/// Steps the core keeps queued in the device ahead of the next pulse: half the device's
/// queue, room for the link's retransmissions of the rest.
pub const IN_DEVICE: usize = STEP_QUEUE / 2;

/// A pulse the core reports: the run, the step, and what the device said of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Pulse {
    pub ticket: Ticket,
    pub step: usize,
    pub device_time_us: u64,
    pub pulse: u8,
    /// Axis indices and their measured positions (degrees or mm) when the step stood still.
    pub measured: Vec<(usize, f64)>,
}

/// A triggered run in progress.
pub(super) struct Run {
    steps: Vec<Vec<(usize, f64)>>,
    ids: Vec<u16>,
    /// Steps handed to the link.
    sent: usize,
    /// Steps whose pulse was reported.
    fired: usize,
    timing: TriggerTiming,
    /// The `TriggerSetup` it runs under.
    setup: TriggerConfig,
    /// When the next pulse must have come.
    deadline: Instant,
}

impl MotionCore {
    /// Starts a run: every target checked as a move's would be, the axes taken, the first
    /// steps sent.
    pub(super) fn start_run(
        &mut self,
        ticket: Ticket,
        timing: TriggerTiming,
        steps: Vec<Vec<(usize, f64)>>,
        now: Instant,
    ) -> Result<(), StageError> {
        self.last_motion = now;
        if !self.status.link_up {
            return Err(StageError::LinkDown);
        }
        let mut axes: Vec<usize> = Vec::new();
        for step in &steps {
            for &(i, value) in step {
                self.check_target(i, value)?;
                let c = &self.axes[i].config;
                if c.firmware_axis as usize >= STEP_AXES {
                    return Err(StageError::NoTriggerOutput(format!(
                        "{}: firmware axis {} is beyond a step's {STEP_AXES}",
                        c.axis, c.firmware_axis
                    )));
                }
                if !axes.contains(&i) {
                    axes.push(i);
                }
            }
        }
        let ids = (0..steps.len()).map(|_| self.next_move_id()).collect();
        self.new_op(ticket, axes.clone(), false);
        for &i in &axes {
            // The run's own deadline (per pulse) stands for the axes'.
            self.axes[i].take(ticket, now, None, None);
        }
        let setup = TriggerConfig {
            line: 0,
            polarity: 0,
            pulse_us: micros_u16(timing.pulse),
            settle_us: micros_u32(timing.settle),
            dwell_us: micros_u32(timing.dwell),
        };
        let mut run = Run {
            steps,
            ids,
            sent: 0,
            fired: 0,
            timing,
            setup,
            deadline: now,
        };
        run.deadline = now + self.step_bound(&run, 0);
        self.runs.insert(ticket, run);
        // The device keeps its configuration until the next TriggerSetup or a reset
        // (PROTOCOL.md 5a): the same one again would only take a place in the window.
        if self.trigger_setup != Some(setup) {
            self.trigger_setup = None;
            let axis = axes.first().copied().unwrap_or(0);
            self.send(Request::TriggerSetup(setup), Some(ticket), axis, now);
        }
        self.pump_run(ticket, now);
        Ok(())
    }

    /// How long step `k` may take from the previous pulse (or the run's start) to its own:
    /// twice its slowest axis's profile, the settle and the previous dwell, and the link's
    /// slack.
    fn step_bound(&self, run: &Run, k: usize) -> Duration {
        let Some(step) = run.steps.get(k) else {
            return MOVE_DEADLINE_SLACK;
        };
        let profile = step
            .iter()
            .map(|&(i, value)| {
                let a = &self.axes[i];
                let from = (0..k)
                    .rev()
                    .find_map(|j| run.steps[j].iter().find(|t| t.0 == i).map(|t| t.1))
                    .unwrap_or(a.status.measured);
                let d = (value - from).abs();
                let d = if d.is_finite() {
                    d
                } else {
                    a.config.soft_max - a.config.soft_min
                };
                Duration::from_secs_f64(a.config.move_time_s(d))
            })
            .max()
            .unwrap_or_default();
        let dwell = if k == 0 {
            Duration::ZERO
        } else {
            run.timing.dwell
        };
        2 * (profile + run.timing.settle + dwell) + MOVE_DEADLINE_SLACK
    }

    /// Sends the run's next steps while fewer than [`IN_DEVICE`] wait in the device.
    fn pump_run(&mut self, ticket: Ticket, now: Instant) {
        loop {
            let Some(run) = self.runs.get_mut(&ticket) else {
                return;
            };
            if run.sent >= run.steps.len() || run.sent - run.fired >= IN_DEVICE {
                return;
            }
            let k = run.sent;
            run.sent += 1;
            let mut axes = 0u8;
            let mut targets = [0i32; STEP_AXES];
            let mut first = 0;
            for (n, &(i, value)) in run.steps[k].iter().enumerate() {
                let c = &self.axes[i].config;
                axes |= 1 << c.firmware_axis;
                targets[c.firmware_axis as usize] = c.to_steps(value);
                if n == 0 {
                    first = i;
                }
            }
            let request = Request::QueueStep {
                step: run.ids[k],
                axes,
                targets,
            };
            self.send(request, Some(ticket), first, now);
        }
    }

    /// A `Triggered` event: the next pulse of a run, or a device out of step.
    pub(super) fn triggered(&mut self, ev: Event, now: Instant) {
        let Some((&ticket, run)) = self
            .runs
            .iter()
            .find(|(_, r)| r.ids[r.fired..].contains(&ev.move_id))
        else {
            // A run already ended (stopped, failed): its late pulses say nothing.
            return;
        };
        let k = run.fired;
        if run.ids[k] != ev.move_id {
            let axis = run.steps[k]
                .first()
                .map_or(self.axes[0].config.axis, |t| self.axes[t.0].config.axis);
            self.fail_op(
                ticket,
                StageError::Faulted {
                    axis,
                    reason: format!("the device skipped step {k}'s trigger"),
                },
            );
            return;
        }
        let step = run.steps[k].clone();
        let mut measured = Vec::with_capacity(step.len());
        for &(i, value) in &step {
            let a = &mut self.axes[i];
            a.status.setpoint = value;
            if a.config.firmware_axis == ev.axis {
                a.status.measured = a.config.to_units(ev.position);
            }
            a.status.state = MoveState::Settled;
            a.known_since = Some(now);
            measured.push((i, a.status.measured));
        }
        self.dirty = true;
        self.pulses.push_back(Pulse {
            ticket,
            step: k,
            device_time_us: ev.time_us,
            pulse: ev.code,
            measured,
        });
        let Some(run) = self.runs.get_mut(&ticket) else {
            return;
        };
        run.fired += 1;
        if run.fired == run.steps.len() {
            // Every pulse came: the device took the run's configuration.
            self.trigger_setup = Some(run.setup);
            self.runs.remove(&ticket);
            self.ops.remove(&ticket);
            for a in self.axes.iter_mut().filter(|a| a.op == Some(ticket)) {
                a.release();
            }
            let report = MoveReport {
                axes: self.axes.iter().map(|a| a.status.clone()).collect(),
            };
            self.complete(ticket, Ok(super::Outcome::Motion(report)));
            return;
        }
        let fired = run.fired;
        let bound = {
            let run = &self.runs[&ticket];
            self.step_bound(run, fired)
        };
        if let Some(run) = self.runs.get_mut(&ticket) {
            run.deadline = now + bound;
        }
        self.pump_run(ticket, now);
    }

    /// Whether a device event on axis `i` with `move_id` belongs to a run of that axis.
    pub(super) fn run_owns(&self, i: usize, move_id: u16) -> bool {
        self.axes[i]
            .op
            .and_then(|t| self.runs.get(&t))
            .is_some_and(|r| r.ids.contains(&move_id))
    }

    /// Whether axis `i` belongs to a run.
    pub(super) fn in_run(&self, i: usize) -> bool {
        self.axes[i].op.is_some_and(|t| self.runs.contains_key(&t))
    }

    /// Fails every run whose next pulse is overdue.
    pub(super) fn check_run_deadlines(&mut self, now: Instant) {
        let overdue: Vec<(Ticket, usize, usize)> = self
            .runs
            .iter()
            .filter(|(_, r)| now >= r.deadline)
            .map(|(t, r)| (*t, r.fired, r.steps[r.fired].first().map_or(0, |s| s.0)))
            .collect();
        for (ticket, k, i) in overdue {
            let axis = self.axes[i].config.axis;
            for a in self.axes.iter_mut().filter(|a| a.op == Some(ticket)) {
                a.status.needs_home = true;
                a.status.state = MoveState::Faulted;
            }
            tracing::warn!("triggered run: step {k}'s pulse is overdue");
            self.fail_op(ticket, StageError::Timeout { axis });
        }
    }

    /// A Stop was asked for: every run ends (the device empties its queue on the Stop).
    pub(super) fn stop_runs(&mut self) {
        let runs: Vec<(Ticket, usize)> = self
            .runs
            .iter()
            .map(|(t, r)| (*t, r.steps[r.fired].first().map_or(0, |s| s.0)))
            .collect();
        for (ticket, i) in runs {
            // Not end_run's own Stop: the caller's follows.
            self.runs.remove(&ticket);
            let axis = self.axes[i].config.axis;
            self.fail_op(
                ticket,
                StageError::Faulted {
                    axis,
                    reason: "stopped before the run's last step".into(),
                },
            );
        }
    }

    /// The earliest run deadline.
    pub(super) fn run_deadline(&self) -> Option<Instant> {
        self.runs.values().map(|r| r.deadline).min()
    }

    /// A run ended early: its steps still queued in the device must not run on.
    pub(super) fn end_run(&mut self, ticket: Ticket) {
        if self.runs.remove(&ticket).is_some() && self.status.link_up {
            let _ = self.host.send(Request::Stop {
                axis: firmware_protocol::message::ALL_AXES,
            });
        }
    }
}

fn micros_u32(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

fn micros_u16(d: Duration) -> u16 {
    d.as_micros().clamp(1, u16::MAX as u128) as u16
}
