//! What the link reports, applied to the axes: the handshake and the config check against the
//! device's own description, answers to requests, device events (MotionDone, HomingDone,
//! Stopped, Fault, LimitHit), resets, lost links and lost events.

use super::{MotionCore, Outcome, Pending};
use crate::hardware::stage::{DeviceAxis, DeviceInfo, MoveState, StageError};
use firmware_protocol::host::{FailReason, HostEvent, RequestId};
use firmware_protocol::message::{
    axis_kind, flag, DeviceMessage, Event, EventKind, Request, Status,
};
use std::time::{Duration, Instant};

fn status_text(s: Status) -> &'static str {
    match s {
        Status::Ok => "ok",
        Status::UnknownAxis => "unknown axis",
        Status::OutOfTravel => "target outside the axis travel",
        Status::NotHomed => "axis not homed",
        Status::Faulted => "a fault is latched",
        Status::Busy => "axis busy",
        Status::BadMessage => "bad message",
        Status::NotSynced => "device not synchronised",
        Status::EventsLost => "events lost",
        Status::NoTrigger => "no trigger output",
    }
}

impl MotionCore {
    pub(super) fn host_event(&mut self, e: HostEvent, now: Instant) {
        match e {
            HostEvent::Connected {
                boot_nonce,
                protocol_version,
                firmware,
                axis_count,
            } => self.connected(boot_nonce, protocol_version, firmware, axis_count, now),
            HostEvent::DeviceReset { .. } => {
                self.status.resets += 1;
                self.first_connection = false;
                self.link_down(StageError::DeviceReset);
            }
            HostEvent::LinkLost => {
                self.first_connection = false;
                self.link_down(StageError::LinkDown);
            }
            HostEvent::EventsLost => {
                // Motion events may be gone: nothing moving can be trusted.
                self.first_connection = false;
                for i in 0..self.axes.len() {
                    let Some(op) = self.axes[i].op else { continue };
                    self.axes[i].status.needs_home = true;
                    let axis = self.axes[i].config.axis;
                    self.fail_op(
                        op,
                        StageError::Faulted {
                            axis,
                            reason: "device events were lost".into(),
                        },
                    );
                }
            }
            HostEvent::Failed { id, reason, .. } => {
                self.move_requests.remove(&id);
                if let Some(Pending {
                    op: Some(op), axis, ..
                }) = self.requests.remove(&id)
                {
                    let error = match reason {
                        FailReason::DeviceReset => StageError::DeviceReset,
                        _ => StageError::LinkDown,
                    };
                    self.axes[axis].status.needs_home = true;
                    self.fail_op(op, error);
                }
            }
            HostEvent::Heartbeat { faults, .. } => {
                if self.status.faults != faults {
                    self.status.faults = faults;
                    self.dirty = true;
                }
            }
            HostEvent::Response { id, message, .. } => self.response(id, message, now),
            HostEvent::DeviceEvent(ev) => self.device_event(ev, now),
        }
    }

    /// A handshake: the device described itself. Each axis is asked for its description (to
    /// check the config against) and its position. Positions are never restored blindly: on
    /// the first connection the device's own homed flag is believed; after a reset or a lost
    /// link, nothing is.
    fn connected(
        &mut self,
        boot_nonce: u32,
        protocol_version: u8,
        firmware: [u8; 3],
        axis_count: u8,
        now: Instant,
    ) {
        self.status.device = Some(DeviceInfo {
            protocol_version,
            firmware_version: format!("{}.{}.{}", firmware[0], firmware[1], firmware[2]),
            boot_nonce,
            axis_count,
            axes: Vec::new(),
        });
        self.status.config_errors.clear();
        for i in 0..self.axes.len() {
            let axis = self.axes[i].config.firmware_axis;
            if axis >= axis_count {
                self.status.config_errors.push(format!(
                    "{}: firmware axis {axis} does not exist (the device has {axis_count})",
                    self.axes[i].config.axis
                ));
            } else {
                self.read(Request::AxisInfo { axis }, i, now);
            }
        }
        if self.status.boot_nonce.is_some_and(|n| n != boot_nonce) {
            self.status.resets += 1;
        }
        self.status.boot_nonce = Some(boot_nonce);
        self.status.link_up = true;
        self.trust_homed = vec![self.first_connection; self.axes.len()];
        self.first_connection = false;
        self.request_positions(now);
        self.dirty = true;
    }

