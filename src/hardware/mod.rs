//! Hardware behind traits (embedded-hal style): the motor stages today, the camera with issue 3.
//! The simulator is one more implementation, reached through the same serial path as a real rig.

pub mod serial_stage;
pub mod sim_rig;
pub mod stage;

pub use serial_stage::SerialStage;
pub use stage::{
    AxisConfig, AxisStatus, DeviceAxis, DeviceInfo, MoveReport, MoveState, Stage, StageError,
    StageStatus,
};
