//! A stored sweep's products: the all-in-focus composite, the index map (which frame each
//! pixel's detail came from) and depth from focus with its confidence, made from the frames on
//! disk and the poses the manifest measured (`quality::register`, `composite`, `depth`). The
//! daemon runs this as an operation (`POST /v1/sweeps/{id}/composite` or `/depth`), the CLI on
//! a sweep directory (`scheimd sweep composite DIR`): the same function, so a stored sweep can
//! be fused offline.
//!
//! Files, beside the frames: [`COMPOSITE_TIFF`] and [`COMPOSITE_PNG`] (the frames' bit depth),
//! [`INDEX_PNG`] (16-bit: the frame's index in the sweep, 65535 where none covered the pixel),
//! [`DEPTH_TIFF`] and [`CONFIDENCE_TIFF`] (32-bit float: mm, NaN where unknown; 0 to 1). Each
//! is written atomically (`storage::write_atomic`); the manifest names them (its `products`)
//! only after all are on disk, so a reader that finds them named finds them whole.
//!
//! Every frame of the sweep enters, in sweep order; the reference frame, whose pixels the
//! products are in, is the middle one. Memory: the registered frames while they fit in
//! `quality::composite::KEEP_BYTES` (256 MiB; beyond it each frame is read twice instead),
//! and about a dozen frame-sized buffers and a pyramid per thread (some 100 MB at
//! 1280 x 1024); the generative refinement, at most some 35 frame-sized buffers while it runs
//! (`quality::refine`: the ladder's 17 rungs, then 17 candidates' errors and their window sums
//! per pixel; about 200 MB at 1280 x 1024), whatever the number of frames.

use super::storage::{write_atomic, FrameRecord, Manifest};
use crate::optics::{Pose, RigOptics};
use crate::quality::composite::{fuse, FocusStack, FuseError};
use crate::quality::depth::{depth_map, DepthMap};
use crate::quality::refine::refine_depth;
use crate::quality::register::{model_registration, Registration};
use crate::quality::stack::NO_FRAME;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

pub const COMPOSITE_TIFF: &str = "composite.tiff";
pub const COMPOSITE_PNG: &str = "composite.png";
pub const INDEX_PNG: &str = "index.png";
pub const DEPTH_TIFF: &str = "depth.tiff";
pub const CONFIDENCE_TIFF: &str = "confidence.tiff";

/// Depth from focus counts as confident at or above this confidence
/// (`quality::stack::Peak::confidence`).
pub const CONFIDENT: f32 = 0.5;

/// How depth is found from the stack.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum DepthMethod {
    /// Each pixel's focus peak, a parabola on its three best frames (`quality::depth`).
    #[default]
    FocusPeak,
    /// The focus peak refined generatively (seed 001, section 5; `quality::refine`): the
    /// composite blurred as the model says each frame saw each candidate depth, the one that
    /// best gives the frames back. Some seconds more per megapixel; on the simulator's focal
    /// sweep half the focus peak's error (benches/composite.rs).
    Generative,
}

impl std::str::FromStr for DepthMethod {
    type Err = String;

    /// The CLI's spelling (`focus-peak`, `generative`) or the API's (`focus_peak`): serde's
    /// names, so the two cannot drift apart.
    fn from_str(s: &str) -> Result<DepthMethod, String> {
        serde_json::from_value(serde_json::Value::String(s.replace('-', "_")))
            .map_err(|_| format!("{s:?} is no depth method: focus-peak or generative"))
    }
}

/// What the products are and how they came out: stored in the manifest (`products`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepProducts {
    /// The frame whose pixels the products are in (its `index`).
    pub reference_frame: usize,
    /// Each frame's registration to the reference (sweep order): the model's, checked on the
    /// pixels and corrected where they disagreed (`image`).
    pub registration: Vec<Registration>,
    /// The worst frame's model registration residual (px).
    pub max_residual_px: f64,
    /// The worst frame's registration error as the pixels measured it (px), after any
    /// correction; none when no frame could be judged.
    #[serde(default)]
    pub max_measured_px: Option<f64>,
    /// Frames whose homography the pixels corrected.
    #[serde(default)]
    pub frames_corrected: usize,
    /// How many frames gave detail to the composite.
    pub frames_used: usize,
    /// Depth over the confident pixels, nearest and farthest (mm; none when no pixel is).
    pub depth_range_mm: Option<[f64; 2]>,
    /// Share of the pixels whose depth is confident (at least 0.5).
    pub confident_fraction: f64,
    /// How depth was found (absent in manifests from before the choice: the focus peak).
    #[serde(default)]
    pub depth_method: DepthMethod,
    pub width_px: u32,
    pub height_px: u32,
    pub bit_depth: u8,
    /// File names inside the sweep's directory.
    pub files: ProductFiles,
    /// Host clock when they were made (ms since the Unix epoch) and how long it took.
    pub created_ms: u64,
    pub elapsed_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ProductFiles {
    pub composite_tiff: String,
    pub composite_png: String,
    pub index_png: String,
    pub depth_tiff: String,
    pub confidence_tiff: String,
}