    fn response(&mut self, id: RequestId, message: DeviceMessage, now: Instant) {
        if let Some(pos) = self.answers.iter().position(|(r, _)| *r == id) {
            let (_, ticket) = self.answers.remove(pos);
            self.complete(ticket, Ok(Outcome::Answered));
            return;
        }
        let Some(Pending { op, axis: i, asked }) = self.requests.remove(&id) else {
            return;
        };
        match message {
            DeviceMessage::PositionReply {
                setpoint,
                measured,
                device_time_us,
                flags,
                ..
            } => self.position_report(i, asked, setpoint, measured, device_time_us, flags, now),
            DeviceMessage::AxisInfoReply {
                axis,
                kind,
                steps_per_kilounit,
                min_steps,
                max_steps,
                max_velocity,
                max_accel,
                ..
            } => {
                let c = &self.axes[i].config;
                let steps_per_unit = steps_per_kilounit as f64 / 1000.0;
                let mut problems = Vec::new();
                if (steps_per_unit - c.steps_per_unit).abs() > 1e-3 * c.steps_per_unit {
                    problems.push(format!(
                        "steps_per_unit is {} in the config, {steps_per_unit} on the device",
                        c.steps_per_unit
                    ));
                }
                let want_kind = if c.axis.is_angular() {
                    axis_kind::ROTARY
                } else {
                    axis_kind::LINEAR
                };
                if kind != want_kind {
                    problems.push(
                        "the device reports the other kind of axis (rotary or linear)".into(),
                    );
                }
                if c.to_steps(c.soft_min) < min_steps || c.to_steps(c.soft_max) > max_steps {
                    problems.push(format!(
                        "soft limits [{}, {}] reach outside the device's travel [{}, {}]",
                        c.soft_min,
                        c.soft_max,
                        c.to_units(min_steps),
                        c.to_units(max_steps)
                    ));
                }
                let name = c.axis;
                for p in problems {
                    self.status.config_errors.push(format!("{name}: {p}"));
                }
                if let Some(dev) = self.status.device.as_mut() {
                    dev.axes.push(DeviceAxis {
                        firmware_axis: axis,
                        kind: if kind == axis_kind::ROTARY {
                            "rotary"
                        } else {
                            "linear"
                        }
                        .into(),
                        steps_per_unit,
                        min_steps,
                        max_steps,
                        max_velocity_steps: max_velocity,
                        max_accel_steps: max_accel,
                    });
                }
                self.dirty = true;
            }
            DeviceMessage::Ack {
                status: Status::Ok, ..
            } => {
                if self.move_requests.remove(&id) {
                    self.moves_acknowledged += 1;
                    self.dirty = true;
                }
                let homing = op.and_then(|t| self.ops.get(&t)).is_some_and(|o| o.homing);
                let a = &mut self.axes[i];
                if op.is_some() && a.op == op {
                    a.status.state = if homing && a.status.state == MoveState::Accepted {
                        MoveState::Homing
                    } else {
                        MoveState::Moving
                    };
                    self.dirty = true;
                }
            }
            DeviceMessage::Ack { status, .. } => {
                if let Some(op) = op {
                    let axis = self.axes[i].config.axis;
                    self.axes[i].status.state = MoveState::Idle;
                    if status == Status::NotHomed {
                        self.axes[i].status.needs_home = true;
                    }
                    // A device without a trigger output refuses its setup (NoTrigger) or, if
                    // older than the triggered runs, does not know the message.
                    let untriggered = status == Status::NoTrigger
                        || (status == Status::BadMessage && self.runs.contains_key(&op));
                    let error = if untriggered {
                        StageError::NoTriggerOutput(format!(
                            "the device answered {}",
                            status_text(status)
                        ))
                    } else {
                        StageError::Rejected {
                            axis,
                            reason: status_text(status).into(),
                        }
                    };
                    self.fail_op(op, error);
                }
            }
            _ => {}
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn position_report(
        &mut self,
        i: usize,
        asked: Instant,
        setpoint: i32,
        measured: i32,
        device_time_us: u64,
        flags: u8,
        now: Instant,
    ) {
        let host_time_ms = self.unix_ms(now);
        let a = &mut self.axes[i];
        if a.known_since.is_some_and(|t| asked < t) {
            // Older than what the core already knows (see the module's invariants).
            return;
        }
        a.status.measured = a.config.to_units(measured);
        if a.op.is_none() {
            a.status.setpoint = a.config.to_units(setpoint);
        }
        a.status.device_time_us = device_time_us;
        a.status.host_time_ms = host_time_ms;
        let device_homed = flags & flag::HOMED != 0;
        let trust = self
            .trust_homed
            .get_mut(i)
            .map(std::mem::take)
            .unwrap_or(false);
        // A report asked for before the last homing finished says nothing about now.
        let stale = a.homed_at.is_some_and(|t| asked < t);
        if !stale {
            if trust && device_homed && a.op.is_none() {
                a.status.needs_home = false;
            }
            if !device_homed {
                a.status.needs_home = true;
            }
            a.status.homed = device_homed && !a.status.needs_home;
        }
        self.dirty = true;
    }

    fn device_event(&mut self, ev: Event, now: Instant) {
        if ev.kind == EventKind::Triggered {
            self.triggered(ev, now);
            return;
        }
        let Some(i) = self
            .axes
            .iter()
            .position(|a| a.config.firmware_axis == ev.axis)
        else {
            return;
        };
        let host_time_ms = self.unix_ms(now);
        let (in_run, run_owns) = (self.in_run(i), self.run_owns(i, ev.move_id));
        let a = &mut self.axes[i];
        let ours = (a.op.is_some() && a.move_id == ev.move_id) || run_owns;
        a.status.measured = a.config.to_units(ev.position);
        a.known_since = Some(now);
        a.status.host_time_ms = host_time_ms;
        self.dirty = true;
        match ev.kind {
            // A run's step: its position, nothing more (the run ends with its pulse).
            EventKind::MotionDone if in_run => {}
            // A repeated MotionDone (settling already) does not push the settle time back.
            EventKind::MotionDone if ours && a.settle_until.is_none() => {
                a.status.state = MoveState::Moving;
                a.settle_until = Some(now + Duration::from_millis(a.config.settle_ms));
            }
            EventKind::HomingDone => {
                a.homed_at = Some(now);
                a.status.homed = true;
                a.status.needs_home = false;
                a.status.measured = a.config.to_units(0);
                a.status.setpoint = a.status.measured;
                if ours {
                    a.status.state = MoveState::Settled;
                    self.axis_done(i);
                }
            }
            EventKind::Stopped => {
                a.status.state = MoveState::Stopped;
                if ev.code != 0 {
                    a.status.needs_home = true;
                }
                if let (true, Some(op)) = (ours, a.op) {
                    let axis = a.config.axis;
                    self.fail_op(
                        op,
                        StageError::Faulted {
                            axis,
                            reason: "stopped before the target".into(),
                        },
                    );
                }
            }
            EventKind::Fault | EventKind::LimitHit => {
                a.status.state = MoveState::Faulted;
                a.status.needs_home = true;
                a.status.homed = false;
                let axis = a.config.axis;
                let reason = if ev.kind == EventKind::LimitHit {
                    "limit switch hit"
                } else {
                    "stall or fault"
                };
                if let Some(op) = a.op {
                    self.fail_op(
                        op,
                        StageError::Faulted {
                            axis,
                            reason: reason.into(),
                        },
                    );
                }
            }
            _ => {}
        }
    }
}
