//! Calibration: the rig's true lens, sensor and axis zeros from views of a chessboard (seed 001,
//! Kumar & Ahuja, pupil-centric calibration with a moving entrance pupil). Pure: corners and
//! stage poses in, parameters, uncertainties and a report out; no IO.
//!
//! - [`model`]: the camera model, seed 001 Eq. 4-11 in OPTICS.md's frames with the rig's axes in
//!   it, generic over [`jet::Real`];
//! - [`jet`]: forward-mode derivatives, the model's exact Jacobian;
//! - [`init`]: the linear start (board poses from homographies through the nominal rig);
//! - [`solve`]: Levenberg-Marquardt, covariance, observability, the report;
//! - [`profile`]: a solved calibration read back as the rig the optics use.

pub mod best_focus;
pub mod coverage;
pub mod detect;
pub mod init;
pub mod jet;
pub mod model;
pub mod plan;
pub mod profile;
pub mod solve;

pub use model::{BoardPose, Nominal, Param, RIG_PARAMS};
pub use solve::{calibrate, CameraModel, Fit};

use crate::optics::Pose;

/// A chessboard: `inner_corners` [columns, rows] and the square's side (mm). Corner `id = r *
/// columns + c` (row-major from the board's first inner corner, as the detector numbers them)
/// sits at `((c - (columns - 1) / 2) s, (r - (rows - 1) / 2) s, 0)` in the board's frame:
/// centred, as the simulator's chessboard target is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    pub inner_corners: [u32; 2],
    pub square_mm: f64,
}

impl Board {
    pub fn corners(&self) -> usize {
        self.inner_corners[0] as usize * self.inner_corners[1] as usize
    }

    /// Corner `id` in the board's frame (mm).
    pub fn corner(&self, id: usize) -> [f64; 3] {
        let cols = self.inner_corners[0] as usize;
        let rows = self.inner_corners[1] as usize;
        let (c, r) = ((id % cols) as f64, (id / cols) as f64);
        [
            (c - (cols as f64 - 1.0) / 2.0) * self.square_mm,
            (r - (rows as f64 - 1.0) / 2.0) * self.square_mm,
            0.0,
        ]
    }
}

/// One view: where the stage said its axes were, the board's corners found in the frame (by
/// id; `None` where a corner was not found), and which placement of the board it saw.
///
/// Views of one placement share its pose: the board stands still while the stage moves. That
/// is what makes a narrow-field rig's geometry observable: with a board pose of its own, each
/// view's image could come from any rigid move of the whole camera, and a 150 mm lens's 2 deg
/// field is so nearly affine that the pivot pixel, the sensor's tilt and the pupil's offset
/// hide in those moves; one board seen from several axis positions pins how the image moves
/// with each axis, which is the rig's geometry itself (OPTICS.md, thesis 3.7's parallax).
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub axes: Pose,
    pub corners_px: Vec<Option<[f64; 2]>>,
    /// The board's placement (views with the same number share a pose).
    pub placement: usize,
    /// The stage was at the board centre's best focus (a focal sweep's sharpest frame): the
    /// centre's sharp image lies on the sensor, which pins the lens-to-sensor distance that the
    /// corners alone know only to about 0.1 mm on a long lens (`model::defocus_in`).
    pub in_focus: bool,
}
