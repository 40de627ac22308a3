//! Messages: one per frame, `ID FIELDS..`, integers little-endian (PROTOCOL.md, "Messages").
//! Positions are integer steps; times are device microseconds since boot.

/// Axis number meaning "every axis" (Stop).
pub const ALL_AXES: u8 = 0xFF;

/// Most axes one [`Request::QueueStep`] can move (its axis mask is one byte).
pub const STEP_AXES: usize = 8;

/// The trigger output's configuration, as `TriggerSetup` (0x15) carries it and a device holds
/// it until the next one or a reset: which line, its polarity and pulse width, how long the
/// axes of a step stand still before it fires, and how long after it fires the next step may
/// start moving (the camera's exposure, and its readout on a rolling shutter).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TriggerConfig {
    pub line: u8,
    /// 0: the pulse is high (rising edge), 1: low (falling edge).
    pub polarity: u8,
    pub pulse_us: u16,
    /// Every axis of a step has stood still this long before the pulse (counted from its last
    /// motion: an axis the step did not move has stood still since its last move).
    pub settle_us: u32,
    /// The pose is held this long after the edge before the next step moves.
    pub dwell_us: u32,
}

/// Steps a device holds queued for its trigger output (PROTOCOL.md, "Triggered runs"): a host
/// keeps at most this many queued and not yet fired.
pub const STEP_QUEUE: usize = 16;

/// The `axis` of a [`EventKind::Triggered`] event whose step moved no axis.
pub const NO_AXIS: u8 = 0xFF;

/// Host to device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// 0x01: who are you.
    Identify,
    /// 0x02: heartbeat.
    Ping,
    /// 0x03: one axis's static description.
    AxisInfo { axis: u8 },
    /// 0x04: one axis's position.
    GetPosition { axis: u8 },
    /// 0x05: send again every event from sequence number `from` on; answered with a Pong (or an
    /// Ack with EventsLost when `from` is older than the device's history).
    GetEvents { from: u16 },
    /// 0x10: move an axis to an absolute position.
    Move { move_id: u16, axis: u8, target: i32 },
    /// 0x11: home an axis.
    Home { move_id: u16, axis: u8 },
    /// 0x12: decelerate to a stop (`ALL_AXES` for all).
    Stop { axis: u8 },
    /// 0x13: stop everything at once and latch the ESTOP fault.
    EmergencyStop,
    /// 0x14: clear latched faults.
    ClearFaults,
    /// 0x15: configure the trigger output ([`TriggerConfig`]).
    TriggerSetup(TriggerConfig),
    /// 0x16: append one step to the trigger queue: move the axes whose bit is set in `axes` to
    /// `targets[axis]` (absolute steps), together; when all stand still and `settle_us` has
    /// passed, fire the trigger; `dwell_us` later, start the next queued step. Its `step` id
    /// names the step's `MotionDone` and `Triggered` events.
    QueueStep {
        step: u16,
        axes: u8,
        /// Indexed by axis; only the entries whose bit is set in `axes` are on the wire.
        targets: [i32; STEP_AXES],
    },
}

/// Result codes of [`DeviceMessage::Ack`] and friends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Status {
    Ok = 0,
    UnknownAxis = 1,
    OutOfTravel = 2,
    NotHomed = 3,
    Faulted = 4,
    Busy = 5,
    BadMessage = 6,
    /// The device has not been synchronised since it booted (it was reset).
    NotSynced = 7,
    /// GetEvents asked for events older than the device still holds.
    EventsLost = 8,
    /// The trigger output does not exist (TriggerSetup) or is not configured (QueueStep).
    NoTrigger = 9,
}

impl Status {
    pub fn from_u8(v: u8) -> Option<Status> {
        use Status::*;
        Some(match v {
            0 => Ok,
            1 => UnknownAxis,
            2 => OutOfTravel,
            3 => NotHomed,
            4 => Faulted,
            5 => Busy,
            6 => BadMessage,
            7 => NotSynced,
            8 => EventsLost,
            9 => NoTrigger,
            _ => return None,
        })
    }
}

