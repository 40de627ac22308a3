//! Rendering what the simulated sensor sees, from the exact ray tracer: every pixel is traced
//! back through the ideal thick lens into the scene; nothing here uses scheimd's closed forms.
//!
//! * [`render_exact`]: each pixel averages the scene radiance over rays from a sampling of the
//!   whole exit pupil through the pixel centre: geometric optics with occlusion and defocus, the
//!   reference.
//! * [`render_fast`]: one chief ray per pixel gives the sharp radiance, the depth and the blur
//!   diameter (the exit-pupil cone through the point's conjugate, cut by the sensor); the blur is
//!   then applied as a box with the disc's second moment (side `d sqrt(3) / 2`), continuous in
//!   its side (fractional edge pixels), through a summed-area table. Per
//!   plane, the chief-ray hit is a ratio of forms affine in the pixel indices
//!   (`PlaneForms`), so the hot loop is additions and one reciprocal per pixel, in row passes
//!   that vectorise. [`FastRenderer`] keeps the buffers between frames. Its error against the
//!   exact render is measured by `scheim-sim bench-render` and the tests.
//! * Across depth edges the fast renderer works in layers (`layers.rs`, the default
//!   [`Occlusion`]); [`diffraction`] adds the Airy pattern, [`FastRenderer::render_rolling`] a
//!   rolling shutter's row bands, and a lens's [`FrontRim`](crate::raytrace::FrontRim) its own vignetting (a closed form
//!   here, ray by ray in the exact renderer).

mod box_blur;
pub mod diffraction;
mod exact;
mod layers;
mod vignetting;

use super::scene::{random_texture, PreparedPlane, Scene, Texture, TextureCache, FRAC_SCALE};
use crate::aberration::{ChiefRays, ScaleTable};
use crate::raytrace::OpticalRig;
use box_blur::SummedArea;
pub use diffraction::Diffraction;
pub use exact::{render_exact, render_exact_region, render_fast_reference};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use vignetting::{rim_vignette, vignette};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    pub pixel_pitch_um: f64,
    pub width_px: u32,
    pub height_px: u32,
    /// Where the sensor's pivot (the point its axes turn it about, on the lens axis at zero)
    /// falls on the pixel grid, in pixels from the top-left corner; default the centre. A
    /// sensor glued a little off centre has it elsewhere.
    #[serde(default)]
    pub pivot_px: Option<[f64; 2]>,
}

impl Default for SensorSpec {
    fn default() -> Self {
        SensorSpec {
            pixel_pitch_um: 3.45,
            width_px: 1280,
            height_px: 1024,
            pivot_px: None,
        }
    }
}

/// A rendered radiance image (before photometry) and its ground truth.
#[derive(Debug, Clone, Default)]
pub struct Rendered {
    pub width: usize,
    pub height: usize,
    /// What each pixel sees: the scene's radiance (0..1), blurred, times the natural
    /// vignetting (irradiance relative to the axis of a lens focused at infinity).
    pub radiance: Vec<f32>,
    /// All-in-focus radiance (the chief ray's scene point), before vignetting: the scene's
    /// truth, not the sensor's (`radiance` over `sharp` where the scene is uniform is the
    /// vignetting).
    pub sharp: Vec<f32>,
    /// Depth of the chief ray's scene point: its z in {C} (mm, negative); NaN on background.
    pub depth_mm: Vec<f32>,
    /// Blur spot diameter (pixels).
    pub blur_px: Vec<f32>,
}

/// What the renderer precomputes for a rig.
struct Setup {
    planes: Vec<PreparedPlane>,
    background: f64,
    exit_z: f64,
    exit_radius: f64,
    exit_center: Vector3<f64>,
    /// One plane rendered as a layer: its blur diameter is given wherever the chief ray meets
    /// the plane's unbounded extension, not only inside its rectangle, so that the layer's
    /// defocused edge spreads outwards as far as it truly does.
    unbounded_blur: bool,
}

impl Setup {
    /// One of its planes alone, as a layer over `background`: the lens's part copied, the
    /// plane's blur given over its unbounded extension.
    fn layer(&self, plane: &PreparedPlane, background: f64) -> Setup {
        Setup {
            planes: vec![plane.clone()],
            background,
            exit_z: self.exit_z,
            exit_radius: self.exit_radius,
            exit_center: self.exit_center,
            unbounded_blur: true,
        }
    }
}

fn setup(rig: &OpticalRig, scene: &Scene) -> Setup {
    let (exit_center, exit_radius) = rig
        .exit_pupil()
        .unwrap_or((rig.lens_axis() * rig.lens.rear_principal, 0.0));
    Setup {
        planes: scene.planes.iter().map(PreparedPlane::new).collect(),
        background: scene.background,
        exit_z: exit_center.dot(&rig.lens_axis()),
        exit_radius,
        exit_center,
        unbounded_blur: false,
    }
}

