//! A sweep frame's file, describing itself: a frame copied out of its sweep's directory still
//! says what it is. TIFF: the frame's manifest record as JSON in ImageDescription, DateTime
//! (UTC, of the frame's reception), Software (`scheimd` and its version), Make, Model and the
//! camera's serial (as the EXIF BodySerialNumber tag), and the resolution from the sensor's
//! pixel pitch (pixels per centimetre). PNG: the same in tEXt chunks (`Description`,
//! `Creation Time`, `Software`, `Source`) and the pitch as pHYs (pixels per metre). 8-bit frames
//! stay 8-bit, 16-bit stay 16-bit.

use crate::acquisition::storage::FrameFormat;
use crate::hardware::camera::{CameraInfo, FrameImage};
use std::io::Cursor;

/// What a frame's file says of itself besides its pixels.
pub struct FrameTags<'a> {
    /// The frame's manifest record, as JSON.
    pub record_json: &'a str,
    /// When the frame was received (ms since the Unix epoch).
    pub host_time_ms: u64,
    pub camera: &'a CameraInfo,
    /// The sensor's pixel pitch (um).
    pub pixel_pitch_um: f64,
}

/// The EXIF tag of the camera body's serial number (TIFF readers show it by this number).
pub const BODY_SERIAL_NUMBER: u16 = 0xA431;

pub fn encode_tagged(
    image: &FrameImage,
    format: FrameFormat,
    tags: &FrameTags,
) -> Result<Vec<u8>, String> {
    match format {
        FrameFormat::Tiff => tiff_bytes(image, tags).map_err(|e| format!("TIFF: {e}")),
        FrameFormat::Png => png_bytes(image, tags).map_err(|e| format!("PNG: {e}")),
    }
}

fn software() -> String {
    format!("scheimd {}", env!("CARGO_PKG_VERSION"))
}

fn tiff_bytes(image: &FrameImage, tags: &FrameTags) -> tiff::TiffResult<Vec<u8>> {
    use tiff::encoder::{colortype, Rational, TiffEncoder};
    use tiff::tags::{ResolutionUnit, Tag};
    let mut out = Cursor::new(Vec::new());
    let mut encoder = TiffEncoder::new(&mut out)?;
    // Pixels per centimetre, to a thousandth.
    let per_cm = Rational {
        n: (1e7 / tags.pixel_pitch_um).round() as u32,
        d: 1000,
    };
    let datetime = crate::utc::tiff_datetime(tags.host_time_ms / 1000);
    macro_rules! write {
        ($color:ty, $img:expr) => {{
            let mut tiff = encoder.new_image::<$color>($img.width(), $img.height())?;
            let dir = tiff.encoder();
            dir.write_tag(Tag::ImageDescription, tags.record_json)?;
            dir.write_tag(Tag::DateTime, datetime.as_str())?;
            dir.write_tag(Tag::Software, software().as_str())?;
            dir.write_tag(Tag::Make, tags.camera.vendor.as_str())?;
            dir.write_tag(Tag::Model, tags.camera.model.as_str())?;
            dir.write_tag(
                Tag::Unknown(BODY_SERIAL_NUMBER),
                tags.camera.serial.as_str(),
            )?;
            tiff.resolution(ResolutionUnit::Centimeter, per_cm);
            tiff.write_data($img.as_raw())?;
        }};
    }
    match image {
        FrameImage::Mono8(i) => write!(colortype::Gray8, i),
        FrameImage::Mono16(i) => write!(colortype::Gray16, i),
    }
    // The encoder borrows `out` to its last use above.
    Ok(out.into_inner())
}

fn png_bytes(image: &FrameImage, tags: &FrameTags) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    let (w, h) = match image {
        FrameImage::Mono8(i) => (i.width(), i.height()),
        FrameImage::Mono16(i) => (i.width(), i.height()),
    };
    let mut encoder = png::Encoder::new(&mut out, w, h);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_compression(png::Compression::Fast);
    let per_m = (1e6 / tags.pixel_pitch_um).round() as u32;
    encoder.set_pixel_dims(Some(png::PixelDimensions {
        xppu: per_m,
        yppu: per_m,
        unit: png::Unit::Meter,
    }));
    encoder.add_itxt_chunk("Description".into(), tags.record_json.into())?;
    encoder.add_text_chunk(
        "Creation Time".into(),
        crate::utc::rfc3339(tags.host_time_ms / 1000),
    )?;
    encoder.add_text_chunk("Software".into(), software())?;
    encoder.add_text_chunk(
        "Source".into(),
        format!(
            "{} {} (serial {})",
            tags.camera.vendor, tags.camera.model, tags.camera.serial
        ),
    )?;
    match image {
        FrameImage::Mono8(i) => {
            encoder.set_depth(png::BitDepth::Eight);
            encoder.write_header()?.write_image_data(i.as_raw())?;
        }
        FrameImage::Mono16(i) => {
            encoder.set_depth(png::BitDepth::Sixteen);
            // PNG's samples are big-endian.
            let bytes: Vec<u8> = i.as_raw().iter().flat_map(|v| v.to_be_bytes()).collect();
            encoder.write_header()?.write_image_data(&bytes)?;
        }
    }
    Ok(out)
}
