//! The request and response types that scheimd serves, and the handlers that turn one into the
//! other. The `scheimd optics` CLI calls these handlers today; the REST routes will call the same
//! ones, so the CLI and the API cannot drift apart.

pub mod error;
pub mod optics;
pub mod server;

pub use error::ApiError;
