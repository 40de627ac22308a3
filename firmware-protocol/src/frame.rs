//! Framing: `LEN SEQ PAYLOAD.. CRC_HI CRC_LO SYNC` (PROTOCOL.md, "Frames").
//!
//! `LEN` counts the whole frame, 5 to [`MAX_FRAME`] bytes. `SEQ` is `0x10 | flags | seq`, seq in
//! the low 4 bits. The CRC ([`crate::crc::crc16`]) covers `LEN`, `SEQ` and the payload. `SYNC` is
//! 0x7E. A decoder that meets a bad length, a bad `SEQ` marker, a bad CRC or a missing sync byte
//! drops bytes up to and including the next 0x7E and starts again.

use crate::crc::crc16;

pub const SYNC: u8 = 0x7E;
/// Smallest frame: LEN, SEQ, CRC (2), SYNC.
pub const MIN_FRAME: usize = 5;
/// Largest frame, so that both ends need only this much buffer.
pub const MAX_FRAME: usize = 64;
pub const MAX_PAYLOAD: usize = MAX_FRAME - MIN_FRAME;

/// Bits of the SEQ byte.
pub const SEQ_MARKER: u8 = 0x10;
pub const SEQ_MASK: u8 = 0x0F;
/// Host to device: re-synchronise; the device takes this frame's seq as the expected one.
pub const FLAG_SYNC: u8 = 0x20;
/// Host to device: outside the sequence (emergency stop); executed at once, never acknowledged
/// in the sequence.
pub const FLAG_UNSEQUENCED: u8 = 0x40;

/// The header fields of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Host to device: this frame's sequence number. Device to host: the next sequence number
    /// the device expects (its acknowledgement).
    pub seq: u8,
    pub sync: bool,
    pub unsequenced: bool,
}

impl Header {
    pub fn seq(seq: u8) -> Header {
        Header {
            seq: seq & SEQ_MASK,
            sync: false,
            unsequenced: false,
        }
    }

    fn byte(&self) -> u8 {
        SEQ_MARKER
            | (self.seq & SEQ_MASK)
            | if self.sync { FLAG_SYNC } else { 0 }
            | if self.unsequenced {
                FLAG_UNSEQUENCED
            } else {
                0
            }
    }

    fn from_byte(b: u8) -> Option<Header> {
        // Bit 7 clear, bit 4 set, and not both flags: so the sync byte 0x7E is never a SEQ.
        if b & 0x90 != SEQ_MARKER
            || b & (FLAG_SYNC | FLAG_UNSEQUENCED) == FLAG_SYNC | FLAG_UNSEQUENCED
        {
            return None;
        }
        Some(Header {
            seq: b & SEQ_MASK,
            sync: b & FLAG_SYNC != 0,
            unsequenced: b & FLAG_UNSEQUENCED != 0,
        })
    }
}

/// Writes one frame into `out`; returns its length, or `None` if the payload is too long or `out`
/// too small.
pub fn encode_frame(header: Header, payload: &[u8], out: &mut [u8]) -> Option<usize> {
    let len = payload.len() + MIN_FRAME;
    if len > MAX_FRAME || out.len() < len {
        return None;
    }
    out[0] = len as u8;
    out[1] = header.byte();
    out[2..2 + payload.len()].copy_from_slice(payload);
    let crc = crc16(&out[..len - 3]);
    out[len - 3] = (crc >> 8) as u8;
    out[len - 2] = crc as u8;
    out[len - 1] = SYNC;
    Some(len)
}

/// Why bytes were discarded (for link statistics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    BadLength,
    BadSeqByte,
    BadCrc,
    MissingSync,
}

/// Streaming frame decoder: feed bytes, get whole frames. No allocation.
///
/// On any bad field it drops the bytes up to and including the first sync byte after the start
/// of the bad frame (or just that frame's first byte when no sync byte is buffered yet) and
/// parses again from there, so that a frame whose length or sync byte was corrupted does not
/// swallow the good frames behind it.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    buf: [u8; MAX_FRAME],
    len: usize,
    pub errors: u32,
    pub frames: u32,
    pub last_error: Option<FrameError>,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        FrameDecoder::new()
    }
}

