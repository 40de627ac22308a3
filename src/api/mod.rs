//! The request and response types that scheimd serves, and the handlers that turn one into the
//! other. The `scheimd optics` CLI calls these handlers today; the REST routes will call the same
//! ones, so the CLI and the API cannot drift apart.

pub mod camera;
pub mod error;
pub mod events;
pub mod openapi;
pub mod optics;
pub mod server;
pub mod sweeps;

pub use error::ApiError;
