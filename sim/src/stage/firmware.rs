//! The simulated stage firmware: the axes behind the protocol's [`Firmware`] trait.

use super::axis::{AxisEvent, AxisSpec, StepperAxis};
use super::trigger::{RunnerAction, Step, TriggerOutput};
use firmware_protocol::device::{EventSink, Firmware};
use firmware_protocol::message::{
    axis_kind, fault, flag, DeviceMessage, EventKind, Request, Status, ALL_AXES, NO_AXIS,
    STEP_AXES, STEP_QUEUE,
};

/// An event the firmware raises: kind, axis, move id, position, code, and the device time it
/// happened at (us since boot; on the wire for `Triggered` only).
pub type Raised = (EventKind, u8, u16, i32, u8, u64);

/// The trigger lines the simulated controller has (line 0).
pub const TRIGGER_LINES: u8 = 1;

/// A pulse the trigger output fired: the device time of its edge and the step it fired for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    pub time_us: u64,
    pub step: u16,
    /// The pulse's number since the last TriggerSetup.
    pub pulse: u32,
}

/// Firmware version the simulator reports.
pub const FIRMWARE_VERSION: [u8; 3] = [0, 1, 0];

/// The default rig: lens tilt and swing, sensor tilt and swing (400 steps per degree, +-20 deg),
/// and the sensor translation (1000 steps per mm, 0 to 60 mm from its home switch).
pub fn default_axes() -> Vec<AxisSpec> {
    let rotary = |name| AxisSpec {
        name,
        kind: axis_kind::ROTARY,
        steps_per_unit: 400.0,
        min_steps: -8000,
        max_steps: 8000,
        max_velocity: 8000.0,
        max_accel: 40000.0,
        home_velocity: 4000.0,
        backlash: 0.0,
    };
    vec![
        rotary("lens_tilt"),
        rotary("lens_swing"),
        rotary("sensor_tilt"),
        rotary("sensor_swing"),
        AxisSpec {
            name: "sensor_distance",
            kind: axis_kind::LINEAR,
            steps_per_unit: 1000.0,
            min_steps: 0,
            max_steps: 60000,
            max_velocity: 20000.0,
            max_accel: 100000.0,
            home_velocity: 10000.0,
            backlash: 0.0,
        },
    ]
}

#[derive(Debug, Clone)]
pub struct SimFirmware {
    pub axes: Vec<StepperAxis>,
    pub faults: u8,
    /// Moves started, per axis: what tests count to prove exactly-once execution.
    pub moves_started: Vec<u64>,
    /// The trigger output and its queue of steps.
    pub trigger: TriggerOutput,
    /// Pulses fired and not yet taken by whoever listens on the line (the simulated camera).
    pub edges: Vec<Edge>,
    /// The axes' physical positions (device time in us, steps) at each sub-step in which an
    /// axis began or ended moving, and at the sub-step after: taken by whoever keeps the
    /// stage's history. A history sampled once a loop turn (about 1 ms, much more when the
    /// machine is loaded) would otherwise date a stop, a settle and a pulse that all fall
    /// inside one turn at the turn's ends, and see an exposure that began at rest start on
    /// the moving position before it.
    pub breakpoints: Vec<(u64, Vec<f64>)>,
    /// Whether each axis was moving at the end of the last sub-step.
    moving: Vec<bool>,
    /// Per axis, the device time (us) of the last sub-step in which it physically moved
    /// (`NEG_INFINITY`: not since boot): a trigger step settles from it.
    last_motion_us: Vec<f64>,
    /// The last sub-step began or ended a motion: the next one is noted too, so a start is
    /// seen one sub-step (0.2 ms) after it at the latest.
    after_change: bool,
}

impl SimFirmware {
    /// Axes at the given physical positions (steps), none homed.
    pub fn new(specs: &[AxisSpec], physical: &[f64]) -> SimFirmware {
        SimFirmware {
            axes: specs
                .iter()
                .zip(physical.iter().chain(std::iter::repeat(&0.0)))
                .map(|(s, p)| StepperAxis::new(*s, *p))
                .collect(),
            faults: 0,
            moves_started: vec![0; specs.len()],
            trigger: TriggerOutput::default(),
            edges: Vec::new(),
            breakpoints: Vec::new(),
            moving: vec![false; specs.len()],
            last_motion_us: vec![f64::NEG_INFINITY; specs.len()],
            after_change: false,
        }
    }

