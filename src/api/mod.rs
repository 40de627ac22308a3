//! The REST API (SYSTEM.md "HTTP API conventions") and the request and response types the CLI
//! shares with it.
//!
//! Where a reader starts: [`routes`], the table every route, its layers and the OpenAPI document
//! come from. Layout, leaf-first: [`error`], [`json`] (with [`strict`]), [`state`], [`live`],
//! [`targets`], [`guard`] and [`idempotency`] import no handler; the resource modules
//! ([`status`], [`stage`], [`lease`], [`optics`] with its [`optics::http`], [`camera`],
//! [`sweeps`], [`events`], [`metrics`], [`openapi`], [`sim`]) hold their handlers beside their request
//! types and import only the leaves; only [`routes`] names every handler.

pub mod autofocus;
pub mod best_frame;
pub mod calibration;
pub mod calibration_session;
pub mod camera;
pub mod error;
pub mod events;
pub mod focus_search;
pub mod guard;
pub mod idempotency;
pub mod json;
pub mod lease;
pub mod live;
pub mod metrics;
pub mod openapi;
pub mod optics;
pub mod present;
pub mod products;
pub mod routes;
pub mod sim;
pub mod stage;
pub mod state;
pub mod status;
pub mod strict;
pub mod sweeps;
pub mod targets;
pub mod web;

pub use error::ApiError;
pub use routes::router;
pub use state::{AppState, Security};
