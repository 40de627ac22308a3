//! scheim-sim: the simulated Scheimpflug rig.
//!
//! It is the independent ground truth of the project: [`raytrace`] follows rays through an ideal
//! thick lens built from its principal planes and never calls, or copies, the closed forms of
//! the daemon's `optics` module. Stage firmware and the rendering camera join it (issues 3, 5).

pub mod raytrace;