    /// Advances every axis by `dt` seconds up to device time `end_us`, in steps of at most
    /// 0.2 ms so that switches and targets are not jumped over, and the trigger queue with
    /// them; returns the protocol events to raise.
    pub fn tick(&mut self, dt: f64, end_us: u64) -> Vec<Raised> {
        let mut out = Vec::new();
        let steps = (dt / 2e-4).ceil().max(1.0) as usize;
        let steps = steps.min(100_000);
        let sub = dt / steps as f64;
        for k in 0..steps {
            let now_us = end_us as f64 - dt * 1e6 + (k + 1) as f64 * sub * 1e6;
            self.tick_once(sub, now_us.max(0.0), &mut out);
        }
        out
    }

    fn tick_once(&mut self, dt: f64, now_us: f64, out: &mut Vec<Raised>) {
        let t = now_us as u64;
        let mut faulted = false;
        for (i, a) in self.axes.iter_mut().enumerate() {
            let axis = i as u8;
            let before = a.physical();
            let event = a.tick(dt);
            if a.physical() != before {
                self.last_motion_us[i] = now_us;
            }
            match event {
                Some(AxisEvent::Done { move_id, position }) => {
                    out.push((EventKind::MotionDone, axis, move_id, position, 0, t))
                }
                Some(AxisEvent::Stopped { move_id, position }) => {
                    out.push((EventKind::Stopped, axis, move_id, position, 0, t))
                }
                Some(AxisEvent::Homed { move_id }) => {
                    out.push((EventKind::HomingDone, axis, move_id, 0, 0, t))
                }
                Some(AxisEvent::LimitHit { move_id, position }) => {
                    self.faults |= fault::LIMIT;
                    faulted = true;
                    out.push((
                        EventKind::LimitHit,
                        axis,
                        move_id,
                        position,
                        fault::LIMIT,
                        t,
                    ));
                }
                Some(AxisEvent::Stalled { move_id, position }) => {
                    self.faults |= fault::STALL;
                    faulted = true;
                    out.push((EventKind::Fault, axis, move_id, position, fault::STALL, t));
                }
                None => {}
            }
        }
        if faulted || self.faults != 0 {
            self.trigger.abort();
        } else {
            self.run_trigger(now_us, out);
        }
        self.note_breakpoint(t);
    }

    /// Notes the positions at device time `t` if an axis began or ended moving in this
    /// sub-step or the one before (see [`SimFirmware::breakpoints`]).
    fn note_breakpoint(&mut self, t: u64) {
        let mut changed = false;
        for (a, was) in self.axes.iter().zip(self.moving.iter_mut()) {
            changed |= a.is_moving() != *was;
            *was = a.is_moving();
        }
        if changed || self.after_change {
            self.breakpoints
                .push((t, self.axes.iter().map(|a| a.physical()).collect()));
        }
        self.after_change = changed;
    }

    /// One turn of the trigger queue at `now_us`: start the next step, or pulse the line.
    fn run_trigger(&mut self, now_us: f64, out: &mut Vec<Raised>) {
        // Two turns: a step that fires may let the next one start in the same tick.
        for _ in 0..2 {
            let (axes, last_motion) = (&self.axes, &self.last_motion_us);
            // Since when every axis of the step has stood still (None while one moves).
            let still_since = |s: &Step| {
                s.targets
                    .iter()
                    .try_fold(f64::NEG_INFINITY, |since, &(a, _)| {
                        let x = axes.get(a as usize)?;
                        (!x.is_moving()).then(|| since.max(last_motion[a as usize]))
                    })
            };
            match self.trigger.poll(now_us, still_since) {
                Some(RunnerAction::Start(step)) => {
                    for &(axis, target) in &step.targets {
                        if let Some(a) = self.axes.get_mut(axis as usize) {
                            a.start_move(step.id, target as f64);
                            self.moves_started[axis as usize] += 1;
                        }
                    }
                }
                Some(RunnerAction::Fire(step)) => {
                    let t = now_us as u64;
                    let (axis, position) = match step.targets.first() {
                        Some(&(a, _)) => (
                            a,
                            self.axes
                                .get(a as usize)
                                .map_or(0, |x| x.measured().round() as i32),
                        ),
                        None => (NO_AXIS, 0),
                    };
                    let pulse = self.trigger.pulses;
                    self.edges.push(Edge {
                        time_us: t,
                        step: step.id,
                        pulse,
                    });
                    out.push((
                        EventKind::Triggered,
                        axis,
                        step.id,
                        position,
                        pulse as u8,
                        t,
                    ));
                }
                None => {}
            }
        }
    }