impl FrameDecoder {
    pub const fn new() -> FrameDecoder {
        FrameDecoder {
            buf: [0; MAX_FRAME],
            len: 0,
            errors: 0,
            frames: 0,
            last_error: None,
        }
    }

    /// Feeds bytes; calls `on_frame(header, payload)` for every valid frame completed.
    pub fn feed(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Header, &[u8])) {
        for &b in bytes {
            self.buf[self.len] = b;
            self.len += 1;
            self.parse(&mut on_frame);
        }
    }

    fn parse(&mut self, on_frame: &mut impl FnMut(Header, &[u8])) {
        loop {
            if self.len == 0 {
                return;
            }
            if self.buf[0] == SYNC {
                // Idle sync bytes between frames are allowed.
                self.drop_front(1);
                continue;
            }
            let want = self.buf[0] as usize;
            if !(MIN_FRAME..=MAX_FRAME).contains(&want) {
                self.resync(FrameError::BadLength);
                continue;
            }
            if self.len >= 2 && Header::from_byte(self.buf[1]).is_none() {
                self.resync(FrameError::BadSeqByte);
                continue;
            }
            if self.len < want {
                return;
            }
            if self.buf[want - 1] != SYNC {
                self.resync(FrameError::MissingSync);
                continue;
            }
            let crc = ((self.buf[want - 3] as u16) << 8) | self.buf[want - 2] as u16;
            if crc16(&self.buf[..want - 3]) != crc {
                self.resync(FrameError::BadCrc);
                continue;
            }
            self.frames += 1;
            if let Some(header) = Header::from_byte(self.buf[1]) {
                on_frame(header, &self.buf[2..want - 3]);
            }
            self.drop_front(want);
        }
    }

    /// Drops through the first sync byte after the start of the buffer, or, when none is
    /// buffered, the first byte alone, and lets `parse` start again on what is left.
    fn resync(&mut self, e: FrameError) {
        self.errors += 1;
        self.last_error = Some(e);
        match self.buf[1..self.len].iter().position(|&b| b == SYNC) {
            Some(i) => self.drop_front(i + 2),
            None => self.drop_front(1),
        }
    }

    fn drop_front(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec;

    fn decode_all(bytes: &[u8]) -> (usize, usize) {
        let mut d = FrameDecoder::new();
        let mut ok = 0;
        d.feed(bytes, |_, _| ok += 1);
        (ok, d.errors as usize)
    }

    #[test]
    fn round_trip_and_resync_after_garbage() {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_frame(Header::seq(3), &[1, 2, 3], &mut buf).unwrap();
        let mut stream = vec![0x00, 0xFF, 0x13, 0x42, SYNC];
        stream.extend_from_slice(&buf[..n]);
        stream.extend_from_slice(&[0x09, 0x10, 0x55]);
        stream.push(SYNC);
        stream.extend_from_slice(&buf[..n]);
        let (ok, errors) = decode_all(&stream);
        assert_eq!(ok, 2);
        assert!(errors >= 2);
    }

    #[test]
    fn corrupted_byte_is_caught() {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_frame(Header::seq(7), &[9, 8, 7, 6], &mut buf).unwrap();
        for i in 0..n {
            for bit in 0..8 {
                let mut f = buf;
                f[i] ^= 1 << bit;
                let mut stream = f[..n].to_vec();
                for _ in 0..7 {
                    stream.extend_from_slice(&buf[..n]);
                }
                let mut d = FrameDecoder::new();
                let mut good = 0;
                d.feed(&stream, |_, payload| {
                    assert_eq!(payload, &[9, 8, 7, 6]);
                    good += 1;
                });
                // The corrupted copy is never accepted, and the clean ones behind it are (a
                // corrupted length holds them until enough bytes arrive to show it is wrong).
                assert_eq!(good, 7, "byte {i} bit {bit}");
            }
        }
    }
}
