//! The rigs `scheimd serve` runs: the built-in simulated one ([`sim`]) and one described by a
//! config ([`config`]).

pub mod config;
pub mod sim;

pub use config::{from_config, Running};
pub use sim::{sim_lens, sim_scene, SimRig, SimRigOptions};
