//! Optional fields that, when given, must hold a value: `null` is refused, as the schema says.
//!
//! serde reads `null` into an `Option` as `None`, so `{"lens_tilt_deg": null}` would be a move
//! that names no axis, and a schema that allows `null` would have to allow it. Fields declared
//! `#[serde(default, deserialize_with = "present::value")]` and `#[schemars(with = "T")]` are
//! absent or a `T`, never `null`.

use serde::{Deserialize, Deserializer};

/// `Some` of the value; `null` is an error ("invalid type: null").
pub fn value<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}
