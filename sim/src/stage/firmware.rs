//! The simulated stage firmware: the axes behind the protocol's [`Firmware`] trait.

use super::axis::{AxisEvent, AxisSpec, StepperAxis};
use firmware_protocol::device::{EventSink, Firmware};
use firmware_protocol::message::{
    axis_kind, fault, flag, DeviceMessage, EventKind, Request, Status, ALL_AXES,
};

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
        }
    }

    /// Advances every axis by `dt` seconds, in steps of at most 0.2 ms so that switches and
    /// targets are not jumped over; returns the protocol events to raise.
    pub fn tick(&mut self, dt: f64) -> Vec<(EventKind, u8, u16, i32, u8)> {
        let mut out = Vec::new();
        let steps = (dt / 2e-4).ceil().max(1.0) as usize;
        for _ in 0..steps.min(100_000) {
            self.tick_once(dt / steps as f64, &mut out);
        }
        out
    }

    fn tick_once(&mut self, dt: f64, out: &mut Vec<(EventKind, u8, u16, i32, u8)>) {
        for (i, a) in self.axes.iter_mut().enumerate() {
            let axis = i as u8;
            match a.tick(dt) {
                Some(AxisEvent::Done { move_id, position }) => {
                    out.push((EventKind::MotionDone, axis, move_id, position, 0))
                }
                Some(AxisEvent::Stopped { move_id, position }) => {
                    out.push((EventKind::Stopped, axis, move_id, position, 0))
                }
                Some(AxisEvent::Homed { move_id }) => {
                    out.push((EventKind::HomingDone, axis, move_id, 0, 0))
                }
                Some(AxisEvent::LimitHit { move_id, position }) => {
                    self.faults |= fault::LIMIT;
                    out.push((EventKind::LimitHit, axis, move_id, position, fault::LIMIT));
                }
                Some(AxisEvent::Stalled { move_id, position }) => {
                    self.faults |= fault::STALL;
                    out.push((EventKind::Fault, axis, move_id, position, fault::STALL));
                }
                None => {}
            }
        }
    }

    /// Stops every axis dead and latches `code` (emergency stop, host timeout).
    pub fn halt_all(&mut self, code: u8, events: &mut Vec<(EventKind, u8, u16, i32, u8)>) {
        self.faults |= code;
        for (i, a) in self.axes.iter_mut().enumerate() {
            if let Some(move_id) = a.halt() {
                events.push((
                    EventKind::Stopped,
                    i as u8,
                    move_id,
                    a.measured().round() as i32,
                    code,
                ));
            }
        }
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
                } else if a.is_moving() {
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
                for (kind, axis, move_id, position, code) in raised {
                    events.push(kind, axis, move_id, position, code);
                }
                ack(Status::Ok)
            }
            Request::ClearFaults => {
                self.faults = 0;
                ack(Status::Ok)
            }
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
