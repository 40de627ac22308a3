//! The simulated stage: stepper axes ([`axis`]), the firmware that runs them behind the protocol
//! ([`firmware`]), and the loop that serves it on a pty with fault injection ([`serve`]).

pub mod axis;
pub mod firmware;
pub mod serve;
pub mod trigger;
