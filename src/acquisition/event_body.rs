//! What an event says: one typed enum, so that `/v1/events` has a schema (OpenAPI components
//! `Event` and `EventBody`), and the publishers cannot drift from it. The SSE event name is the
//! kind; its `data` line is the whole [`super::events::Event`] as JSON.

use super::storage::{StoppedBy, SweepState};
use super::Operation;
use crate::hardware::camera::CameraSettings;
use crate::hardware::stage::{MoveState, StageStatus};
use crate::optics::Axis;
use serde::Serialize;

/// An event's kind and its data.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(tag = "kind", content = "data", rename_all = "snake_case")]
pub enum EventBody {
    /// The link, the latched faults, or an axis's state, homing or trust changed (positions
    /// alone are not events: `GET /v1/status` has them); or the faults were cleared.
    Stage(StageNews),
    /// As `stage`, when a new device fault is latched; or the emergency stop was pressed.
    Fault(StageNews),
    /// A move or homing started or ended (the operation as `GET /v1/operations/{id}` shows it).
    Operation(Operation),
    /// A sweep started, stored a frame, ended, was found interrupted at start-up, or was deleted.
    Sweep(SweepNews),
    /// Frames were sent again or arrived damaged in the last period (at most one a period).
    Link(LinkNews),
    /// The motion lease was taken or given back.
    Lease(LeaseNews),
    /// The camera stopped or resumed delivering, lost a frame, or took new settings.
    Camera(CameraNews),
}

impl EventBody {
    /// The SSE event name.
    pub fn kind(&self) -> &'static str {
        match self {
            EventBody::Stage(_) => "stage",
            EventBody::Fault(_) => "fault",
            EventBody::Operation(_) => "operation",
            EventBody::Sweep(_) => "sweep",
            EventBody::Link(_) => "link",
            EventBody::Lease(_) => "lease",
            EventBody::Camera(_) => "camera",
        }
    }
}

/// The stage's state as events report it, or a stop or clear.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum StageNews {
    Summary(StageSummary),
    /// Always true.
    FaultsCleared {
        faults_cleared: bool,
    },
    /// Always true.
    EmergencyStop {
        emergency_stop: bool,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct StageSummary {
    pub link_up: bool,
    /// Latched device fault bits.
    pub faults: u8,
    /// Device resets seen.
    pub resets: u32,
    pub axes: Vec<AxisSummary>,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct AxisSummary {
    pub axis: Axis,
    pub state: MoveState,
    pub homed: bool,
    pub needs_home: bool,
    /// Where the device last reported the axis when the event was made (degrees or mm): a
    /// move's end carries where it ended. Null before the device has reported it.
    pub measured: Option<f64>,
}

impl StageSummary {
    pub fn of(s: &StageStatus) -> StageSummary {
        StageSummary {
            link_up: s.link_up,
            faults: s.faults,
            resets: s.resets,
            axes: s
                .axes
                .iter()
                .map(|a| AxisSummary {
                    axis: a.axis,
                    state: a.state,
                    homed: a.homed,
                    needs_home: a.needs_home,
                    measured: a.measured.is_finite().then_some(a.measured),
                })
                .collect(),
        }
    }

    /// The same link, faults, resets and axis states, whatever the positions: a stage event is
    /// news of a change of state, not of every position report.
    pub fn same_state(&self, other: &StageSummary) -> bool {
        self.link_up == other.link_up
            && self.faults == other.faults
            && self.resets == other.resets
            && self.axes.len() == other.axes.len()
            && self.axes.iter().zip(&other.axes).all(|(a, b)| {
                (a.axis, a.state, a.homed, a.needs_home) == (b.axis, b.state, b.homed, b.needs_home)
            })
    }
}

/// `deleted`: the sweep's directory is gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Deleted {
    Deleted,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum SweepNews {
    /// A frame was stored (`state` is `running`).
    Progress {
        id: String,
        state: SweepState,
        frames: usize,
        planned_frames: usize,
    },
    /// The sweep started (`state` is `running`).
    Started {
        id: String,
        state: SweepState,
        planned_frames: usize,
    },
    /// The sweep ended: completed, failed or cancelled.
    Ended {
        id: String,
        state: SweepState,
        frames: usize,
        planned_frames: usize,
        error: Option<String>,
        stopped_by: Option<StoppedBy>,
    },
    /// Found running at start-up and marked interrupted (`recovered` is always true).
    Recovered {
        id: String,
        state: SweepState,
        recovered: bool,
    },
    Deleted {
        id: String,
        state: Deleted,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct LinkNews {
    /// In the last period.
    pub retransmits: u64,
    pub bad_frames: u64,
    pub period_s: f64,
    /// Since the daemon started.
    pub retransmits_total: u64,
    pub bad_frames_total: u64,
}

/// Whether the motion lease is held.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LeaseState {
    Held,
    Free,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct LeaseNews {
    /// Who holds it (when held).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub holder: Option<String>,
    pub state: LeaseState,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum CameraNews {
    /// Stopped delivering (`delivering` false), with the reason.
    Failing { delivering: bool, error: String },
    /// Delivering again (`delivering` true).
    Delivering { delivering: bool },
    /// A frame was lost and is being captured again (`retrying` true).
    FrameLost { frame_lost: String, retrying: bool },
    /// New settings, as applied.
    Settings { settings: CameraSettings },
}