    /// Stops every axis dead and latches `code` (emergency stop, host timeout); the trigger
    /// queue is emptied.
    pub fn halt_all(&mut self, code: u8, events: &mut Vec<Raised>) {
        self.faults |= code;
        self.trigger.abort();
        for (i, a) in self.axes.iter_mut().enumerate() {
            if let Some(move_id) = a.halt() {
                events.push((
                    EventKind::Stopped,
                    i as u8,
                    move_id,
                    a.measured().round() as i32,
                    code,
                    0,
                ));
            }
        }
    }

    /// Checks a `QueueStep` and queues it (PROTOCOL.md section 5a).
    fn queue_step(&mut self, step: u16, mask: u8, targets: &[i32; STEP_AXES]) -> Status {
        if self.trigger.config.is_none() {
            return Status::NoTrigger;
        }
        let mut planned = Vec::new();
        for (i, &target) in targets.iter().enumerate() {
            if mask & (1 << i) == 0 {
                continue;
            }
            let Some(a) = self.axes.get(i) else {
                return Status::UnknownAxis;
            };
            if !a.homed {
                return Status::NotHomed;
            }
            if target < a.spec.min_steps || target > a.spec.max_steps {
                return Status::OutOfTravel;
            }
            // Moving on its own (a Move or a Home, not the queue's current step).
            let queue_owns = self.trigger.running_axes().contains(&(i as u8));
            if a.is_moving() && !queue_owns {
                return Status::Busy;
            }
            planned.push((i as u8, target));
        }
        if self.faults != 0 {
            return Status::Faulted;
        }
        if self.trigger.queue.len() >= STEP_QUEUE {
            return Status::Busy;
        }
        self.trigger.queue.push_back(Step {
            id: step,
            targets: planned,
        });
        Status::Ok
    }

    pub fn any_moving(&self) -> bool {
        self.axes.iter().any(|a| a.is_moving())
    }

    fn axis(&self, axis: u8) -> Option<&StepperAxis> {
        self.axes.get(axis as usize)
    }
}