fn pixel_center(rig: &OpticalRig, sensor: &SensorSpec, i: usize, j: usize) -> Vector3<f64> {
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let [u0, v0] = sensor
        .pivot_px
        .unwrap_or([sensor.width_px as f64 / 2.0, sensor.height_px as f64 / 2.0]);
    let x = (i as f64 + 0.5 - u0) * pitch;
    let y = (j as f64 + 0.5 - v0) * pitch;
    rig.sensor_point(x, y)
}

/// A quantity affine in the pixel indices, `c0 + ci i + cj j`, stepped along a row by adding.
#[derive(Debug, Clone, Copy)]
struct Affine {
    c0: f64,
    ci: f64,
    cj: f64,
}

impl Affine {
    fn at_row(&self, j: usize) -> f64 {
        self.c0 + self.cj * j as f64
    }
    fn scale(self, k: f64) -> Affine {
        Affine {
            c0: self.c0 * k,
            ci: self.ci * k,
            cj: self.cj * k,
        }
    }
    fn add(self, o: Affine) -> Affine {
        Affine {
            c0: self.c0 + o.c0,
            ci: self.ci + o.ci,
            cj: self.cj + o.cj,
        }
    }
}

/// A scene plane in the lens frame {L}, for the aberrated path's ray-plane intersections.
struct LensPlane {
    n: Vector3<f64>,
    p0: f64,
    center: Vector3<f64>,
    u: Vector3<f64>,
    v: Vector3<f64>,
    half_w: f64,
    half_h: f64,
}

/// The largest image-side chief-ray slope `|s'|` over the pixel grid widened by a pixel (a
/// supersampling pass shifts it by less): a projective image of the grid is a convex
/// quadrilateral, and `|s'|`, convex, peaks at one of its corners.
fn max_image_slope(rig: &OpticalRig, sensor: &SensorSpec, exit_z: f64) -> f64 {
    let (w, h) = (sensor.width_px as f64, sensor.height_px as f64);
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let [u0, v0] = sensor.pivot_px.unwrap_or([w / 2.0, h / 2.0]);
    let rlt = rig.lens_rotation().transpose();
    let mut r: f64 = 0.0;
    for (i, j) in [
        (-1.0, -1.0),
        (w + 1.0, -1.0),
        (-1.0, h + 1.0),
        (w + 1.0, h + 1.0),
    ] {
        let p = rig.sensor_point((i - u0) * pitch, (j - v0) * pitch);
        let d = rlt * p - Vector3::new(0.0, 0.0, exit_z);
        r = r.max(d.xy().norm() / d.z.abs());
    }
    r
}

/// One scene plane seen through the lens, as ratios of forms affine in the pixel indices.
///
/// With `D` the image-space chief ray from the exit pupil's centre to the pixel (lens frame,
/// affine in (i, j)), the ideal-lens rule taken backwards gives the object ray
/// `O/Dz + t R/Dz` with `O = (c Dx, c Dy, z_H Dz)`, `R = -(k Dx, k Dy, Dz)`,
/// `c = z_H' - z_E'`, `k = 1 + c/f`. Its hit on the plane `n.X = p0` is at `t = N/M`,
/// `M = n.R`, `N = p0 Dz - n.O`, and the point is `X = (Q Dx, Q Dy, z_H M - N) / M` with the
/// constant `Q = k (z_H n_z - p0) - c n_z`: every coordinate of the hit, and so the plane
/// coordinates and the depth, is an affine form over `M`, itself affine. The hot loop then
/// costs a few additions and one reciprocal per pixel and plane instead of a ray-plane
/// intersection; [`render_fast_reference`] checks it against the rig's general methods.
struct PlaneForms {
    /// Plane coordinate a (mm) times M.
    a: Affine,
    /// Plane coordinate b (mm) times M.
    b: Affine,
    /// Ray parameter times M.
    n: Affine,
    m: Affine,
    /// z of the hit in {C} (mm) times M.
    depth: Affine,
    /// Hit z in the lens frame times M.
    z_lens: Affine,
    half_w: f64,
    half_h: f64,
}

/// One chief ray per pixel: sharp radiance, depth, and blur diameter, then the box blur.
///
/// The hot loop works in the lens frame, where the pixel centre is affine in (i, j) and each
/// plane becomes a `PlaneForms`. [`render_fast_reference`] is the same computation through
/// the rig's general methods, which the tests compare it to.
pub fn render_fast(rig: &OpticalRig, sensor: &SensorSpec, scene: &Scene) -> Rendered {
    let mut renderer = FastRenderer::default();
    renderer.render(rig, sensor, scene);
    renderer.frame
}

