//! What the pixels of a frame say, without the model: pure functions of an image.
//!
//! - [`focus`]: the focus measure, whole frame and tiles (Tenengrad, normalised).

pub mod focus;