/// Why a sweep's products could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ProductError {
    /// The sweep cannot be fused as it stands (too few frames, frames unlike each other or the
    /// rig's sensor, a pose the model refuses): the client's to fix or accept.
    #[error("{0}")]
    Unusable(String),
    /// A frame could not be read or a product written.
    #[error("{0}")]
    Io(String),
}

/// A frame as stored: its pixels as f32 in its own DN, and its size.
fn read_frame(dir: &Path, rec: &FrameRecord) -> Result<(Vec<f32>, u32, u32), ProductError> {
    let path = dir.join(&rec.file);
    let image = image::open(&path)
        .map_err(|e| ProductError::Io(format!("frame {} ({}): {e}", rec.index, rec.file)))?;
    let (w, h) = (image.width(), image.height());
    Ok(match image {
        image::DynamicImage::ImageLuma8(i) => {
            (i.into_raw().into_iter().map(f32::from).collect(), w, h)
        }
        image::DynamicImage::ImageLuma16(i) => {
            (i.into_raw().into_iter().map(f32::from).collect(), w, h)
        }
        other => {
            return Err(ProductError::Unusable(format!(
                "frame {} is {:?}, not a monochrome frame",
                rec.index,
                other.color()
            )))
        }
    })
}

/// The distances along the reference frame's rays at which the registration is fitted: a
/// fifth nearer and a quarter farther than where its central ray meets the plane of sharp
/// focus (so a moving pupil's parallax over such a depth range shows in the residual).
fn registration_distances(optics: &RigOptics, reference: &Pose) -> Option<[f64; 2]> {
    let plane = optics.imaging_at(reference)?.plane_of_sharp_focus()?;
    let centre = nalgebra::Vector2::new(
        optics.sensor.width_px as f64 / 2.0,
        optics.sensor.height_px as f64 / 2.0,
    );
    let (origin, direction) = optics.chief_ray_of_pixel(reference, &centre)?;
    let t = (plane.intersect_ray(&origin, &direction)? - origin).dot(&direction);
    (t.is_finite() && t > 0.0).then_some([0.8 * t, 1.25 * t])
}

