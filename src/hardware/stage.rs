//! The stage: the rig's focus axes as the controller sees them, in degrees and mm. Steps exist
//! only on the wire (firmware-protocol); the conversion is here, through each axis's
//! `steps_per_unit` and `home_position` from the config.

use crate::optics::Axis;
use serde::{Deserialize, Serialize};
use std::future::Future;
use std::pin::Pin;
use thiserror::Error;
use tokio::sync::watch;

/// One axis of the rig, as the config describes it. Units are degrees for rotations and mm for
/// the sensor distance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AxisConfig {
    pub axis: Axis,
    /// The firmware's axis number.
    pub firmware_axis: u8,
    /// Steps per degree or per mm.
    pub steps_per_unit: f64,
    /// Position (degrees or mm) at the home switch, where the firmware's step count is 0.
    #[serde(default)]
    pub home_position: f64,
    pub soft_min: f64,
    pub soft_max: f64,
    /// Degrees or mm per second.
    pub max_velocity: f64,
    /// Degrees or mm per second squared.
    pub max_accel: f64,
    /// Extra time after the device reports the axis in position before it counts as settled.
    #[serde(default)]
    pub settle_ms: u64,
}

impl AxisConfig {
    /// Units -> steps. Callers check the soft limits first.
    pub fn to_steps(&self, units: f64) -> i32 {
        ((units - self.home_position) * self.steps_per_unit).round() as i32
    }

    /// Steps -> units.
    pub fn to_units(&self, steps: i32) -> f64 {
        self.home_position + steps as f64 / self.steps_per_unit
    }

    /// Time (s) of a trapezoidal move of `distance` units.
    pub fn move_time_s(&self, distance: f64) -> f64 {
        let d = distance.abs();
        let (v, a) = (self.max_velocity, self.max_accel);
        if d <= v * v / a {
            2.0 * (d / a).sqrt()
        } else {
            2.0 * v / a + (d - v * v / a) / v
        }
    }

    /// Problems with this axis's numbers, naming the field.
    pub fn validate(&self, field: &str) -> Result<(), crate::optics::InvalidInput> {
        use crate::optics::error::{finite, positive};
        positive(&format!("{field}.steps_per_unit"), self.steps_per_unit)?;
        finite(&format!("{field}.home_position"), self.home_position)?;
        finite(&format!("{field}.soft_min"), self.soft_min)?;
        finite(&format!("{field}.soft_max"), self.soft_max)?;
        positive(&format!("{field}.max_velocity"), self.max_velocity)?;
        positive(&format!("{field}.max_accel"), self.max_accel)?;
        if self.soft_min > self.soft_max {
            return Err(crate::optics::InvalidInput::new(
                format!("{field}.soft_min"),
                format!("{} is above soft_max {}", self.soft_min, self.soft_max),
            ));
        }
        Ok(())
    }
}

/// The per-axis move state machine (SYSTEM.md "Motion").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum MoveState {
    Idle,
    /// Sent, not yet acknowledged by the device.
    Accepted,
    Moving,
    Homing,
    /// The device reported the axis in position and the settle time has passed.
    Settled,
    Stopped,
    Faulted,
}

/// Where an axis is, with the times the values were true.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct AxisStatus {
    pub axis: Axis,
    /// Degrees or mm.
    pub setpoint: f64,
    pub measured: f64,
    pub homed: bool,
    /// A reset, a stall, a lost link or a fault means the position is not trusted: moves are
    /// refused until the axis is homed again.
    pub needs_home: bool,
    pub state: MoveState,
    /// Device clock of the last position report (us since its boot).
    pub device_time_us: u64,
    /// Host clock of the last position report (ms since the Unix epoch).
    pub host_time_ms: u64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct StageStatus {
    pub link_up: bool,
    pub boot_nonce: Option<u32>,
    pub axes: Vec<AxisStatus>,
    /// Latched device fault bits (firmware_protocol::message::fault).
    pub faults: u8,
    /// How often the port was (re)opened.
    pub connections: u32,
    /// Device resets seen.
    pub resets: u32,
    /// Link counters (both directions; "payload" is message bytes, the rest framing).
    pub link: LinkCounters,
    /// What the device said of itself at the last handshake.
    pub device: Option<DeviceInfo>,
    /// Disagreements between the config and the device (steps per unit, axis kind, travel);
    /// an axis named here refuses to move.
    pub config_errors: Vec<String>,
}