/// [`render_fast`] that keeps its buffers from frame to frame, as a camera's buffer pool does:
/// a fresh 1280 x 1024 frame and its tables are some 30 MB of new pages, and faulting them
/// in costs about as much as rendering them.
#[derive(Debug, Clone, Default)]
pub struct FastRenderer {
    frame: Rendered,
    sat: Vec<u32>,
    /// One pass of a supersampled render (kept like the rest).
    fine: Rendered,
    /// The layered render's buffers: one plane's pass, its coverage, a blurred image, and
    /// the coverage composited so far (blurred, for the image; sharp, for the truth).
    layer: Rendered,
    coverage: Vec<f32>,
    blurred: Vec<f32>,
    acc_alpha: Vec<f32>,
    truth_alpha: Vec<f32>,
    /// The aberrated lens's chief-ray table, for the lens and the slope range it was made for
    /// (a sweep keeps the lens and nearly the range: one table serves it).
    table: Option<(ChiefRays, f64, ScaleTable)>,
}

/// Options of the fast renderer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FastOptions {
    /// How blur meets occlusion: see [`Occlusion`].
    pub occlusion: Occlusion,
    /// The Airy pattern of the pupil at a wavelength ([`diffraction`]); off by default (it
    /// costs a convolution of the frame, `scheim-sim bench-render` states it).
    pub diffraction: Option<Diffraction>,
    /// Subsamples per pixel along each axis, k: 1 samples each pixel at its centre, so a
    /// sharp edge snaps to the pixel grid; k > 1 averages k^2 chief rays spread over the
    /// pixel's area (its radiance, depth and blur), so an edge falls where it is, for about
    /// k^2 times the cost of the ray pass (`scheim-sim bench-render` states it).
    pub supersample: u32,
}

impl Default for FastOptions {
    fn default() -> Self {
        FastOptions {
            occlusion: Occlusion::Layered,
            diffraction: None,
            supersample: 1,
        }
    }
}

impl FastOptions {
    /// The defaults with `k` x `k` chief rays a pixel.
    pub fn supersampled(k: u32) -> FastOptions {
        FastOptions {
            supersample: k,
            ..FastOptions::default()
        }
    }
}

/// How the fast renderer's blur meets the edges between planes at different depths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Occlusion {
    /// Each plane is a layer (its radiance and its coverage blurred by its own blur), the
    /// layers composited front to back ([`layers`]): a defocused near plane's blur spreads over
    /// whatever lies behind it, and past its own edge, as the pupil's rays do.
    #[default]
    Layered,
    /// One image of the nearest hits, each pixel blurred by its own blur: cheaper, but a
    /// defocused near plane's edge stays sharp against a sharp far one (the old renderer's
    /// behaviour, kept for comparison).
    Gather,
}

/// How many threads a pass over a frame of `pixels` pixels is cut into: the machine's cores
/// for a frame of a camera's size, one for the small frames the tests render by the hundred
/// (starting a thread costs more than their whole pass).
pub(crate) fn pass_threads(pixels: usize) -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    #[cfg(test)]
    if let Some(n) = tests::BANDS.with(|b| b.get()) {
        return n;
    }
    if pixels < 1 << 17 {
        return 1;
    }
    *CORES.get_or_init(|| {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(8)
    })
}

/// `v` as `n` copies of `x`, reusing its allocation.
pub(crate) fn refill<T: Copy>(v: &mut Vec<T>, n: usize, x: T) {
    v.clear();
    v.resize(n, x);
}

impl FastRenderer {
    /// The last frame rendered.
    pub fn frame(&self) -> &Rendered {
        &self.frame
    }

    /// Renders into the kept buffers and returns the frame.
    pub fn render(&mut self, rig: &OpticalRig, sensor: &SensorSpec, scene: &Scene) -> &Rendered {
        self.render_with(rig, sensor, scene, FastOptions::default())
    }