impl Firmware for SimFirmware {
    fn execute(
        &mut self,
        now_us: u64,
        seq: u8,
        req: &Request,
        events: &mut EventSink,
    ) -> DeviceMessage {
        let ack = |status| DeviceMessage::Ack { req: seq, status };
        match *req {
            Request::AxisInfo { axis } => match self.axis(axis) {
                Some(a) => DeviceMessage::AxisInfoReply {
                    req: seq,
                    axis,
                    kind: a.spec.kind,
                    steps_per_kilounit: (a.spec.steps_per_unit * 1000.0).round() as u32,
                    min_steps: a.spec.min_steps,
                    max_steps: a.spec.max_steps,
                    max_velocity: a.spec.max_velocity as u32,
                    max_accel: a.spec.max_accel as u32,
                },
                None => ack(Status::UnknownAxis),
            },
            Request::GetPosition { axis } => match self.axis(axis) {
                Some(a) => DeviceMessage::PositionReply {
                    req: seq,
                    axis,
                    setpoint: a.setpoint().round() as i32,
                    measured: a.measured().round() as i32,
                    device_time_us: now_us,
                    flags: (if a.homed { flag::HOMED } else { 0 })
                        | (if a.is_moving() { flag::MOVING } else { 0 })
                        | (if self.faults != 0 { flag::FAULTED } else { 0 }),
                },
                None => ack(Status::UnknownAxis),
            },
            Request::Move {
                move_id,
                axis,
                target,
            } => {
                let faults = self.faults;
                let Some(a) = self.axes.get_mut(axis as usize) else {
                    return ack(Status::UnknownAxis);
                };
                if faults != 0 {
                    ack(Status::Faulted)
                } else if !a.homed {
                    ack(Status::NotHomed)
                } else if target < a.spec.min_steps || target > a.spec.max_steps {
                    ack(Status::OutOfTravel)
                } else if a.is_moving() || self.trigger.running_axes().contains(&axis) {
                    ack(Status::Busy)
                } else {
                    a.start_move(move_id, target as f64);
                    self.moves_started[axis as usize] += 1;
                    ack(Status::Ok)
                }
            }
            Request::Home { move_id, axis } => {
                let faults = self.faults;
                let Some(a) = self.axes.get_mut(axis as usize) else {
                    return ack(Status::UnknownAxis);
                };
                if faults != 0 {
                    ack(Status::Faulted)
                } else if a.is_moving() {
                    ack(Status::Busy)
                } else {
                    a.start_home(move_id);
                    ack(Status::Ok)
                }
            }
            Request::Stop { axis } => {
                // Any stop ends the queued run: its next step would move again.
                self.trigger.abort();
                if axis == ALL_AXES {
                    self.axes.iter_mut().for_each(|a| a.stop());
                    ack(Status::Ok)
                } else if let Some(a) = self.axes.get_mut(axis as usize) {
                    a.stop();
                    ack(Status::Ok)
                } else {
                    ack(Status::UnknownAxis)
                }
            }
            Request::EmergencyStop => {
                let mut raised = Vec::new();
                self.halt_all(fault::ESTOP, &mut raised);
                for (kind, axis, move_id, position, code, _) in raised {
                    events.push(kind, axis, move_id, position, code);
                }
                ack(Status::Ok)
            }
            Request::ClearFaults => {
                self.faults = 0;
                ack(Status::Ok)
            }
            Request::TriggerSetup(config) => {
                if config.line >= TRIGGER_LINES {
                    ack(Status::NoTrigger)
                } else if self.trigger.busy() {
                    ack(Status::Busy)
                } else {
                    self.trigger.setup(config);
                    ack(Status::Ok)
                }
            }
            Request::QueueStep {
                step,
                axes,
                ref targets,
            } => ack(self.queue_step(step, axes, targets)),
            // Identify, Ping and GetEvents are answered by the protocol endpoint itself.
            Request::Identify | Request::Ping | Request::GetEvents { .. } => {
                ack(Status::BadMessage)
            }
        }
    }

