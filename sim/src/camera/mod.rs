//! The simulated camera: scenes ([`scene`]) and the physically based renderer ([`render`]).

pub mod cli;
pub mod render;
pub mod scene;