    /// [`FastRenderer::render`] with options.
    // The passes add four buffers pixel by pixel: one index reads clearer than a zip of four.
    #[allow(clippy::needless_range_loop)]
    pub fn render_with(
        &mut self,
        rig: &OpticalRig,
        sensor: &SensorSpec,
        scene: &Scene,
        options: FastOptions,
    ) -> &Rendered {
        let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
        let mut sat = SummedArea::reuse(w, h, std::mem::take(&mut self.sat));
        let k = options.supersample.max(1) as usize;
        // The lens's pupils and the scene's planes, once for every pass.
        let s = setup(rig, scene);
        let aberrated = match rig.aberrated_chief_rays() {
            None => false,
            Some(chief) => {
                let need = max_image_slope(rig, sensor, s.exit_z);
                let fresh = !matches!(&self.table, Some((c, r, _)) if c == chief && *r >= need);
                if fresh {
                    // 5 % of headroom, so that small pose changes reuse the table.
                    let r_max = need * 1.05;
                    self.table = Some((*chief, r_max, ScaleTable::new(chief, r_max)));
                }
                true
            }
        };
        // Held outside `self` while the passes borrow the renderer's buffers.
        let kept = self.table.take();
        let table = kept.as_ref().map(|(.., t)| t).filter(|_| aberrated);
        match options.occlusion {
            Occlusion::Gather => {
                let f = &mut self.frame;
                chief_pass(rig, sensor, &s, table, k, f, &mut self.fine, &mut sat, None);
                (f.width, f.height) = (w, h);
                sat.box_blur_into(&f.sharp, &f.blur_px, &mut f.radiance);
            }
            Occlusion::Layered => {
                sat = layers::render(self, rig, sensor, &s, table, k, sat);
            }
        }
        let f = &mut self.frame;
        if let Some(d) = &options.diffraction {
            diffraction::apply(d, rig, sensor, &s, &mut f.radiance, &mut self.blurred);
        }
        vignette(rig, sensor, &s, (0, 0, w, h), &mut f.radiance);
        if let Some(rim) = rig.front_rim() {
            rim_vignette(rig, sensor, &s, rim, &f.depth_mm, &mut f.radiance);
        }
        self.sat = sat.sat;
        self.table = kept;
        &self.frame
    }
}

impl FastRenderer {
    /// A rolling shutter: the sensor's rows exposed one after another, so a stage that moves
    /// during the readout is seen by each row where it then was. The rows are cut into
    /// `rigs.len()` equal bands (the last takes the remainder), band `b` rendered through
    /// `rigs[b]`, the rig at that band's mid-exposure; each distinct rig costs one frame's
    /// render (a band whose rig equals the one before reuses it), so a frame taken at rest costs
    /// what a global-shutter one does. Within a band the pose is one: bands of a few rows make
    /// the shear smooth to a pixel for any speed a sweep reaches (the caller's choice).
    pub fn render_rolling(
        &mut self,
        rigs: &[OpticalRig],
        sensor: &SensorSpec,
        scene: &Scene,
        options: FastOptions,
    ) -> &Rendered {
        let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
        let bands = rigs.len().clamp(1, h.max(1));
        let mut out = Rendered {
            width: w,
            height: h,
            ..Rendered::default()
        };
        for v in [
            &mut out.radiance,
            &mut out.sharp,
            &mut out.depth_mm,
            &mut out.blur_px,
        ] {
            v.resize(w * h, 0.0);
        }
        let band_rows = h / bands;
        let mut last: Option<&OpticalRig> = None;
        for (b, rig) in rigs.iter().take(bands).enumerate() {
            if last != Some(rig) {
                self.render_with(rig, sensor, scene, options);
                last = Some(rig);
            }
            let r0 = b * band_rows;
            let r1 = if b + 1 == bands { h } else { r0 + band_rows };
            let f = &self.frame;
            let span = r0 * w..r1 * w;
            out.radiance[span.clone()].copy_from_slice(&f.radiance[span.clone()]);
            out.sharp[span.clone()].copy_from_slice(&f.sharp[span.clone()]);
            out.depth_mm[span.clone()].copy_from_slice(&f.depth_mm[span.clone()]);
            out.blur_px[span.clone()].copy_from_slice(&f.blur_px[span]);
        }
        self.frame = out;
        &self.frame
    }
}

