//! The simulated camera: scenes ([`scene`]), the physically based renderers ([`render`]) and
//! the sensor's electronics ([`photometry`]).

pub mod bench;
pub mod cli;
pub mod measure;
pub mod photometry;
pub mod render;
pub mod scene;
