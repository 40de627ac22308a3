//! The serial protocol between scheimd and the stage firmware (issue 5). `no_std`, no allocation
//! in the codec. Not written yet: this crate reserves its place in the workspace so that the
//! daemon, the simulator and real firmware will share one implementation.
#![no_std]
