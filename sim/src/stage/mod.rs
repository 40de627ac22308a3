//! The simulated stage: stepper axes ([`axis`]), the firmware that runs them behind the protocol
//! ([`firmware`]) with its trigger output ([`trigger`]), and the loop that serves it on a pty
//! with fault injection ([`serve`]), as a process or on a thread of the daemon's
//! ([`in_process`]).

pub mod axis;
pub mod firmware;
pub mod in_process;
pub mod serve;
pub mod trigger;