/// The chief-ray pass, or with `k > 1` its k^2 supersampling passes: fills `f.sharp`,
/// `f.depth_mm` and `f.blur_px`, pushes `f.sharp` into `sat` (empty on entry), and with
/// `coverage` gives each pixel's fraction of rays that met a plane.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn chief_pass(
    rig: &OpticalRig,
    sensor: &SensorSpec,
    s: &Setup,
    table: Option<&ScaleTable>,
    k: usize,
    f: &mut Rendered,
    fine: &mut Rendered,
    sat: &mut SummedArea,
    coverage: Option<&mut Vec<f32>>,
) {
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    // Sized only: each row is cleared as it is rendered (in cache, not in a pass of its own).
    for v in [&mut f.sharp, &mut f.depth_mm, &mut f.blur_px] {
        v.resize(w * h, 0.0);
    }
    if k == 1 {
        render_fast_rows(rig, sensor, s, f, Some(sat), (0.0, 0.0), table);
        if let Some(c) = coverage {
            c.clear();
            c.extend(f.depth_mm.iter().map(|d| d.is_finite() as u8 as f32));
        }
    } else {
        // k^2 passes, each with the pixel grid shifted to one point of a multi-jittered
        // pattern (Chiu, Shirley and Wang's canonical arrangement): k x k cells, and every
        // point at a distinct x and a distinct y, so an edge along a pixel row or column
        // is resolved to 1/k^2 of a pixel rather than 1/k.
        let g = fine;
        let mut hits = vec![0f32; w * h];
        // Every sum starts from zero (a kept buffer holds the last frame's values).
        f.sharp.fill(0.0);
        f.depth_mm.fill(0.0);
        f.blur_px.fill(0.0);
        for a in 0..k {
            for b in 0..k {
                let dx = (a as f64 + (b as f64 + 0.5) / k as f64) / k as f64 - 0.5;
                let dy = (b as f64 + (a as f64 + 0.5) / k as f64) / k as f64 - 0.5;
                for v in [&mut g.sharp, &mut g.depth_mm, &mut g.blur_px] {
                    v.resize(w * h, 0.0);
                }
                render_fast_rows(rig, sensor, s, g, None, (dx, dy), table);
                for q in 0..w * h {
                    f.sharp[q] += g.sharp[q];
                    f.blur_px[q] += g.blur_px[q];
                    if g.depth_mm[q].is_finite() {
                        f.depth_mm[q] += g.depth_mm[q];
                        hits[q] += 1.0;
                    }
                }
            }
        }
        let n = (k * k) as f32;
        for q in 0..w * h {
            f.sharp[q] /= n;
            f.blur_px[q] /= n;
            f.depth_mm[q] = if hits[q] > 0.0 {
                f.depth_mm[q] / hits[q]
            } else {
                f32::NAN
            };
        }
        for j in 0..h {
            sat.push_row(&f.sharp[j * w..(j + 1) * w]);
        }
        if let Some(c) = coverage {
            c.clear();
            c.extend(hits.iter().map(|n_hit| n_hit / n));
        }
    }
    (f.width, f.height) = (w, h);
}