    fn faults(&self) -> u8 {
        self.faults
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::axis::move_time;
    use firmware_protocol::message::TriggerConfig;

    /// A firmware with every axis homed at 0.
    fn homed() -> SimFirmware {
        let mut fw = SimFirmware::new(&default_axes(), &[0.0; 5]);
        for a in &mut fw.axes {
            a.homed = true;
        }
        fw
    }

    fn run(fw: &mut SimFirmware, seq: u8, req: Request) -> DeviceMessage {
        fw.execute(0, seq, &req, &mut EventSink::default())
    }

    /// A `TriggerSetup` on line 0, high pulses of 100 us.
    fn setup(settle_us: u32, dwell_us: u32) -> Request {
        Request::TriggerSetup(TriggerConfig {
            line: 0,
            polarity: 0,
            pulse_us: 100,
            settle_us,
            dwell_us,
        })
    }

    fn step(step: u16, axis: usize, target: i32) -> Request {
        let mut targets = [0; STEP_AXES];
        targets[axis] = target;
        Request::QueueStep {
            step,
            axes: 1 << axis,
            targets,
        }
    }

    fn ok(m: DeviceMessage) -> Status {
        match m {
            DeviceMessage::Ack { status, .. } => status,
            other => panic!("not an ack: {other:?}"),
        }
    }

    #[test]
    fn queued_steps_fire_after_settling_and_the_next_waits_out_the_dwell() {
        let mut fw = homed();
        assert_eq!(ok(run(&mut fw, 0, step(1, 4, 1000))), Status::NoTrigger);
        let setup = setup(3000, 10_000);
        assert_eq!(ok(run(&mut fw, 1, setup)), Status::Ok);
        assert_eq!(ok(run(&mut fw, 2, step(1, 4, 1000))), Status::Ok);
        assert_eq!(ok(run(&mut fw, 3, step(2, 4, 2000))), Status::Ok);
        let mut events = Vec::new();
        let mut t = 0u64;
        let mut started_second = None;
        while t < 1_000_000 {
            t += 500;
            let was_moving = fw.axes[4].is_moving();
            events.extend(fw.tick(5e-4, t));
            if !was_moving && fw.axes[4].is_moving() && !events.is_empty() {
                started_second.get_or_insert(t);
            }
        }
        let fired: Vec<_> = events
            .iter()
            .filter(|e| e.0 == EventKind::Triggered)
            .collect();
        let done: Vec<_> = events
            .iter()
            .filter(|e| e.0 == EventKind::MotionDone)
            .collect();
        assert_eq!(fired.len(), 2, "{events:?}");
        assert_eq!(done.len(), 2);
        // 1 mm at 20 mm/s, 100 mm/s^2: the edge comes one settle after the move's end.
        let profile_us = move_time(1000.0, 20000.0, 100000.0) * 1e6;
        let (first, second) = (fired[0], fired[1]);
        assert_eq!((first.1, first.2, first.3, first.4), (4, 1, 1000, 1));
        assert_eq!((second.2, second.3, second.4), (2, 2000, 2));
        assert!(
            first.5 >= done[0].5 + 3000 && first.5 <= done[0].5 + 3600,
            "{first:?}"
        );
        assert!(
            (done[0].5 as f64 - profile_us).abs() < 5000.0,
            "{done:?} vs {profile_us}"
        );
        // The second step moves one dwell after the first edge, not before.
        let second_start = started_second.expect("the second step started");
        assert!(
            second_start >= first.5 + 10_000,
            "{second_start} vs {}",
            first.5
        );
        assert!(second_start <= first.5 + 10_600);
        assert_eq!(fw.edges.len(), 2);
        assert_eq!(fw.moves_started[4], 2);
    }

    /// A loaded machine runs the loop seldom: a move's end, its settle, the pulse, the dwell
    /// and the next move's start can all fall inside one tick. The breakpoints date them
    /// there, so a history built from them and the tick's ends sees the pulse and the dwell
    /// at the target and the next move as soon as it starts (not at the tick's ends).
    /// The settle is for a motion's ringing: it counts from each axis's last motion. A step
    /// that moves nothing (its axis on its target already, or no axis) fires as soon as it
    /// runs, where its axes have stood still longer than the settle; one whose axis has just
    /// ended a `Move` of its own waits out the settle from that move's end.
    #[test]
    fn a_step_that_moves_nothing_settles_only_from_its_axes_last_motion() {
        let mut fw = homed();
        let setup = setup(3000, 10_000);
        assert_eq!(ok(run(&mut fw, 1, setup)), Status::Ok);
        // Still since boot: 50 ms of nothing, then a step onto axis 4's own position and one
        // with no axis.
        let mut t = 0u64;
        let tick = |fw: &mut SimFirmware, t: &mut u64, until: u64, events: &mut Vec<Raised>| {
            while *t < until {
                *t += 200;
                events.extend(fw.tick(2e-4, *t));
            }
        };
        let mut events = Vec::new();
        tick(&mut fw, &mut t, 50_000, &mut events);
        assert_eq!(ok(run(&mut fw, 2, step(1, 4, 0))), Status::Ok);
        let no_axis = Request::QueueStep {
            step: 2,
            axes: 0,
            targets: [0; STEP_AXES],
        };
        assert_eq!(ok(run(&mut fw, 3, no_axis)), Status::Ok);
        tick(&mut fw, &mut t, 100_000, &mut events);
        let fired: Vec<u64> = events
            .iter()
            .filter(|e| e.0 == EventKind::Triggered)
            .map(|e| e.5)
            .collect();
        assert_eq!(fired.len(), 2, "{events:?}");
        assert!(
            fired[0] <= 50_000 + 600,
            "{fired:?}: the still axis settled again"
        );
        assert!(
            fired[1] >= fired[0] + 10_000 && fired[1] <= fired[0] + 10_600,
            "{fired:?}: the step with no axis waits out the dwell, and no settle"
        );
        // A Move of axis 4's own, then at once a step holding it where the move left it.
        let mv = Request::Move {
            move_id: 9,
            axis: 4,
            target: 500,
        };
        assert_eq!(ok(run(&mut fw, 4, mv)), Status::Ok);
        let mut events = Vec::new();
        while !events.iter().any(|e: &Raised| e.0 == EventKind::MotionDone) {
            let until = t + 200;
            tick(&mut fw, &mut t, until, &mut events);
        }
        let stopped = t;
        assert_eq!(ok(run(&mut fw, 5, step(3, 4, 500))), Status::Ok);
        let until = t + 20_000;
        tick(&mut fw, &mut t, until, &mut events);
        let edge = events
            .iter()
            .find(|e| e.0 == EventKind::Triggered)
            .map(|e| e.5)
            .expect("the step fired");
        assert!(
            edge >= stopped + 2_800 && edge <= stopped + 3_600,
            "edge {edge} us, the move ended at {stopped} us: the settle counts from there"
        );
        assert_eq!(fw.moves_started[4], 3);
    }

    #[test]
    fn a_tick_holding_a_stop_a_pulse_and_a_start_dates_each_inside_it() {
        let mut fw = homed();
        let setup = setup(1000, 5000);
        assert_eq!(ok(run(&mut fw, 1, setup)), Status::Ok);
        assert_eq!(ok(run(&mut fw, 2, step(1, 4, 20))), Status::Ok);
        assert_eq!(ok(run(&mut fw, 3, step(2, 4, 40))), Status::Ok);
        // One tick of 60 ms: 20 steps take about 28 ms, then 1 ms of settle and 5 of dwell.
        let events = fw.tick(0.06, 60_000);
        let edge = fw.edges.first().copied().expect("the first step fired");
        assert!(edge.time_us > 20_000 && edge.time_us < 40_000, "{edge:?}");
        let at = |t: u64| {
            fw.breakpoints
                .iter()
                .take_while(|(bt, _)| *bt <= t)
                .last()
                .map(|(_, p)| p[4])
        };
        let done = events
            .iter()
            .find(|e| e.0 == EventKind::MotionDone)
            .expect("the first move ended");
        assert_eq!(at(done.5), Some(20.0), "{:?}", fw.breakpoints);
        for t in (edge.time_us..=edge.time_us + 5000).step_by(250) {
            assert_eq!(at(t), Some(20.0), "at {t} us: {:?}", fw.breakpoints);
        }
        // The next move has begun 0.2 ms after the dwell, and the history says so.
        let moved = at(edge.time_us + 5500).expect("a sample after the dwell");
        assert!(moved > 20.0, "{moved} at {:?}", fw.breakpoints);
    }

    #[test]
    fn a_stop_empties_the_queue_and_bad_steps_are_refused() {
        let mut fw = homed();
        let setup = Request::TriggerSetup(TriggerConfig {
            line: 0,
            polarity: 1,
            pulse_us: 10,
            settle_us: 0,
            dwell_us: 0,
        });
        let other_line = Request::TriggerSetup(TriggerConfig {
            line: 1,
            polarity: 1,
            pulse_us: 10,
            settle_us: 0,
            dwell_us: 0,
        });
        assert_eq!(ok(run(&mut fw, 0, other_line)), Status::NoTrigger);
        assert_eq!(ok(run(&mut fw, 1, setup)), Status::Ok);
        assert_eq!(ok(run(&mut fw, 2, step(1, 4, 90_000))), Status::OutOfTravel);
        let mut bad = step(1, 4, 1000);
        if let Request::QueueStep { ref mut axes, .. } = bad {
            *axes |= 1 << 6;
        }
        assert_eq!(ok(run(&mut fw, 3, bad)), Status::UnknownAxis);
        for i in 0..STEP_QUEUE as u16 {
            assert_eq!(
                ok(run(&mut fw, 4, step(10 + i, 4, 1000 + i as i32))),
                Status::Ok
            );
        }
        assert_eq!(ok(run(&mut fw, 5, step(99, 4, 500))), Status::Busy);
        fw.tick(0.01, 10_000);
        assert!(fw.axes[4].is_moving());
        // A Move of the step's own axis is refused while the queue owns it.
        let mv = Request::Move {
            move_id: 7,
            axis: 4,
            target: 10,
        };
        assert_eq!(ok(run(&mut fw, 6, mv)), Status::Busy);
        assert_eq!(
            ok(run(&mut fw, 7, Request::Stop { axis: ALL_AXES })),
            Status::Ok
        );
        let events = fw.tick(1.0, 1_010_000);
        assert!(
            events.iter().all(|e| e.0 != EventKind::Triggered),
            "{events:?}"
        );
        assert!(events
            .iter()
            .any(|e| e.0 == EventKind::Stopped && e.2 == 10));
        assert!(fw.trigger.queue.is_empty() && !fw.trigger.busy());
        assert_eq!(fw.moves_started[4], 1);
    }
}
