//! Hardware behind traits (embedded-hal style): the motor stages today, the camera with issue 3.
//! The simulator is one more implementation, reached through the same serial path as a real rig.

#[cfg(feature = "aravis")]
pub mod aravis_buffers;
#[cfg(feature = "aravis")]
pub mod aravis_camera;
pub mod camera;
pub mod motion;
pub mod serial_stage;
pub mod sim_camera;
pub mod sim_rig;
pub mod stage;
#[cfg(feature = "v4l2")]
pub mod v4l2_camera;

pub use camera::{
    Camera, CameraError, CameraSettings, Frame, FrameImage, PixelFormat, Shutter, TriggerInput,
    TriggerMode,
};
pub use serial_stage::SerialStage;
pub use sim_camera::SimCamera;
pub use stage::{
    AxisConfig, AxisStatus, DeviceAxis, DeviceInfo, MoveReport, MoveState, Stage, StageError,
    StageFuture, StageStatus,
};

/// Host clock for the `host_time_ms` of positions and frames: ms since the Unix epoch.
pub fn host_time_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}
