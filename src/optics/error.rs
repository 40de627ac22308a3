//! The one error type of the optics: a bad input, named by its field.

use thiserror::Error;

/// An input the optics cannot work with. `field` is the JSON path of the offending value as the
/// API and CLI spell it (`lens.focal_length_mm`, `pose.sensor_distance_mm`, ...), so that a
/// client can point at the field without parsing prose.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {message}")]
pub struct InvalidInput {
    pub field: String,
    pub message: String,
}

impl InvalidInput {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, InvalidInput>;

/// `Ok` if `v` is finite, else an error naming `field`.
pub fn finite(field: &str, v: f64) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(InvalidInput::new(
            field,
            format!("must be a finite number, got {v}"),
        ))
    }
}

/// `Ok` if `v` is finite and > 0.
pub fn positive(field: &str, v: f64) -> Result<f64> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(InvalidInput::new(field, format!("must be > 0, got {v}")))
    }
}
