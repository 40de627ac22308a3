//! A focus stack with its truth, for the composite and depth-from-focus checks and their
//! benchmark: a scene with depth (a far wall, a near plate occluding it, a small plate at mid
//! depth, a plate turned 55 deg, a blank plate) about 2 m from the built-in lens, a focal sweep
//! through it rendered by the simulator's renderer (its ideal truth), and the truth: each
//! frame's all-in-focus image as a noiseless sensor would give it, its depth map, and the
//! simulator's own rigs (where its chief rays image scene points).

#![allow(dead_code)]

use nalgebra::Vector3;
use scheim_sim::camera::photometry::{to_digital, Photometry};
use scheim_sim::camera::render::{FastOptions, FastRenderer, Rendered, SensorSpec};
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::raytrace::OpticalRig;
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::{Pose, RigGeometry, RigOptics, SensorGrid};

/// The built-in rig's field on a sensor of `scale` times its pixel pitch (1: the built-in
/// 1280 x 1024 sensor; 4: 320 x 256).
pub fn sensor(scale: u32) -> SensorSpec {
    SensorSpec {
        pixel_pitch_um: 3.45 * scale as f64,
        width_px: 1280 / scale,
        height_px: 1024 / scale,
        pivot_px: None,
    }
}

pub fn photometry(seed: u64, noise: bool) -> Photometry {
    Photometry {
        exposure_us: 10_000.0,
        bit_depth: 12,
        noise,
        seed,
        ..Photometry::default()
    }
}

pub fn plate(center: [f64; 3], turn_deg: f64, size: [f64; 2], texture: Texture) -> TexturedPlane {
    let t = turn_deg.to_radians();
    TexturedPlane {
        center_mm: center,
        normal: [t.sin(), 0.0, t.cos()],
        width_mm: size[0],
        height_mm: size[1],
        texture,
        rotation_deg: 0.0,
    }
}

pub fn random(feature_mm: f64, seed: u64) -> Texture {
    Texture::Random { feature_mm, seed }
}

/// The scene, about 2 m away (the field there is about 59 x 47 mm): the textured plates and
/// the blank one, whose centre is returned too.
pub fn scene() -> (Scene, [f64; 3]) {
    let blank = [-14.0, 12.0, -2060.0];
    let scene = Scene {
        background: 0.1,
        planes: vec![
            plate([-16.0, -12.0, -1880.0], 0.0, [24.0, 20.0], random(0.5, 2)),
            plate([-1.0, 18.0, -1960.0], 0.0, [6.0, 6.0], random(0.5, 3)),
            plate(blank, 0.0, [16.0, 14.0], random(2000.0, 5)),
            plate([15.0, 0.0, -2010.0], 55.0, [40.0, 40.0], random(0.5, 4)),
            plate([0.0, 0.0, -2140.0], 0.0, [300.0, 300.0], random(0.5, 1)),
        ],
    };
    (scene, blank)
}

/// The sensor distance at which the truth's lens images `x` sharp on a sensor facing it.
pub fn in_focus_mm(truth: &SimTruth, config: &Config, x: &Vector3<f64>) -> f64 {
    truth
        .rig(&config.lens, &Pose::fronto_parallel(160.0))
        .conjugate(x)
        .expect("an image")
        .z
}

/// Where the truth's chief ray images `x` in `rig`'s frame on `spec` (pixel centres at + 0.5;
/// the sensor's pivot where `spec` puts it, its centre by default).
pub fn truth_pixel(rig: &OpticalRig, spec: &SensorSpec, x: &Vector3<f64>) -> Option<[f64; 2]> {
    let p = rig.chief_ray_image(x)?;
    let pitch = spec.pixel_pitch_um * 1e-3;
    let pivot = spec
        .pivot_px
        .unwrap_or([spec.width_px as f64 / 2.0, spec.height_px as f64 / 2.0]);
    Some([p.x / pitch + pivot[0], p.y / pitch + pivot[1]])
}

pub struct Sweep {
    pub poses: Vec<Pose>,
    pub rigs: Vec<OpticalRig>,
    /// The 12-bit frames, as f32.
    pub frames: Vec<Vec<f32>>,
    /// Each frame's truth (all-in-focus radiance, depth).
    pub truth: Vec<Rendered>,
    /// Each frame's truth as a noiseless sensor would give it, all in focus (DN).
    pub sharp_dn: Vec<Vec<f32>>,
}

/// A focal sweep of `n` frames on `spec` focused from 2160 mm to 1860 mm (the scene's depth
/// and some), sensor distance evenly spaced, each frame 12-bit with noise.
pub fn sweep(
    config: &Config,
    truth: &SimTruth,
    scene: &Scene,
    spec: &SensorSpec,
    n: usize,
) -> Sweep {
    let near = in_focus_mm(truth, config, &Vector3::new(0.0, 0.0, -1860.0));
    let far = in_focus_mm(truth, config, &Vector3::new(0.0, 0.0, -2160.0));
    let mut s = Sweep {
        poses: vec![],
        rigs: vec![],
        frames: vec![],
        truth: vec![],
        sharp_dn: vec![],
    };
    let mut renderer = FastRenderer::default();
    for k in 0..n {
        let axes = Pose {
            sensor_distance_mm: far + (near - far) * k as f64 / (n - 1) as f64,
            ..Pose::fronto_parallel(0.0)
        };
        let rig = truth.rig(&config.lens, &axes);
        let r = renderer
            .render_with(&rig, spec, scene, FastOptions::supersampled(2))
            .clone();
        let dn = to_digital(&r.radiance, &photometry(10 + k as u64, true));
        s.frames.push(dn.iter().map(|&v| v as f32).collect());
        // All in focus as the sensor sees it: the scene's radiance times the lens's natural
        // vignetting (what a uniform white scene renders to).
        let white = Scene {
            background: 1.0,
            planes: vec![],
        };
        let vignetting = renderer.render(&rig, spec, &white).radiance.clone();
        let seen: Vec<f32> = r
            .sharp
            .iter()
            .zip(&vignetting)
            .map(|(a, b)| a * b)
            .collect();
        let sharp = to_digital(&seen, &photometry(0, false));
        s.sharp_dn.push(sharp.iter().map(|&v| v as f32).collect());
        s.poses.push(axes);
        s.rigs.push(rig);
        s.truth.push(r);
    }
    s
}

pub fn psnr(a: &[f32], b: &[f32], keep: impl Fn(usize) -> bool) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for i in 0..a.len() {
        if keep(i) {
            sum += ((a[i] - b[i]) as f64).powi(2);
            n += 1;
        }
    }
    10.0 * (4095f64.powi(2) / (sum / n as f64)).log10()
}

/// The daemon's optics of the rig the stack was rendered on: the config's lens (the ideal
/// truth's) on `spec`'s pixel grid, uncalibrated.
pub fn daemon_optics(config: &Config, spec: &SensorSpec) -> RigOptics {
    RigOptics {
        lens: config.lens,
        sensor: SensorGrid {
            pixel_pitch_um: spec.pixel_pitch_um,
            width_px: spec.width_px,
            height_px: spec.height_px,
            pivot_px: None,
        },
        geometry: RigGeometry::nominal(),
    }
}
