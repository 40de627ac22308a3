//! The simulated lens that distorts, against seed 001 evaluated here on its own.
//!
//! Kumar & Ahuja's moving entrance pupil (seed 001, Eq. 5-8) is written out below in the
//! paper's own frame (C_En: origin at the entrance pupil, z toward the object), with the field
//! angle found by bisection rather than the simulator's Newton solve, and the ray built by the
//! paper's construction (through the shifted axis crossing to H, then from the exit pupil
//! through the same height on H'). Chessboard corners found in the simulator's area-sampled
//! render of the Cinegon 1.4/8.2 mm with the seed's eps must sit there, and measurably away
//! from where the ideal lens would put them.

mod common;

use nalgebra::Vector3;
use scheim_sim::aberration::{Aberrations, PupilMotion, RadialDistortion};
use scheim_sim::camera::measure::refine_corner;
use scheim_sim::camera::render::{
    render_exact_region, render_fast_reference, FastOptions, FastRenderer, SensorSpec,
};
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::raytrace::{OpticalRig, ThickLens};

/// Seed 001's camera: a Marlin F-033C's 656 x 494 sensor of 9.9 um pixels.
const SENSOR: SensorSpec = SensorSpec {
    pixel_pitch_um: 9.9,
    width_px: 656,
    height_px: 494,
    pivot_px: None,
};

const SEED_EPS: PupilMotion = PupilMotion {
    eps1_mm: -5.304,
    eps2_mm: 6.474,
};

/// The Cinegon's data sheet: f = 8.2 mm, a_n = 6.5 mm (E to H), H' 3 mm before H; the
/// entrance pupil on the pivot. Its a_x = 31.4 mm (E' to H') agrees with a_n to 0.04 mm; the
/// pupil magnification is taken from a_n, `m_p = 1 / (1 - a_n / f)`, and a_x = f (m_p - 1) from it.
struct Cinegon {
    f: f64,
    z_h: f64,
    z_h2: f64,
    z_e2: f64,
    m_p: f64,
}

const CINEGON: Cinegon = {
    let (f, a_n) = (8.2, 6.5);
    let m_p = 1.0 / (1.0 - a_n / f);
    Cinegon {
        f,
        z_h: a_n,
        z_h2: a_n - 3.0,
        z_e2: a_n - 3.0 - f * (m_p - 1.0),
        m_p,
    }
};

/// The sensor distance that focuses a fronto-parallel plane at `z` (mm, {C}): Newton's
/// equation from the focal points.
fn focus_distance(z: f64) -> f64 {
    let l = &CINEGON;
    let xn = z - (l.z_h - l.f);
    l.z_h2 + l.f - l.f * l.f / xn
}

fn rig(aberrations: Aberrations, sensor_distance: f64) -> OpticalRig {
    let l = &CINEGON;
    // The pupil form the simulator takes.
    OpticalRig::new(
        ThickLens::from_pupils(l.f, l.m_p, 0.0, l.z_e2, 1.4),
        0.0,
        0.0,
        0.0,
        0.0,
        sensor_distance,
    )
    .with_aberrations(aberrations)
    .expect("the Cinegon takes a moving pupil")
}