/// Latched fault bits (Pong.faults, Event.code for faults).
pub mod fault {
    pub const ESTOP: u8 = 0x01;
    pub const STALL: u8 = 0x02;
    pub const LIMIT: u8 = 0x04;
    pub const HOST_TIMEOUT: u8 = 0x08;
}

/// Position flags (PositionReply.flags).
pub mod flag {
    pub const HOMED: u8 = 0x01;
    pub const MOVING: u8 = 0x02;
    pub const FAULTED: u8 = 0x04;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum EventKind {
    /// A move reached its target and the axis stands still.
    MotionDone = 1,
    /// Homing found the switch; the axis position is now 0.
    HomingDone = 2,
    /// A limit switch stopped the axis.
    LimitHit = 3,
    /// A fault latched (`code` is its bit, [`fault`]).
    Fault = 4,
    /// A Stop or EmergencyStop ended a move before its target.
    Stopped = 5,
    /// The trigger output fired for step `move_id`: `axis` is the step's lowest axis (or
    /// [`NO_AXIS`]) and `position` its measured position at the edge, `code` the low byte of
    /// the pulses fired since the last TriggerSetup, `time_us` the device time of the edge.
    Triggered = 6,
}

impl EventKind {
    pub fn from_u8(v: u8) -> Option<EventKind> {
        Some(match v {
            1 => EventKind::MotionDone,
            2 => EventKind::HomingDone,
            3 => EventKind::LimitHit,
            4 => EventKind::Fault,
            5 => EventKind::Stopped,
            6 => EventKind::Triggered,
            _ => return None,
        })
    }
}

/// A device event; `seq` counts events since boot (wrapping).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Event {
    pub seq: u16,
    pub kind: EventKind,
    pub axis: u8,
    pub move_id: u16,
    pub position: i32,
    pub code: u8,
    /// Device time of the event (us since boot). On the wire for [`EventKind::Triggered`]
    /// only (the edge's time, to match it with the camera's exposure); 0 for other kinds.
    pub time_us: u64,
}

/// Axis kinds (AxisInfoReply.kind): the unit of `steps_per_kilounit`.
pub mod axis_kind {
    /// Degrees.
    pub const ROTARY: u8 = 0;
    /// Millimetres.
    pub const LINEAR: u8 = 1;
}

/// Device to host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceMessage {
    /// 0x81.
    IdentifyReply {
        req: u8,
        protocol_version: u8,
        firmware: [u8; 3],
        boot_nonce: u32,
        axis_count: u8,
        /// Sequence number the next event will get.
        next_event: u16,
    },
    /// 0x82.
    Pong {
        req: u8,
        device_time_us: u64,
        boot_nonce: u32,
        /// Sequence number the next event will get (so the last sent is one less).
        next_event: u16,
        faults: u8,
    },
    /// 0x83.
    AxisInfoReply {
        req: u8,
        axis: u8,
        kind: u8,
        /// Steps per 1000 degrees or per 1000 mm.
        steps_per_kilounit: u32,
        min_steps: i32,
        max_steps: i32,
        max_velocity: u32,
        max_accel: u32,
    },
    /// 0x84.
    PositionReply {
        req: u8,
        axis: u8,
        setpoint: i32,
        measured: i32,
        device_time_us: u64,
        flags: u8,
    },
    /// 0x8F: the answer to Move, Home, Stop, EmergencyStop, ClearFaults, GetEvents, and any
    /// request that failed.
    Ack { req: u8, status: Status },
    /// 0xC0: unsolicited.
    Event(Event),
}

impl DeviceMessage {
    /// The request sequence number this answers; `None` for events.
    pub fn req(&self) -> Option<u8> {
        match *self {
            DeviceMessage::IdentifyReply { req, .. }
            | DeviceMessage::Pong { req, .. }
            | DeviceMessage::AxisInfoReply { req, .. }
            | DeviceMessage::PositionReply { req, .. }
            | DeviceMessage::Ack { req, .. } => Some(req),
            DeviceMessage::Event(_) => None,
        }
    }
}

/// Why a payload did not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    UnknownId(u8),
    Truncated,
    TrailingBytes,
    BadValue,
}

struct Writer<'a> {
    out: &'a mut [u8],
    at: usize,
    ok: bool,
}

