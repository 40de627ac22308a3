//! scheimd: the controller of a motorized Scheimpflug iris camera.
//!
//! See ARCHITECTURE.md for the map. Dependency direction: `api -> acquisition -> hardware,
//! optics`; `optics` depends on nothing of ours.

// `!(x > 0.0)` is how this code says "not a positive number, NaN included"; the lint's
// suggested `partial_cmp` form hides exactly that intent.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod acquisition;
pub mod api;
pub mod bench;
pub mod bench_daemon;
pub mod calibration;
pub mod config;
pub mod hardware;
/// The plain HTTP/1.1 client the soak and the daemon benchmark drive the API with.
pub mod loopback;
pub mod optics;
pub mod quality;
pub mod rig;
pub mod serve;
pub mod service;
pub mod soak;
pub mod utc;