/// Makes the products of the sweep stored in `dir` as `manifest` says, through `optics` (the
/// rig the daemon runs now: its calibration, if one is applied), writes them there and returns
/// what to record in the manifest (the caller saves it). Depth is found by `method`.
pub fn make_products(
    dir: &Path,
    manifest: &Manifest,
    optics: &RigOptics,
    method: DepthMethod,
) -> Result<SweepProducts, ProductError> {
    let started = Instant::now();
    let mut frames: Vec<&FrameRecord> = manifest.frames.iter().collect();
    frames.sort_by_key(|r| r.index);
    if frames.len() < 3 {
        return Err(ProductError::Unusable(format!(
            "a composite needs at least 3 frames; the sweep has {}",
            frames.len()
        )));
    }
    let (w, h) = (frames[0].width_px, frames[0].height_px);
    if let Some(r) = frames.iter().find(|r| (r.width_px, r.height_px) != (w, h)) {
        return Err(ProductError::Unusable(format!(
            "frame {} is {} x {} px, frame {} {w} x {h}",
            r.index, r.width_px, r.height_px, frames[0].index
        )));
    }
    let bit_depth = frames[0].bit_depth;
    if let Some(r) = frames.iter().find(|r| r.bit_depth != bit_depth) {
        return Err(ProductError::Unusable(format!(
            "frame {} is {}-bit, frame {} {bit_depth}-bit",
            r.index, r.bit_depth, frames[0].index
        )));
    }
    if (w, h) != (optics.sensor.width_px, optics.sensor.height_px) {
        return Err(ProductError::Unusable(format!(
            "the frames are {w} x {h} px, the rig's sensor grid {} x {} px",
            optics.sensor.width_px, optics.sensor.height_px
        )));
    }
    let poses = frames
        .iter()
        .map(|r| {
            r.measured_pose().ok_or_else(|| {
                ProductError::Unusable(format!("frame {} has no measured sensor distance", r.index))
            })
        })
        .collect::<Result<Vec<Pose>, _>>()?;
    let r = frames.len() / 2;
    let distances = registration_distances(optics, &poses[r]).ok_or_else(|| {
        ProductError::Unusable(format!(
            "the model has no plane of sharp focus at frame {}'s pose",
            frames[r].index
        ))
    })?;
    let registration = poses
        .iter()
        .zip(&frames)
        .map(|(pose, rec)| {
            model_registration(optics, rec.index, &poses[r], pose, distances).ok_or_else(|| {
                ProductError::Unusable(format!(
                    "frame {} does not register to frame {}: the model refuses its pose or the \
                     two share no view",
                    rec.index, frames[r].index
                ))
            })
        })
        .collect::<Result<Vec<Registration>, _>>()?;
    let load = |k: usize| {
        let (pixels, fw, fh) = read_frame(dir, frames[k])?;
        if (fw, fh) != (w, h) {
            return Err(ProductError::Unusable(format!(
                "frame {}'s file is {fw} x {fh} px, its record says {w} x {h}",
                frames[k].index
            )));
        }
        Ok(pixels)
    };
    // The model's registration checked on the pixels, frame by frame against the reference
    // (one frame in memory besides it), and corrected where they disagree.
    let mut registration = registration;
    let reference = load(r)?;
    for (k, reg) in registration.iter_mut().enumerate() {
        if k != r {
            reg.check_on_pixels(&reference, &load(k)?, w as usize, h as usize);
        }
    }
    drop(reference);
    let homographies: Vec<_> = registration.iter().map(Registration::matrix).collect();
    let unfused = |e: FuseError<ProductError>| match e {
        FuseError::Load(e) => e,
        other => ProductError::Unusable(other.to_string()),
    };
    let stack = fuse(w as usize, h as usize, &homographies, &load).map_err(unfused)?;
    let refused = || ProductError::Unusable("the model refuses the reference frame's pose".into());
    let mut depth = depth_map(optics, &poses[r], &poses, &stack).ok_or_else(refused)?;
    if method == DepthMethod::Generative {
        depth = refine_depth(
            optics,
            &poses[r],
            &poses,
            &homographies,
            &stack,
            &depth,
            &load,
        )
        .map_err(unfused)?
        .ok_or_else(refused)?;
    }
    let files = ProductFiles {
        composite_tiff: COMPOSITE_TIFF.into(),
        composite_png: COMPOSITE_PNG.into(),
        index_png: INDEX_PNG.into(),
        depth_tiff: DEPTH_TIFF.into(),
        confidence_tiff: CONFIDENCE_TIFF.into(),
    };
    write_products(dir, &files, &stack, &depth, &frames, bit_depth)?;
    let confident: Vec<f64> = depth
        .depth_mm
        .iter()
        .zip(&depth.confidence)
        .filter(|(d, c)| d.is_finite() && **c >= CONFIDENT)
        .map(|(d, _)| *d as f64)
        .collect();
    let depth_range_mm = (!confident.is_empty()).then(|| {
        confident
            .iter()
            .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], d| {
                [lo.min(*d), hi.max(*d)]
            })
    });
    let mut used = vec![false; frames.len()];
    for &k in &stack.index {
        if k != NO_FRAME {
            used[k as usize] = true;
        }
    }
    Ok(SweepProducts {
        reference_frame: frames[r].index,
        max_residual_px: registration
            .iter()
            .map(|g| g.residual_px)
            .fold(0.0, f64::max),
        max_measured_px: registration
            .iter()
            .filter_map(|g| g.image.as_ref())
            .filter_map(|c| c.after_px.or(c.measured_px))
            .reduce(f64::max),
        frames_corrected: registration
            .iter()
            .filter(|g| g.image.as_ref().is_some_and(|c| c.corrected))
            .count(),
        registration,
        frames_used: used.iter().filter(|u| **u).count(),
        depth_range_mm,
        confident_fraction: confident.len() as f64 / depth.depth_mm.len() as f64,
        depth_method: method,
        width_px: w,
        height_px: h,
        bit_depth,
        files,
        created_ms: crate::hardware::host_time_ms(),
        elapsed_ms: started.elapsed().as_millis() as u64,
    })
}

