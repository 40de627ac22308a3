//! The serial protocol between scheimd and the stage firmware, specified byte for byte in
//! PROTOCOL.md. `no_std`, no allocation: framing with CRC and resync ([`frame`]), messages
//! ([`message`]), and the two sans-IO endpoints, [`host::Host`] and [`device::Device`], which are
//! fed bytes and time and hand back bytes and events, so that loss, corruption and resets can be
//! tested deterministically.
#![no_std]

#[cfg(test)]
extern crate std;

pub mod crc;
pub mod device;
pub mod frame;
pub mod host;
pub mod message;
pub mod ring;

/// The protocol version IdentifyReply reports.
pub const PROTOCOL_VERSION: u8 = 1;

/// Most sequenced frames the host keeps unanswered. Sequence numbers are 4 bits; the device
/// recognises duplicates up to `2 * WINDOW` behind, which must stay below 16.
pub const WINDOW: usize = 4;