/// The device's identity and its axes, from Identify and AxisInfo.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DeviceInfo {
    pub protocol_version: u8,
    pub firmware_version: String,
    pub boot_nonce: u32,
    pub axis_count: u8,
    pub axes: Vec<DeviceAxis>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DeviceAxis {
    pub firmware_axis: u8,
    /// "rotary" (degrees) or "linear" (mm).
    pub kind: String,
    pub steps_per_unit: f64,
    pub min_steps: i32,
    pub max_steps: i32,
    pub max_velocity_steps: u32,
    pub max_accel_steps: u32,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct LinkCounters {
    pub bytes_sent: u64,
    pub payload_bytes_sent: u64,
    pub bytes_received: u64,
    pub payload_bytes_received: u64,
    pub retransmits: u64,
    pub bad_frames: u64,
    /// Move requests handed to the link (not homes). With the device's own count of moves it
    /// started, `moves_acknowledged <= started <= moves_sent` is exactly-once: a lost move
    /// would break the first, a doubled one the second.
    #[serde(default)]
    pub moves_sent: u64,
    /// Move requests the device acknowledged with `Ok`.
    #[serde(default)]
    pub moves_acknowledged: u64,
}

/// Final positions of a completed move or homing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct MoveReport {
    pub axes: Vec<AxisStatus>,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum StageError {
    #[error("{axis}: {value} is outside the soft limits [{min}, {max}]")]
    SoftLimit {
        axis: Axis,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("{axis}: not a finite position")]
    NotFinite { axis: Axis },
    #[error("{axis} needs homing before it can move")]
    NeedsHome { axis: Axis },
    #[error("{axis} is not an axis of this rig")]
    UnknownAxis { axis: Axis },
    #[error("{axis} is given twice")]
    DuplicateAxis { axis: Axis },
    #[error("the stage link is down")]
    LinkDown,
    #[error("the device was reset; the operation did not complete")]
    DeviceReset,
    #[error("{axis}: the device refused: {reason}")]
    Rejected { axis: Axis, reason: String },
    #[error("{axis} did not reach its target by its deadline")]
    Timeout { axis: Axis },
    #[error("{axis}: {reason}")]
    Faulted { axis: Axis, reason: String },
    #[error("{axis} is busy with another operation")]
    Busy { axis: Axis },
    #[error("the stage driver has shut down")]
    Shutdown,
    #[error("{axis}: the config disagrees with the device: {detail}")]
    ConfigMismatch { axis: Axis, detail: String },
    #[error("the stage has no trigger output: {0}")]
    NoTriggerOutput(String),
}

/// How the stage's trigger output fires in a triggered run (PROTOCOL.md section 5a).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriggerTiming {
    /// Every axis of a step stands still this long before the pulse (the axes' settle time).
    pub settle: std::time::Duration,
    /// The pose is held this long after the edge: the exposure on a global shutter, exposure
    /// and readout on a rolling one.
    pub dwell: std::time::Duration,
    /// The pulse's width.
    pub pulse: std::time::Duration,
}

/// One pulse of the trigger output in a triggered run, as the device reported it.
#[derive(Debug, Clone, PartialEq)]
pub struct TriggerFired {
    /// The step's index in the run.
    pub step: usize,
    /// The device's clock at the edge (us since its boot).
    pub device_time_us: u64,
    /// The low byte of the device's pulse count since the run's setup.
    pub pulse: u8,
    /// Where the step's axes were measured when they stood still for it (degrees or mm).
    pub measured: Vec<(Axis, f64)>,
}

/// Where a triggered run reports its pulses, in order.
pub type TriggerSink = tokio::sync::mpsc::UnboundedSender<TriggerFired>;

/// What the async calls of a [`Stage`] return: boxed, so that the controller can hold any
/// backend as `Arc<dyn Stage>`.
pub type StageFuture<'a, T> = Pin<Box<dyn Future<Output = Result<T, StageError>> + Send + 'a>>;

/// The motor stages. Every call that moves returns when the motion is over: settled, or failed
/// with the reason.
///
/// Ordering contract: a call's command is handed to the device's queue on the future's first
/// poll, in the order of those polls (the serial stage posts it to its port loop there). The
/// controller's stop gate (`acquisition::motion_gate`) relies on it: it polls a command once
/// under the lock that every stop takes, so no operation's command can follow a stop.
pub trait Stage: Send + Sync {
    /// The configured axes (their soft limits, units and speeds).
    fn axes(&self) -> &[AxisConfig];
    /// The configured soft limits of an axis (degrees or mm).
    fn soft_limits(&self, axis: Axis) -> Option<(f64, f64)> {
        self.axes()
            .iter()
            .find(|c| c.axis == axis)
            .map(|c| (c.soft_min, c.soft_max))
    }
    /// The device and its axes, once the link is up and every axis has been described.
    fn identify(&self) -> StageFuture<'_, DeviceInfo>;
    /// Homes the axes; afterwards they are trusted again.
    fn home<'a>(&'a self, axes: &'a [Axis]) -> StageFuture<'a, MoveReport>;
    /// Moves the given axes to absolute positions (degrees or mm), all at once.
    fn move_to<'a>(&'a self, targets: &'a [(Axis, f64)]) -> StageFuture<'a, MoveReport>;
    /// Decelerated stop of every axis.
    fn stop(&self) -> StageFuture<'_, ()>;
    /// Immediate stop, no handshake; the axes need homing afterwards.
    fn emergency_stop(&self);
    /// Clears the device's latched faults (an emergency stop, a stall, a limit, a host
    /// timeout) so that it accepts homing again; the axes still need homing.
    fn clear_faults(&self) -> StageFuture<'_, ()>;
    fn status(&self) -> StageStatus;
    fn subscribe(&self) -> watch::Receiver<StageStatus>;

    /// A triggered run: the stage works through `steps` by itself (each moves its axes
    /// together), pulses its trigger output when each has settled, reports each pulse on
    /// `fired`, and holds the pose for `timing.dwell` before the next; returns when the last
    /// has fired. A stage without a trigger output refuses with
    /// [`StageError::NoTriggerOutput`] (the caller falls back to a software trigger).
    fn run_triggered<'a>(
        &'a self,
        timing: TriggerTiming,
        steps: &'a [Vec<(Axis, f64)>],
        fired: TriggerSink,
    ) -> StageFuture<'a, MoveReport> {
        let _ = (timing, steps, fired);
        Box::pin(async {
            Err(StageError::NoTriggerOutput(
                "this stage backend has none".into(),
            ))
        })
    }
}
