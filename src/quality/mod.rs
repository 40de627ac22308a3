//! What the pixels of a sweep say: pure functions of images (and, for registration and depth,
//! of the model's poses), no I/O.
//!
//! - [`focus`]: the focus measure, whole frame and tiles (Tenengrad, normalised).
//! - [`iris`]: the pupil and the limbus as circles, ISO/IEC 19794-6's grade, the ring's focus.
//! - [`register`]: each frame's homography to a reference frame, from the model.
//! - [`align`]: the model's registration checked on the pixels, corrected where they disagree.
//! - [`stack`]: a frame warped to the reference, each pixel's focus peak over the frames.
//! - [`focus_rows`]: the per-pixel focus measure of a stack's frames, row by row.
//! - [`pyramid`]: Gaussian and Laplacian pyramids and their blend.
//! - [`composite`]: the all-in-focus composite and the index map.
//! - [`depth`]: depth from focus, the peaks through the model.
//! - [`refine`]: depth refined generatively: the composite blurred as the model says each frame saw it.

pub mod align;
pub mod composite;
pub mod depth;
pub mod focus;
pub mod focus_rows;
pub mod iris;
pub mod pyramid;
pub mod refine;
pub mod register;
pub mod stack;