/// Names `products` in the manifest of sweep `id` in `store` (read again: only `products`
/// changes), after the files are on disk. The daemon's operation and the CLI both end here.
pub fn record_products(
    store: &super::storage::SweepStore,
    id: &str,
    products: SweepProducts,
) -> std::io::Result<()> {
    let mut m = store.load(id)?.ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!("sweep {id:?} was deleted"),
        )
    })?;
    m.products = Some(products);
    store.save(&m)
}

fn io(what: &str) -> impl Fn(std::io::Error) -> ProductError + '_ {
    move |e| ProductError::Io(format!("writing {what}: {e}"))
}

fn encode_err(what: &str) -> impl Fn(image::ImageError) -> ProductError + '_ {
    move |e| ProductError::Io(format!("encoding {what}: {e}"))
}

/// A 32-bit float single-channel TIFF.
pub fn float_tiff(width: u32, height: u32, data: &[f32]) -> Result<Vec<u8>, String> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    tiff::encoder::TiffEncoder::new(&mut bytes)
        .and_then(|mut t| {
            t.write_image::<tiff::encoder::colortype::Gray32Float>(width, height, data)
        })
        .map_err(|e| e.to_string())?;
    Ok(bytes.into_inner())
}

fn write_products(
    dir: &Path,
    files: &ProductFiles,
    stack: &FocusStack,
    depth: &DepthMap,
    frames: &[&FrameRecord],
    bit_depth: u8,
) -> Result<(), ProductError> {
    let (w, h) = (stack.width as u32, stack.height as u32);
    let image = if bit_depth <= 8 {
        image::DynamicImage::ImageLuma8(
            image::GrayImage::from_raw(
                w,
                h,
                stack.composite.iter().map(|v| v.round() as u8).collect(),
            )
            .ok_or_else(|| ProductError::Io("composite size".into()))?,
        )
    } else {
        image::DynamicImage::ImageLuma16(
            image::ImageBuffer::from_raw(
                w,
                h,
                stack.composite.iter().map(|v| v.round() as u16).collect(),
            )
            .ok_or_else(|| ProductError::Io("composite size".into()))?,
        )
    };
    for (name, format) in [
        (&files.composite_tiff, image::ImageFormat::Tiff),
        (&files.composite_png, image::ImageFormat::Png),
    ] {
        let mut bytes = std::io::Cursor::new(Vec::new());
        image
            .write_to(&mut bytes, format)
            .map_err(encode_err(name))?;
        write_atomic(&dir.join(name), bytes.get_ref()).map_err(io(name))?;
    }
    // The index map holds the frames' sweep indices, not their stack positions.
    let index: Vec<u16> = stack
        .index
        .iter()
        .map(|&k| {
            if k == NO_FRAME {
                NO_FRAME
            } else {
                frames[k as usize].index.min(NO_FRAME as usize - 1) as u16
            }
        })
        .collect();
    let index = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, index)
        .ok_or_else(|| ProductError::Io("index size".into()))?;
    let mut bytes = std::io::Cursor::new(Vec::new());
    index
        .write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(encode_err(&files.index_png))?;
    write_atomic(&dir.join(&files.index_png), bytes.get_ref()).map_err(io(&files.index_png))?;
    for (name, data) in [
        (&files.depth_tiff, &depth.depth_mm),
        (&files.confidence_tiff, &depth.confidence),
    ] {
        let bytes = float_tiff(w, h, data).map_err(|e| ProductError::Io(format!("{name}: {e}")))?;
        write_atomic(&dir.join(name), &bytes).map_err(io(name))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::DepthMethod;

    /// The CLI's `--depth` and the API's `method` name the same methods; a wrong name says
    /// which there are.
    #[test]
    fn depth_methods_parse_in_either_spelling() {
        assert_eq!("focus-peak".parse(), Ok(DepthMethod::FocusPeak));
        assert_eq!("focus_peak".parse(), Ok(DepthMethod::FocusPeak));
        assert_eq!("generative".parse(), Ok(DepthMethod::Generative));
        let e = "magic".parse::<DepthMethod>().expect_err("no such method");
        assert!(e.contains("focus-peak or generative"), "{e}");
        // The API's spelling is serde's.
        for m in [DepthMethod::FocusPeak, DepthMethod::Generative] {
            let api = serde_json::to_value(m).expect("json");
            assert_eq!(api.as_str().map(str::parse), Some(Ok(m)));
        }
    }
}