/// Seed 001's chief ray of `x` ({C}, lens and sensor untilted), to the pixel it reaches
/// (continuous pixels from the top-left corner). In C_En: `z_l = -x.z` (the pupil at the pivot),
/// `rho` the distance from the axis; theta solves Eq. 5's companion
/// `z_l sin t - rho cos t - (t - sin t)(eps1 + eps2 t^2) = 0`, here by bisection.
fn seed_001_pixel(x: &Vector3<f64>, eps: Option<PupilMotion>, sensor_distance: f64) -> [f64; 2] {
    let l = &CINEGON;
    let (z_l, rho) = (-x.z, x.x.hypot(x.y));
    let (e1, e2) = eps.map_or((0.0, 0.0), |m| (m.eps1_mm, m.eps2_mm));
    let g = |t: f64| z_l * t.sin() - rho * t.cos() - (t - t.sin()) * (e1 + e2 * t * t);
    let (mut lo, mut hi) = (0.0, std::f64::consts::FRAC_PI_2 - 1e-9);
    assert!(g(lo) <= 0.0 && g(hi) > 0.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if g(mid) > 0.0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let theta = 0.5 * (lo + hi);
    // Eq. 5: the crossing sigma nearer the object than E; the ray goes on, away from the
    // object's side of the axis, to H at a_n behind E (Eq. 6).
    let sigma = (theta / theta.sin() - 1.0) * (e1 + e2 * theta * theta);
    let a_n = l.z_h;
    let height = (a_n + sigma) * theta.tan();
    let (cx, cy) = if rho > 0.0 {
        (-x.x / rho, -x.y / rho)
    } else {
        (0.0, 0.0)
    };
    let q2 = [cx * height, cy * height];
    // Eq. 7-8: from the exit pupil through q2 (on H') to the sensor plane.
    let run = (sensor_distance - l.z_h2) / (l.z_h2 - l.z_e2);
    let pitch = SENSOR.pixel_pitch_um * 1e-3;
    [
        q2[0] * (1.0 + run) / pitch + SENSOR.width_px as f64 / 2.0,
        q2[1] * (1.0 + run) / pitch + SENSOR.height_px as f64 / 2.0,
    ]
}

/// A 9 x 7 chessboard of 24 mm squares, fronto-parallel at 300 mm, turned 7 degrees in its
/// plane; its inner corners in {C}.
fn board() -> (Scene, Vec<Vector3<f64>>) {
    let (cols, rows, square) = (9u32, 7u32, 24.0);
    let centre = Vector3::new(1.3, -0.7, -300.0);
    let rot = 7f64.to_radians();
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane {
            center_mm: [centre.x, centre.y, centre.z],
            normal: [0.0, 0.0, 1.0],
            width_mm: 300.0,
            height_mm: 260.0,
            texture: Texture::Chessboard {
                inner_corners: [cols, rows],
                square_mm: square,
            },
            rotation_deg: rot.to_degrees(),
        }],
    };
    let (u, v) = (
        Vector3::new(rot.cos(), rot.sin(), 0.0),
        Vector3::new(-rot.sin(), rot.cos(), 0.0),
    );
    let mut corners = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let a = (c as f64 - (cols - 1) as f64 / 2.0) * square;
            let b = (r as f64 - (rows - 1) as f64 / 2.0) * square;
            corners.push(centre + u * a + v * b);
        }
    }
    (scene, corners)
}

#[test]
fn distorted_corners_sit_where_seed_001_puts_them() {
    let (scene, corners) = board();
    let distance = focus_distance(-300.0);
    let moving = Aberrations {
        entrance_pupil_motion: Some(SEED_EPS),
        radial_distortion: None,
    };
    let mut renderer = FastRenderer::default();
    let frame = renderer.render_with(
        &rig(moving, distance),
        &SENSOR,
        &scene,
        FastOptions::supersampled(6),
    );
    let w = SENSOR.width_px as usize;
    let (mut sq_seed, mut sq_ideal, mut worst_shift) = (0.0, 0.0, 0f64);
    for x in &corners {
        let truth = seed_001_pixel(x, Some(SEED_EPS), distance);
        let ideal = seed_001_pixel(x, None, distance);
        let (fx, fy) = refine_corner(&frame.radiance, w, (truth[0] + 0.5, truth[1] - 0.4), 4);
        let found = [fx, fy];
        sq_seed += (found[0] - truth[0]).powi(2) + (found[1] - truth[1]).powi(2);
        sq_ideal += (found[0] - ideal[0]).powi(2) + (found[1] - ideal[1]).powi(2);
        worst_shift = worst_shift.max((truth[0] - ideal[0]).hypot(truth[1] - ideal[1]));
    }
    let n = corners.len() as f64;
    let (rms_seed, rms_ideal) = ((sq_seed / n).sqrt(), (sq_ideal / n).sqrt());
    eprintln!(
        "corners against seed 001: {rms_seed:.4} px RMS; against the ideal lens {rms_ideal:.2} px \
         (the pupil's motion moves a corner by up to {worst_shift:.2} px)"
    );
    // What is left is the corner estimator's own error on this wide-angle view (0.025 px on the
    // ideal lens's render of the same board).
    assert!(rms_seed < 0.05, "{rms_seed} px RMS from seed 001's model");
    assert!(
        worst_shift > 2.0,
        "the distortion is too small to test: {worst_shift} px"
    );
    assert!(rms_ideal > 20.0 * rms_seed, "{rms_ideal} vs {rms_seed}");
}

#[test]
fn the_aberrated_fast_path_computes_what_the_general_methods_do() {
    let (scene, _) = board();
    for ab in [
        Aberrations {
            entrance_pupil_motion: Some(SEED_EPS),
            radial_distortion: None,
        },
        Aberrations {
            entrance_pupil_motion: None,
            radial_distortion: Some(RadialDistortion {
                k1: -0.25,
                k2: 0.04,
            }),
        },
    ] {
        // Out of focus, so that blur is tested too.
        let r = rig(ab, focus_distance(-300.0) + 0.05);
        let a = FastRenderer::default().render(&r, &SENSOR, &scene).clone();
        let b = render_fast_reference(&r, &SENSOR, &scene);
        common::images::assert_renders_agree(&a, &b, &format!("{ab:?}"));
        assert!(a.blur_px.iter().any(|&d| d > 1.0));
    }
}