/// The per-row work of [`render_fast`]: fills `out.sharp`, `out.depth_mm`, `out.blur_px`
/// (already sized and cleared) and the summed-area table, when given. With `table` (an
/// aberrated lens) the planes are intersected ray by ray in {L}; without it, through their
/// [`PlaneForms`].
fn render_fast_rows(
    rig: &OpticalRig,
    sensor: &SensorSpec,
    s: &Setup,
    out: &mut Rendered,
    sat: Option<&mut SummedArea>,
    (offset_x, offset_y): (f64, f64),
    table: Option<&ScaleTable>,
) {
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let rl = *rig.lens_rotation();
    let rlt = rl.transpose();
    let ez = s.exit_z;
    let f = rig.lens.focal_length;
    let zh = rig.lens.front_principal;
    let zh2 = rig.lens.rear_principal;
    // D(i, j) = pixel - exit pupil centre, lens frame; the pixel's point shifted by the
    // offset (in pixels) for a supersampling pass.
    let du = rlt * (rig.sensor_rotation() * Vector3::x()) * pitch;
    let dv = rlt * (rig.sensor_rotation() * Vector3::y()) * pitch;
    let d00 = rlt * pixel_center(rig, sensor, 0, 0) - Vector3::new(0.0, 0.0, ez)
        + du * offset_x
        + dv * offset_y;
    let comp = |k: usize| Affine {
        c0: d00[k],
        ci: du[k],
        cj: dv[k],
    };
    let (dx, dy, dz) = (comp(0), comp(1), comp(2));
    let c = zh2 - ez;
    let kk = 1.0 + c / f;
    let z_row: Vector3<f64> = rl.row(2).transpose();
    // Each plane goes down one of the two paths: forms for the ideal lens, {L} planes for the
    // aberrated one (the other list stays empty, and its passes do nothing).
    let (ideal, aberrated): (&[PreparedPlane], &[PreparedPlane]) = match table {
        None => (&s.planes, &[]),
        Some(_) => (&[], &s.planes),
    };
    let forms: Vec<PlaneForms> = ideal
        .iter()
        .map(|p| {
            let (n, center, u, v) = (rlt * p.normal, rlt * p.center, rlt * p.u, rlt * p.v);
            let p0 = n.dot(&center);
            let m = dx
                .scale(-kk * n.x)
                .add(dy.scale(-kk * n.y))
                .add(dz.scale(-n.z));
            let nn = dz
                .scale(p0 - zh * n.z)
                .add(dx.scale(-c * n.x))
                .add(dy.scale(-c * n.y));
            let q = kk * (zh * n.z - p0) - c * n.z;
            // X * M = (Q Dx, Q Dy, zh M - N).
            let xm = [dx.scale(q), dy.scale(q), m.scale(zh).add(nn.scale(-1.0))];
            let dot =
                |e: &Vector3<f64>| xm[0].scale(e.x).add(xm[1].scale(e.y)).add(xm[2].scale(e.z));
            PlaneForms {
                a: dot(&u).add(m.scale(-u.dot(&center))),
                b: dot(&v).add(m.scale(-v.dot(&center))),
                n: nn,
                m,
                depth: dot(&z_row),
                z_lens: xm[2],
                half_w: p.half_w,
                half_h: p.half_h,
            }
        })
        .collect();
    let blur_scale = 2.0 * s.exit_radius / pitch;
    // A row at a time, in passes that the compiler can vectorise: every plane's hit for the
    // whole row (branch-free selection of the nearest), then the texture lookups, which are
    // scalar, then depth and blur for the pixels that hit something.
    let index: Vec<f64> = (0..w).map(|i| i as f64).collect();
    // On an aberrated lens, the planes in {L}: normal, offset, centre, in-plane axes.
    let lens_planes: Vec<LensPlane> = aberrated
        .iter()
        .map(|p| {
            let n = rlt * p.normal;
            let center = rlt * p.center;
            LensPlane {
                n,
                p0: n.dot(&center),
                center,
                u: rlt * p.u,
                v: rlt * p.v,
                half_w: p.half_w,
                half_h: p.half_h,
            }
        })
        .collect();
    // The rows in bands, one per thread; each band keeps its own scratch rows and texture
    // caches. Every pixel's value depends on its row and column alone, so the frame is the
    // same however it is cut.
    let band = |j0: usize, sharp: &mut [f32], depth: &mut [f32], blur: &mut [f32]| {
        let mut caches = vec![TextureCache::default(); s.planes.len()];
        let mut row_t = vec![f64::INFINITY; w];
        let mut row_a = vec![0f64; w];
        let mut row_b = vec![0f64; w];
        let mut row_inv_m = vec![0f64; w];
        let mut row_plane = vec![u32::MAX; w];
        // A layer's plane hit ignoring its rectangle (ray parameter; infinite where behind).
        let mut row_free = vec![f64::INFINITY; w];
        debug_assert!(!s.unbounded_blur || s.planes.len() == 1);
        // The aberrated path's per-pixel s'_x, s'_y, alpha, beta.
        let mut row_s = [vec![0f64; w], vec![0f64; w], vec![0f64; w], vec![0f64; w]];
        for local in 0..sharp.len() / w {
            let (j, row) = (j0 + local, local * w);
            row_t.fill(f64::INFINITY);
            row_free.fill(f64::INFINITY);
            row_plane.fill(u32::MAX);
            depth[row..row + w].fill(f32::NAN);
            blur[row..row + w].fill(0.0);
            if let Some(table) = table {
                // The aberrated lens, in passes like the ideal one's: each pixel's image slope s'
                // and the tabulated object-ray scales (alpha, beta): the ray leaves H at
                // (alpha s', z_H) with direction -(beta s', 1), so its point at parameter t is
                // ((alpha - t beta) s', z_H - t). Then per plane, branch-free, its hit; then depth
                // and blur of the nearest.
                let (dx0, dy0, dz0) = (dx.at_row(j), dy.at_row(j), dz.at_row(j));
                for i in 0..w {
                    let x = index[i];
                    let ddz = dz0 + dz.ci * x;
                    let (sx, sy) = ((dx0 + dx.ci * x) / ddz, (dy0 + dy.ci * x) / ddz);
                    let (alpha, beta) = table.at(sx * sx + sy * sy);
                    row_s[0][i] = sx;
                    row_s[1][i] = sy;
                    row_s[2][i] = alpha;
                    row_s[3][i] = beta;
                }
                for (k, p) in lens_planes.iter().enumerate() {
                    let (cu, cv) = (p.u.dot(&p.center), p.v.dot(&p.center));
                    let (hw, hh) = (p.half_w, p.half_h);
                    for i in 0..w {
                        let (sx, sy, alpha, beta) =
                            (row_s[0][i], row_s[1][i], row_s[2][i], row_s[3][i]);
                        let q = p.n.x * sx + p.n.y * sy;
                        let t = (p.p0 - alpha * q - p.n.z * zh) / (-beta * q - p.n.z);
                        let lateral = alpha - t * beta;
                        let z = zh - t;
                        let a = lateral * (p.u.x * sx + p.u.y * sy) + p.u.z * z - cu;
                        let b = lateral * (p.v.x * sx + p.v.y * sy) + p.v.z * z - cv;
                        // NaN and infinite t fail `t < row_t` or `t > 0` (row_t starts at +inf).
                        let hit = t > 0.0 && t < row_t[i] && a.abs() <= hw && b.abs() <= hh;
                        row_t[i] = if hit { t } else { row_t[i] };
                        row_free[i] = if t > 0.0 { t } else { row_free[i] };
                        row_a[i] = if hit { a } else { row_a[i] };
                        row_b[i] = if hit { b } else { row_b[i] };
                        row_plane[i] = if hit { k as u32 } else { row_plane[i] };
                    }
                }
                let depth_row = &mut depth[row..row + w];
                let blur_row = &mut blur[row..row + w];
                for i in 0..w {
                    let (sx, sy, alpha, beta) =
                        (row_s[0][i], row_s[1][i], row_s[2][i], row_s[3][i]);
                    let t = row_t[i];
                    let lateral = alpha - t * beta;
                    let z = zh - t;
                    let depth_mm = lateral * (z_row.x * sx + z_row.y * sy) + z_row.z * z;
                    let mine = row_plane[i] != u32::MAX;
                    // A layer's blur where its unbounded plane is met, else the nearest hit's.
                    let spread = s.unbounded_blur && row_free[i].is_finite();
                    let t = if spread { row_free[i] } else { t };
                    // The exit-pupil cone through the hit's Newton conjugate (x_N = z - (z_H - f)
                    // = f - t), cut at the pixel's place along the axis (Dz from E').
                    let zc = zh2 + f - f * f / (f - t);
                    let ddz = dz0 + dz.ci * index[i];
                    let blur_px = blur_scale * (ddz / (zc - ez) - 1.0).abs();
                    depth_row[i] = if mine { depth_mm as f32 } else { f32::NAN };
                    blur_row[i] = if (mine || spread) && blur_px.is_finite() {
                        blur_px as f32
                    } else {
                        0.0
                    };
                }
            }
            for (k, p) in forms.iter().enumerate() {
                let (a0, b0, n0, m0) = (p.a.at_row(j), p.b.at_row(j), p.n.at_row(j), p.m.at_row(j));
                let (ai, bi, ni, mi) = (p.a.ci, p.b.ci, p.n.ci, p.m.ci);
                let (hw, hh) = (p.half_w, p.half_h);
                for i in 0..w {
                    let x = index[i];
                    let inv_m = 1.0 / (m0 + mi * x);
                    let t = (n0 + ni * x) * inv_m;
                    let a = (a0 + ai * x) * inv_m;
                    let b = (b0 + bi * x) * inv_m;
                    // NaN and infinite t fail `t < row_t` or `t > 0` (row_t starts at +inf).
                    let hit = t > 0.0 && t < row_t[i] && a.abs() <= hw && b.abs() <= hh;
                    row_t[i] = if hit { t } else { row_t[i] };
                    row_a[i] = if hit { a } else { row_a[i] };
                    row_b[i] = if hit { b } else { row_b[i] };
                    row_inv_m[i] = if hit { inv_m } else { row_inv_m[i] };
                    row_plane[i] = if hit { k as u32 } else { row_plane[i] };
                }
            }
            let sharp_row = &mut sharp[row..row + w];
            sharp_row.fill(s.background as f32);
            for (k, plane) in s.planes.iter().enumerate() {
                let cache = &mut caches[k];
                let mine = |i: &usize| row_plane[*i] == k as u32;
                match plane.texture {
                    // The common case gets its own loop: no dispatch per pixel.
                    Texture::Random { feature_mm, seed } => {
                        let scale = FRAC_SCALE / feature_mm;
                        for i in (0..w).filter(mine) {
                            let (x, y) = ((row_a[i] * scale) as i64, (row_b[i] * scale) as i64);
                            sharp_row[i] = random_texture(x, y, seed, &mut cache.cells) as f32;
                        }
                    }
                    ref texture => {
                        for i in (0..w).filter(mine) {
                            sharp_row[i] =
                                texture.radiance_cached(row_a[i], row_b[i], cache) as f32;
                        }
                    }
                }
            }
            let dz0 = dz.at_row(j);
            let depth_row = &mut depth[row..row + w];
            let blur_row = &mut blur[row..row + w];
            for (k, p) in forms.iter().enumerate() {
                let (d0, di) = (p.depth.at_row(j), p.depth.ci);
                let (m0, mi) = (p.m.at_row(j), p.m.ci);
                let (z0, zi) = (p.z_lens.at_row(j), p.z_lens.ci);
                let (n0, ni) = (p.n.at_row(j), p.n.ci);
                for i in 0..w {
                    let x = index[i];
                    let mine = row_plane[i] == k as u32;
                    // A layer's blur wherever its unbounded plane lies ahead (t = N/M > 0).
                    let depth_mm = (d0 + di * x) * row_inv_m[i];
                    // Newton's conjugate of the hit lies on the chief ray, xi = E' + s D, and the
                    // pupil cone through it, cut by the sensor at the pixel, has diameter
                    // 2 r_E' |1/s - 1|. With x_N = L/M (L = z M - (z_H - f) M, affine) the
                    // conjugate's z - z_E' is G/L, G = (z_H' + f - z_E') L - f^2 M, so
                    // 1/s = Dz L / G: one division.
                    let m = m0 + mi * x;
                    let l = z0 + zi * x - (zh - f) * m;
                    let g = (zh2 + f - ez) * l - f * f * m;
                    let blur_px = blur_scale * ((dz0 + dz.ci * x) * l / g - 1.0).abs();
                    let spread = s.unbounded_blur && (n0 + ni * x) / m > 0.0;
                    depth_row[i] = if mine { depth_mm as f32 } else { depth_row[i] };
                    // A conjugate at infinity (g = 0) has no finite blur; it stays 0 as before.
                    blur_row[i] = if (mine || spread) && blur_px.is_finite() {
                        blur_px as f32
                    } else {
                        blur_row[i]
                    };
                }
            }
        }
    };
    let rows_per_band = h.div_ceil(pass_threads(w * h)).max(1);
    let cut = rows_per_band * w;
    let mut bands: Vec<_> = out
        .sharp
        .chunks_mut(cut)
        .zip(out.depth_mm.chunks_mut(cut))
        .zip(out.blur_px.chunks_mut(cut))
        .collect();
    match bands.as_mut_slice() {
        [((sharp, depth), blur)] => band(0, sharp, depth, blur),
        all => std::thread::scope(|threads| {
            for (b, ((sharp, depth), blur)) in all.iter_mut().enumerate() {
                let band = &band;
                threads.spawn(move || band(b * rows_per_band, sharp, depth, blur));
            }
        }),
    }
    if let Some(sat) = sat {
        for row in out.sharp.chunks_exact(w).take(h) {
            sat.push_row(row);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::cli::{rig_from, LensFile, PoseFile};
    use crate::camera::photometry::{to_digital, Photometry};
    use crate::camera::scene::{Texture, TexturedPlane};

    thread_local! {
        /// Bands a pass on this thread is cut into, overriding the machine's cores.
        pub(super) static BANDS: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
    }

    /// The passes cut the frame into bands of rows, one per core: every pixel of the frame
    /// (image, truth maps and the noisy digital numbers) is the same bit for bit whether one
    /// band renders it or several of uneven height, layered and supersampled.
    #[test]
    fn a_frame_is_the_same_however_many_bands_render_it() {
        let lens = LensFile::pupil_form(150.0, 0.85, -5.0, 20.0, 4.0);
        let pose = PoseFile {
            lens_tilt_deg: 3.0,
            lens_swing_deg: 1.0,
            sensor_tilt_deg: 0.0,
            sensor_swing_deg: 0.0,
            sensor_distance_mm: 161.0,
        };
        let rig = rig_from(&lens, &pose).expect("rig");
        let plane = |z: f64, x: f64, size: f64, texture| TexturedPlane {
            rotation_deg: 10.0,
            center_mm: [x, 0.0, z],
            normal: [0.0, -0.3, 1.0],
            width_mm: size,
            height_mm: size,
            texture,
        };
        let scene = Scene {
            background: 0.1,
            planes: vec![
                plane(
                    -2000.0,
                    0.0,
                    400.0,
                    Texture::Checkerboard { square_mm: 7.0 },
                ),
                plane(
                    -1700.0,
                    -60.0,
                    120.0,
                    Texture::Random {
                        feature_mm: 0.8,
                        seed: 3,
                    },
                ),
            ],
        };
        let sensor = SensorSpec {
            pixel_pitch_um: 6.9,
            width_px: 640,
            height_px: 509,
            pivot_px: None,
        };
        let frame = |bands: usize, supersample: u32| {
            BANDS.with(|b| b.set(Some(bands)));
            let options = FastOptions {
                occlusion: Occlusion::Layered,
                supersample,
                ..FastOptions::default()
            };
            let f = FastRenderer::default()
                .render_with(&rig, &sensor, &scene, options)
                .clone();
            let dn = to_digital(&f.radiance, &Photometry::default());
            BANDS.with(|b| b.set(None));
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            (
                bits(&f.radiance),
                bits(&f.sharp),
                bits(&f.depth_mm),
                bits(&f.blur_px),
                dn,
            )
        };
        for supersample in [1, 2] {
            let one = frame(1, supersample);
            assert!(one.2.iter().any(|d| f32::from_bits(*d).is_finite()));
            for bands in [2, 3, 7] {
                let cut = frame(bands, supersample);
                assert!(cut.0 == one.0, "radiance, {bands} bands, k = {supersample}");
                assert!(cut.1 == one.1, "sharp, {bands} bands");
                assert!(cut.2 == one.2, "depth, {bands} bands");
                assert!(cut.3 == one.3, "blur, {bands} bands");
                assert!(cut.4 == one.4, "digital numbers, {bands} bands");
            }
        }
    }
}
