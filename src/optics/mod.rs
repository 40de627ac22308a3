//! Pure optics of a Scheimpflug camera: no IO, no async, no hardware.
//!
//! Conventions are those of `shared/design/OPTICS.md`: camera frame {C} with +z along the light
//! and its origin at the lens pivot, mm everywhere, radians inside (degrees only in the serde
//! forms), rotations `Rx(ax) * Ry(ay)`.
//!
//! * [`lens`], [`pose`], [`sensor`]: the inputs.
//! * [`imaging`]: the forward model (seed 000 Eq. 3.27, conjugates, plane maps) and the batched
//!   [`imaging::Projector`].
//! * [`blur`], [`dof`]: exact blur spots and the depth-of-field wedge.
//! * [`rig`]: a rig's axes against the model's pose (what a calibration measures).
//! * [`solve`]: poses that put the plane of sharp focus where it is asked for.
//! * [`volume`]: coverage and sweep planning for an iris capture volume.

pub mod blur;
pub mod dof;
pub mod error;
pub mod frames;
pub mod imaging;
pub mod lens;
pub mod plane;
pub mod pose;
pub mod rig;
pub mod sensor;
pub mod solve;
pub mod volume;
pub mod wire;

pub use blur::{blur_spot, BlurEllipse};
pub use error::InvalidInput;
pub use imaging::{Imaging, LineImage, Projector};
pub use lens::{Lens, LensDatasheet};
pub use plane::{Line, Plane, PlaneSpec};
pub use pose::{Axis, AxisLimits, AxisSet, Limits, Pose};
pub use rig::{RigGeometry, RigOptics};
pub use sensor::SensorGrid;
pub use solve::{solve_focus, FocusProblem, FocusSolution, FocusTarget};
pub use volume::{plan_volume, CaptureVolume, Coverage, SweepPlan, VolumePlan, VolumeProblem};