#[test]
fn the_exact_render_of_a_distorting_lens_agrees_with_the_fast_one() {
    // A window around a board corner near the field's edge, in and out of focus: the exact
    // renderer traces the pupil bundle moved onto the aberrated chief ray.
    let (scene, corners) = board();
    let moving = Aberrations {
        entrance_pupil_motion: Some(SEED_EPS),
        radial_distortion: None,
    };
    for defocus in [0.0, 0.04] {
        let distance = focus_distance(-300.0) + defocus;
        let r = rig(moving, distance);
        let p = seed_001_pixel(&corners[0], Some(SEED_EPS), distance);
        let (x0, y0, side) = (p[0] as usize - 12, p[1] as usize - 12, 24usize);
        let exact = render_exact_region(&r, &SENSOR, &scene, 400, (x0, y0, side, side));
        // Both sample each pixel at its centre.
        let mut renderer = FastRenderer::default();
        let fast = renderer.render(&r, &SENSOR, &scene);
        let w = SENSOR.width_px as usize;
        let mut sum = 0.0;
        for j in 0..side {
            for i in 0..side {
                sum += (fast.radiance[(y0 + j) * w + x0 + i] - exact[j * side + i]).abs() as f64;
            }
        }
        let mean = sum / (side * side) as f64;
        assert!(mean < 0.03, "defocus {defocus}: mean difference {mean}");
    }
}

#[test]
fn the_simulated_chief_ray_is_seed_001s() {
    // The ray tracer's chief ray (its own Newton solve and slope tables) against the
    // construction above, on and off the seed's eps, across the whole board.
    let (_, corners) = board();
    let distance = focus_distance(-300.0);
    let pitch = SENSOR.pixel_pitch_um * 1e-3;
    for eps in [None, Some(SEED_EPS)] {
        let r = rig(
            Aberrations {
                entrance_pupil_motion: eps,
                radial_distortion: None,
            },
            distance,
        );
        for x in &corners {
            let p = r.chief_ray_image(x).expect("a chief ray");
            let px = [
                p.x / pitch + SENSOR.width_px as f64 / 2.0,
                p.y / pitch + SENSOR.height_px as f64 / 2.0,
            ];
            let want = seed_001_pixel(x, eps, distance);
            let miss = (px[0] - want[0]).hypot(px[1] - want[1]);
            assert!(miss < 1e-9, "{eps:?} {x}: {miss} px");
        }
    }
}

#[test]
fn natural_vignetting_follows_cos4_of_the_angle_at_the_exit_pupil() {
    // The Cinegon focused at infinity on a uniform plane: each pixel sees cos^4 of the chief
    // ray's angle to the axis at the exit pupil (E' 31.4 mm before H', so the image side is far
    // less steep than the object side), relative to the axis.
    let l = &CINEGON;
    let distance = l.z_h2 + l.f;
    let r = rig(Aberrations::default(), distance);
    let scene = Scene {
        background: 0.0,
        planes: vec![TexturedPlane {
            center_mm: [0.0, 0.0, -5000.0],
            normal: [0.0, 0.0, 1.0],
            width_mm: 1e5,
            height_mm: 1e5,
            texture: Texture::Uniform { radiance: 0.5 },
            rotation_deg: 0.0,
        }],
    };
    let frame = FastRenderer::default().render(&r, &SENSOR, &scene).clone();
    let pitch = SENSOR.pixel_pitch_um * 1e-3;
    let (w, h) = (SENSOR.width_px as usize, SENSOR.height_px as usize);
    let mut worst: f64 = 0.0;
    for (i, j) in [
        (w / 2, h / 2),
        (w / 4, h / 3),
        (0, 0),
        (w - 1, h - 1),
        (w - 1, 0),
    ] {
        let x = (i as f64 + 0.5 - w as f64 / 2.0) * pitch;
        let y = (j as f64 + 0.5 - h as f64 / 2.0) * pitch;
        let tan = x.hypot(y) / (distance - l.z_e2);
        let cos4 = (1.0 / (1.0 + tan * tan)).powi(2);
        // The plane at 5 m, not infinity: the pupil's distance to the image grows by the
        // bellows factor, the same for every pixel; compare to the centre.
        let centre = frame.radiance[(h / 2) * w + w / 2] as f64;
        let got = frame.radiance[j * w + i] as f64 / centre;
        worst = worst.max((got - cos4).abs());
        if (i, j) == (0, 0) {
            assert!(
                cos4 < 0.985,
                "the corner is not dark enough to test: {cos4}"
            );
        }
    }
    assert!(worst < 2e-3, "{worst}");
    // On the axis, focused (almost) at infinity, the irradiance is the radiance's.
    let centre = frame.radiance[(h / 2) * w + w / 2] as f64;
    assert!((centre / 0.5 - 1.0).abs() < 5e-3, "{centre}");
}