impl<'a> Writer<'a> {
    fn new(out: &'a mut [u8]) -> Self {
        Writer {
            out,
            at: 0,
            ok: true,
        }
    }
    fn bytes(&mut self, b: &[u8]) -> &mut Self {
        if self.at + b.len() <= self.out.len() {
            self.out[self.at..self.at + b.len()].copy_from_slice(b);
            self.at += b.len();
        } else {
            self.ok = false;
        }
        self
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.bytes(&[v])
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }
    fn i32(&mut self, v: i32) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }
    fn u64(&mut self, v: u64) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }
    fn done(&self) -> Option<usize> {
        self.ok.then_some(self.at)
    }
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let s = self
            .b
            .get(self.at..self.at + N)
            .ok_or(DecodeError::Truncated)?;
        self.at += N;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.take()?))
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn i32(&mut self) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.take()?))
    }
    fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn end(&self) -> Result<(), DecodeError> {
        if self.at == self.b.len() {
            Ok(())
        } else {
            Err(DecodeError::TrailingBytes)
        }
    }
}

impl Request {
    /// Encodes into `out`; returns the length (`None` if `out` is too small).
    pub fn encode(&self, out: &mut [u8]) -> Option<usize> {
        let mut w = Writer::new(out);
        match *self {
            Request::Identify => w.u8(0x01),
            Request::Ping => w.u8(0x02),
            Request::AxisInfo { axis } => w.u8(0x03).u8(axis),
            Request::GetPosition { axis } => w.u8(0x04).u8(axis),
            Request::GetEvents { from } => w.u8(0x05).u16(from),
            Request::Move {
                move_id,
                axis,
                target,
            } => w.u8(0x10).u16(move_id).u8(axis).i32(target),
            Request::Home { move_id, axis } => w.u8(0x11).u16(move_id).u8(axis),
            Request::Stop { axis } => w.u8(0x12).u8(axis),
            Request::EmergencyStop => w.u8(0x13),
            Request::ClearFaults => w.u8(0x14),
            Request::TriggerSetup(TriggerConfig {
                line,
                polarity,
                pulse_us,
                settle_us,
                dwell_us,
            }) => w
                .u8(0x15)
                .u8(line)
                .u8(polarity)
                .u16(pulse_us)
                .u32(settle_us)
                .u32(dwell_us),
            Request::QueueStep {
                step,
                axes,
                targets,
            } => {
                w.u8(0x16).u16(step).u8(axes);
                for (i, t) in targets.iter().enumerate() {
                    if axes & (1 << i) != 0 {
                        w.i32(*t);
                    }
                }
                &mut w
            }
        };
        w.done()
    }

    pub fn decode(b: &[u8]) -> Result<Request, DecodeError> {
        let mut r = Reader { b, at: 0 };
        let req = match r.u8()? {
            0x01 => Request::Identify,
            0x02 => Request::Ping,
            0x03 => Request::AxisInfo { axis: r.u8()? },
            0x04 => Request::GetPosition { axis: r.u8()? },
            0x05 => Request::GetEvents { from: r.u16()? },
            0x10 => Request::Move {
                move_id: r.u16()?,
                axis: r.u8()?,
                target: r.i32()?,
            },
            0x11 => Request::Home {
                move_id: r.u16()?,
                axis: r.u8()?,
            },
            0x12 => Request::Stop { axis: r.u8()? },
            0x13 => Request::EmergencyStop,
            0x14 => Request::ClearFaults,
            0x15 => Request::TriggerSetup(TriggerConfig {
                line: r.u8()?,
                polarity: match r.u8()? {
                    p @ (0 | 1) => p,
                    _ => return Err(DecodeError::BadValue),
                },
                pulse_us: r.u16()?,
                settle_us: r.u32()?,
                dwell_us: r.u32()?,
            }),
            0x16 => {
                let step = r.u16()?;
                let axes = r.u8()?;
                let mut targets = [0i32; STEP_AXES];
                for (i, t) in targets.iter_mut().enumerate() {
                    if axes & (1 << i) != 0 {
                        *t = r.i32()?;
                    }
                }
                Request::QueueStep {
                    step,
                    axes,
                    targets,
                }
            }
            id => return Err(DecodeError::UnknownId(id)),
        };
        r.end()?;
        Ok(req)
    }
}

