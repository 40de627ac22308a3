//! Frame memory the daemon owns and lends to Aravis's stream (feature `aravis`), so that a frame
//! is handed on without a copy.
//!
//! Aravis's own buffers (`arv_buffer_new_allocate`) can only be read out by copying
//! (`arv_buffer_get_image_data` through the bindings), and that copy was the frame loop's main
//! cost beyond receiving: in the frame-rate figures of tests/aravis_frame_rate.rs (two runs against
//! three, one machine, 2026-12-24) the receiving process spent 555-570 us of CPU per 1024 x 1024
//! frame copying and 283-403 us lending, 158-169 us and 112-142 us per 512 x 512 frame. Here each
//! buffer is built over a `Vec` of ours (`arv_buffer_new_full` with preallocated memory); when
//! Aravis returns it complete, the `Vec` becomes the frame's image and a fresh one is lent in its
//! place.
//!
//! Ownership: the `Vec` lives in a box that is the buffer's user data, freed by the buffer's
//! destroy notify, so a buffer Aravis drops (the stream torn down with buffers queued) frees its
//! memory. Taking the frame leaves the box empty. Aravis writes into a buffer only while the
//! stream holds it (queued or filling); one that has been popped is the caller's alone.

use super::camera::{CameraError, FrameImage, PixelFormat};
use aravis::glib::prelude::ObjectType;
use aravis::glib::translate::from_glib_full;
use aravis::{Buffer, BufferStatus};
use std::ffi::c_void;

/// The memory under one lent buffer, typed as the image it will become: a Mono16 frame must be
/// a `Vec<u16>` from its allocation on (a `Vec<u8>` cannot be turned into one).
enum Pixels {
    Mono8(Vec<u8>),
    Mono16(Vec<u16>),
}

impl Pixels {
    /// Where the memory starts, and the bytes of one pixel.
    fn base(&mut self) -> (*mut u8, usize) {
        match self {
            Pixels::Mono8(v) => (v.as_mut_ptr(), 1),
            Pixels::Mono16(v) => (v.as_mut_ptr().cast(), 2),
        }
    }
}

/// A buffer's user data: the memory, until the frame is taken.
type Lent = Option<Pixels>;

/// The buffer's destroy notify: frees the box (and the memory, if the frame was never taken).
unsafe extern "C" fn free_lent(user_data: *mut c_void) {
    // SAFETY: `user_data` is the `Box<Lent>` leaked in `lend`, and Aravis calls this once,
    // when the buffer is finalized.
    drop(unsafe { Box::from_raw(user_data.cast::<Lent>()) });
}

/// A stream buffer over fresh memory of ours, `payload` bytes, for frames of `format`.
pub fn lend(payload: usize, format: PixelFormat) -> Buffer {
    let mut pixels = match format {
        PixelFormat::Mono8 => Pixels::Mono8(Vec::with_capacity(payload)),
        PixelFormat::Mono16 => Pixels::Mono16(Vec::with_capacity(payload.div_ceil(2))),
    };
    let data: *mut c_void = pixels.base().0.cast();
    // The heap memory stays where it is when the `Vec` moves into the box.
    let user_data = Box::into_raw(Box::new(Some(pixels))).cast::<c_void>();
    // SAFETY: `data` is valid for `payload` bytes (the capacity above) for as long as the box
    // holds the `Vec`; Aravis never writes past the size it is given (a larger frame is a
    // SizeMismatch). The box is the user data, freed once by `free_lent`. The buffer is
    // returned with a full reference, as `from_glib_full` takes it.
    unsafe {
        from_glib_full(aravis_sys::arv_buffer_new_full(
            payload,
            data,
            user_data,
            Some(free_lent),
        ))
    }
}

/// The image of a buffer Aravis returned as a success, taking the lent memory (the buffer is
/// then empty, and must be replaced by a fresh [`lend`] rather than pushed back).
pub fn take_image(buffer: &Buffer) -> Result<FrameImage, CameraError> {
    let fail = |m: String| CameraError::Backend(m);
    if buffer.status() != BufferStatus::Success {
        return Err(fail(format!("a buffer of status {:?}", buffer.status())));
    }
    let (w, h) = (
        buffer.image_width().max(0) as usize,
        buffer.image_height().max(0) as usize,
    );
    let format = buffer.image_pixel_format();
    let mut received = 0usize;
    // SAFETY: a live buffer (we hold a reference); the call only reads its fields.
    let image = unsafe { aravis_sys::arv_buffer_get_image_data(buffer.as_ptr(), &mut received) };
    // SAFETY: see `lent_memory`: a buffer Aravis returned is the caller's alone.
    let Some(lent) = (unsafe { lent_memory(buffer).as_mut() }) else {
        return Err(fail("a stream buffer that is not one of ours".into()));
    };
    let Some(mut pixels) = lent.take() else {
        return Err(fail("a stream buffer whose frame was already taken".into()));
    };
    // The image must start at the memory's start (a single-part payload: GigE Vision's and
    // USB3 Vision's image payloads) and lie within what Aravis wrote.
    let (base, bytes_per_px) = pixels.base();
    let len = w * h;
    if !std::ptr::eq(image.cast_const(), base.cast_const()) || len * bytes_per_px > received {
        return Err(fail(format!(
            "a {w} x {h} image that is not the whole of its buffer ({received} bytes received)"
        )));
    }
    let (w, h) = (w as u32, h as u32);
    match (pixels, format) {
        (Pixels::Mono8(mut v), f) if f == aravis::PixelFormat::MONO_8 => {
            // SAFETY: a buffer completes (Success) only when every packet of the frame has been
            // copied into it, block after block from its start (arvgvstream.c,
            // arvuvstream.c), and the bytes written are the `received` counted; the first `len`
            // of them are initialised, within the capacity.
            unsafe { v.set_len(len) };
            image::GrayImage::from_raw(w, h, v)
                .map(FrameImage::Mono8)
                .ok_or_else(|| fail("a Mono8 buffer of the wrong size".into()))
        }
        (Pixels::Mono16(mut v), f) if f == aravis::PixelFormat::MONO_16 => {
            // SAFETY: as for Mono8: `2 len` bytes written from the start, within the capacity.
            unsafe { v.set_len(len) };
            // The wire is little-endian (GenICam Mono16); a no-op on little-endian hosts.
            v.iter_mut().for_each(|p| *p = u16::from_le(*p));
            image::ImageBuffer::from_raw(w, h, v)
                .map(FrameImage::Mono16)
                .ok_or_else(|| fail("a Mono16 buffer of the wrong size".into()))
        }
        (_, f) => Err(fail(format!(
            "a frame of pixel format 0x{:08x} in a buffer lent for another",
            f.raw()
        ))),
    }
}

/// Whether the buffer still holds its lent memory (its frame was not taken), so that it can be
/// pushed back to the stream as it is.
pub fn still_lent(buffer: &Buffer) -> bool {
    // SAFETY: see `lent_memory`: a buffer the camera popped is the camera's alone.
    unsafe { lent_memory(buffer).as_ref() }.is_some_and(|lent| lent.is_some())
}

/// A buffer's lent memory (its user data): the `Box<Lent>` of [`lend`], alive until the buffer
/// is finalized; null for a buffer not made there. Reading it through the pointer is sound
/// while the caller is the buffer's only user (a buffer Aravis returned, not one queued).
fn lent_memory(buffer: &Buffer) -> *mut Lent {
    // SAFETY: a live buffer (the caller holds a reference); the call only reads its field.
    unsafe { aravis_sys::arv_buffer_get_user_data(buffer.as_ptr()) }.cast::<Lent>()
}
