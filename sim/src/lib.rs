//! scheim-sim: the simulated Scheimpflug rig.
//!
//! It is the independent ground truth of the project: [`raytrace`] follows rays through an ideal
//! thick lens built from its principal planes (with, optionally, the chief-ray aberrations of
//! [`aberration`]: seed 001's moving entrance pupil, radial distortion) and never calls, or
//! copies, the closed forms of the daemon's `optics` module. [`stage`] is the stage firmware: stepper axes behind the real
//! protocol (`firmware-protocol`) on a real pty, with fault injection. The camera joins it with
//! issue 3.

pub mod aberration;
pub mod camera;
pub mod cli;
pub mod raytrace;
pub mod stage;