impl DeviceMessage {
    pub fn encode(&self, out: &mut [u8]) -> Option<usize> {
        let mut w = Writer::new(out);
        match *self {
            DeviceMessage::IdentifyReply {
                req,
                protocol_version,
                firmware,
                boot_nonce,
                axis_count,
                next_event,
            } => w
                .u8(0x81)
                .u8(req)
                .u8(protocol_version)
                .bytes(&firmware)
                .u32(boot_nonce)
                .u8(axis_count)
                .u16(next_event),
            DeviceMessage::Pong {
                req,
                device_time_us,
                boot_nonce,
                next_event,
                faults,
            } => w
                .u8(0x82)
                .u8(req)
                .u64(device_time_us)
                .u32(boot_nonce)
                .u16(next_event)
                .u8(faults),
            DeviceMessage::AxisInfoReply {
                req,
                axis,
                kind,
                steps_per_kilounit,
                min_steps,
                max_steps,
                max_velocity,
                max_accel,
            } => w
                .u8(0x83)
                .u8(req)
                .u8(axis)
                .u8(kind)
                .u32(steps_per_kilounit)
                .i32(min_steps)
                .i32(max_steps)
                .u32(max_velocity)
                .u32(max_accel),
            DeviceMessage::PositionReply {
                req,
                axis,
                setpoint,
                measured,
                device_time_us,
                flags,
            } => w
                .u8(0x84)
                .u8(req)
                .u8(axis)
                .i32(setpoint)
                .i32(measured)
                .u64(device_time_us)
                .u8(flags),
            DeviceMessage::Ack { req, status } => w.u8(0x8F).u8(req).u8(status as u8),
            DeviceMessage::Event(e) => {
                w.u8(0xC0)
                    .u16(e.seq)
                    .u8(e.kind as u8)
                    .u8(e.axis)
                    .u16(e.move_id)
                    .i32(e.position)
                    .u8(e.code);
                if e.kind == EventKind::Triggered {
                    w.u64(e.time_us);
                }
                &mut w
            }
        };
        w.done()
    }

    pub fn decode(b: &[u8]) -> Result<DeviceMessage, DecodeError> {
        let mut r = Reader { b, at: 0 };
        let m = match r.u8()? {
            0x81 => DeviceMessage::IdentifyReply {
                req: r.u8()?,
                protocol_version: r.u8()?,
                firmware: r.take::<3>()?,
                boot_nonce: r.u32()?,
                axis_count: r.u8()?,
                next_event: r.u16()?,
            },
            0x82 => DeviceMessage::Pong {
                req: r.u8()?,
                device_time_us: r.u64()?,
                boot_nonce: r.u32()?,
                next_event: r.u16()?,
                faults: r.u8()?,
            },
            0x83 => DeviceMessage::AxisInfoReply {
                req: r.u8()?,
                axis: r.u8()?,
                kind: r.u8()?,
                steps_per_kilounit: r.u32()?,
                min_steps: r.i32()?,
                max_steps: r.i32()?,
                max_velocity: r.u32()?,
                max_accel: r.u32()?,
            },
            0x84 => DeviceMessage::PositionReply {
                req: r.u8()?,
                axis: r.u8()?,
                setpoint: r.i32()?,
                measured: r.i32()?,
                device_time_us: r.u64()?,
                flags: r.u8()?,
            },
            0x8F => DeviceMessage::Ack {
                req: r.u8()?,
                status: Status::from_u8(r.u8()?).ok_or(DecodeError::BadValue)?,
            },
            0xC0 => {
                let seq = r.u16()?;
                let kind = EventKind::from_u8(r.u8()?).ok_or(DecodeError::BadValue)?;
                let (axis, move_id, position, code) = (r.u8()?, r.u16()?, r.i32()?, r.u8()?);
                let time_us = match kind {
                    EventKind::Triggered => r.u64()?,
                    _ => 0,
                };
                DeviceMessage::Event(Event {
                    seq,
                    kind,
                    axis,
                    move_id,
                    position,
                    code,
                    time_us,
                })
            }
            id => return Err(DecodeError::UnknownId(id)),
        };
        r.end()?;
        Ok(m)
    }
}
