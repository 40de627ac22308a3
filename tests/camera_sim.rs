//! The simulated camera against the optics: focus the simulated rig on one plane of a
//! three-plane scene with a pose from scheimd's solver; sharpness must peak on that plane, and
//! the blur measured on the other planes must match the model's prediction within 10 %.

mod common;

use nalgebra::Vector3;
use scheim_sim::camera::measure::refine_corner;
use scheim_sim::camera::render::{
    render_exact_region, render_fast, render_fast_reference, SensorSpec,
};
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::raytrace::OpticalRig;
use scheimd::hardware::sim_camera::optical_rig;
use scheimd::optics::{
    blur_spot, solve_focus, Axis, AxisSet, FocusProblem, FocusTarget, Imaging, Lens, Limits, Plane,
    Pose,
};

fn lens() -> Lens {
    scheimd::bench::iris_lens()
}

const SENSOR: SensorSpec = SensorSpec {
    pixel_pitch_um: 10.0,
    width_px: 480,
    height_px: 384,
    pivot_px: None,
};

/// Three textured planes side by side at 1.96, 2.00 and 2.04 m.
fn scene() -> Scene {
    let plane = |x: f64, z: f64, seed| TexturedPlane {
        rotation_deg: 0.0,
        center_mm: [x, 0.0, z],
        normal: [0.0, 0.0, 1.0],
        width_mm: 17.0,
        height_mm: 40.0,
        texture: Texture::Random {
            feature_mm: 0.3,
            seed,
        },
    };
    Scene {
        background: 0.1,
        planes: vec![
            plane(-18.0, -1960.0, 1),
            plane(0.0, -2000.0, 2),
            plane(18.0, -2040.0, 3),
        ],
    }
}

fn plane_centres() -> [Vector3<f64>; 3] {
    [
        Vector3::new(-18.0, 0.0, -1960.0),
        Vector3::new(0.0, 0.0, -2000.0),
        Vector3::new(18.0, 0.0, -2040.0),
    ]
}

/// The pose (sensor distance only) that focuses the fronto-parallel plane through `point`.
fn focus_on(point: &Vector3<f64>) -> Pose {
    let plane = Plane::through(point, &Vector3::z()).unwrap();
    let sol = solve_focus(&FocusProblem {
        lens: lens(),
        current: Pose::fronto_parallel(160.0),
        axes: AxisSet::of(&[Axis::SensorDistance]),
        limits: Limits::none(),
        target: FocusTarget::on_plane(plane, point),
    });
    assert!(sol.reachable);
    sol.pose
}

fn rig(pose: &Pose) -> OpticalRig {
    optical_rig(&lens(), pose)
}

/// Pixel where the model says `x` images.
fn pixel_of(pose: &Pose, x: &Vector3<f64>) -> (usize, usize) {
    let p = Imaging::new(&lens(), pose)
        .unwrap()
        .chief_ray_image(x)
        .unwrap();
    let pitch = SENSOR.pixel_pitch_um * 1e-3;
    (
        (p.x / pitch + SENSOR.width_px as f64 / 2.0) as usize,
        (p.y / pitch + SENSOR.height_px as f64 / 2.0) as usize,
    )
}

/// Variance of the 4-neighbour Laplacian over a square window.
fn laplacian_variance(img: &[f32], w: usize, (cx, cy): (usize, usize), half: usize) -> f64 {
    let mut vals = Vec::new();
    for y in cy - half..cy + half {
        for x in cx - half..cx + half {
            let c = img[y * w + x] as f64;
            let l = img[y * w + x - 1] as f64
                + img[y * w + x + 1] as f64
                + img[(y - 1) * w + x] as f64
                + img[(y + 1) * w + x] as f64
                - 4.0 * c;
            vals.push(l);
        }
    }
    let mean = vals.iter().sum::<f64>() / vals.len() as f64;
    vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64
}

#[test]
fn sharpness_peaks_on_the_plane_in_focus() {
    let centres = plane_centres();
    for (k, target) in centres.iter().enumerate() {
        let pose = focus_on(target);
        let frame = render_fast(&rig(&pose), &SENSOR, &scene());
        let scores: Vec<f64> = centres
            .iter()
            .map(|c| laplacian_variance(&frame.radiance, frame.width, pixel_of(&pose, c), 20))
            .collect();
        let best = scores
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        assert_eq!(best, k, "focused on plane {k}, sharpness {scores:?}");
    }
}

/// Disc kernel of diameter `d` px, anti-aliased by 8 x 8 supersampling, normalised.
fn disc(d: f64) -> (Vec<f64>, isize) {
    let r = (d / 2.0).ceil() as isize + 1;
    let n = (2 * r + 1) as usize;
    let mut k = vec![0.0; n * n];
    for y in -r..=r {
        for x in -r..=r {
            let mut c = 0.0;
            for sy in 0..8 {
                for sx in 0..8 {
                    let px = x as f64 + (sx as f64 + 0.5) / 8.0 - 0.5;
                    let py = y as f64 + (sy as f64 + 0.5) / 8.0 - 0.5;
                    if px.hypot(py) <= d / 2.0 {
                        c += 1.0;
                    }
                }
            }
            k[((y + r) as usize) * n + (x + r) as usize] = c / 64.0;
        }
    }
    let s: f64 = k.iter().sum();
    (k.into_iter().map(|v| v / s).collect(), r)
}

#[test]
fn blur_on_the_other_planes_matches_the_model() {
    let centres = plane_centres();
    let pose = focus_on(&centres[1]);
    let rig = rig(&pose);
    let fast = render_fast(&rig, &SENSOR, &scene());
    let im = Imaging::new(&lens(), &pose).unwrap();
    for k in [0usize, 2] {
        let model_px =
            blur_spot(&im, &centres[k]).unwrap().diameter_mm() / (SENSOR.pixel_pitch_um * 1e-3);
        assert!(
            model_px > 3.0,
            "the test needs visible blur, got {model_px} px"
        );
        let (cx, cy) = pixel_of(&pose, &centres[k]);
        let half = 18usize;
        let (x0, y0) = (cx - half, cy - half);
        let exact = render_exact_region(&rig, &SENSOR, &scene(), 96, (x0, y0, 2 * half, 2 * half));
        // Fit the disc diameter that best turns the all-in-focus image into the exact render.
        let mut best = (f64::INFINITY, 0.0);
        for step in 0..60 {
            let d = model_px * (0.6 + 0.8 * step as f64 / 59.0);
            let (kern, r) = disc(d);
            let n = (2 * r + 1) as usize;
            let mut sse = 0.0;
            for y in 0..2 * half {
                for x in 0..2 * half {
                    let mut acc = 0.0;
                    for ky in -r..=r {
                        for kx in -r..=r {
                            let sx = (x0 + x) as isize + kx;
                            let sy = (y0 + y) as isize + ky;
                            acc += kern[((ky + r) as usize) * n + (kx + r) as usize]
                                * fast.sharp[sy as usize * fast.width + sx as usize] as f64;
                        }
                    }
                    sse += (acc - exact[y * 2 * half + x] as f64).powi(2);
                }
            }
            if sse < best.0 {
                best = (sse, d);
            }
        }
        let measured = best.1;
        eprintln!("plane {k}: measured blur {measured:.2} px, model {model_px:.2} px");
        let err = (measured - model_px).abs() / model_px;
        assert!(
            err < 0.10,
            "plane {k}: measured blur {measured:.2} px, model {model_px:.2} px ({:.1} %)",
            100.0 * err
        );
        // The fast renderer's own blur map agrees with the model too.
        let map = fast.blur_px[cy * fast.width + cx] as f64;
        assert!(
            (map - model_px).abs() / model_px < 0.05,
            "blur map {map} vs model {model_px}"
        );
    }
}

#[test]
fn depth_map_and_sharp_image_are_ground_truth() {
    let centres = plane_centres();
    let pose = focus_on(&centres[1]);
    let frame = render_fast(&rig(&pose), &SENSOR, &scene());
    for c in &centres {
        let (x, y) = pixel_of(&pose, c);
        let z = frame.depth_mm[y * frame.width + x] as f64;
        assert!((z - c.z).abs() < 0.01, "depth {z} vs {}", c.z);
    }
    // Background where no plane is.
    assert!(frame.depth_mm[0].is_nan());
    assert!((frame.sharp[0] - 0.1).abs() < 1e-6);
}

#[test]
fn the_fast_path_computes_what_the_general_methods_do() {
    let pose = Pose {
        lens_tilt: 3f64.to_radians(),
        lens_swing: -2f64.to_radians(),
        sensor_tilt: 1f64.to_radians(),
        sensor_swing: 0.5f64.to_radians(),
        sensor_distance_mm: 161.0,
    };
    let r = rig(&pose);
    let a = render_fast(&r, &SENSOR, &scene());
    let b = render_fast_reference(&r, &SENSOR, &scene());
    common::images::assert_renders_agree(&a, &b, "the fast path");
}

#[test]
fn a_reused_renderer_leaves_nothing_of_the_previous_frame() {
    use scheim_sim::camera::render::FastRenderer;
    let near = focus_on(&plane_centres()[0]);
    let far = Pose {
        lens_tilt: 4f64.to_radians(),
        ..focus_on(&plane_centres()[2])
    };
    use scheim_sim::camera::render::FastOptions;
    // A scene with a different background and fewer planes first, then the real one.
    let mut other = scene();
    other.background = 0.9;
    other.planes.truncate(1);
    let same = |a: &[f32], b: &[f32]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(p, q)| p == q || (p.is_nan() && q.is_nan()))
    };
    // One ray a pixel, and supersampled (whose passes sum into the kept buffers: a stale sum
    // once carried a quarter of the last frame's blur into the next).
    let gather = |k| FastOptions {
        occlusion: scheim_sim::camera::render::Occlusion::Gather,
        ..FastOptions::supersampled(k)
    };
    for options in [
        FastOptions::default(),
        FastOptions::supersampled(2),
        gather(1),
        gather(2),
    ] {
        let mut renderer = FastRenderer::default();
        // (Its plate out of focus, so that its blur map is not zero.)
        let first = renderer
            .render_with(&rig(&far), &SENSOR, &other, options)
            .clone();
        let reused = renderer
            .render_with(&rig(&near), &SENSOR, &scene(), options)
            .clone();
        let fresh = FastRenderer::default()
            .render_with(&rig(&near), &SENSOR, &scene(), options)
            .clone();
        assert!(same(&reused.sharp, &fresh.sharp), "{options:?}");
        assert!(same(&reused.radiance, &fresh.radiance), "{options:?}");
        assert!(same(&reused.depth_mm, &fresh.depth_mm), "{options:?}");
        assert!(same(&reused.blur_px, &fresh.blur_px), "{options:?}");
        // The first frame really was different, so stale contents would have shown.
        assert!(!same(&first.sharp, &fresh.sharp));
        assert!(!same(&first.blur_px, &fresh.blur_px));
    }
}

/// The disc diameter (px) that best turns `sharp` into `blurred` on the window of half-size
/// `half` around (cx, cy), searched from `lo` to `hi` in 0.5 % steps; and the RMS difference of
/// the two images there.
fn fitted_disc(
    sharp: &[f32],
    blurred: &[f32],
    w: usize,
    (cx, cy): (usize, usize),
    half: usize,
    (lo, hi): (f64, f64),
) -> f64 {
    let steps = ((hi / lo).ln() / 0.005f64.ln_1p()).ceil() as usize;
    let mut best = (f64::INFINITY, lo);
    for s in 0..=steps {
        let d = lo * (1.005f64).powi(s as i32);
        let (kern, r) = disc(d);
        let n = (2 * r + 1) as usize;
        let mut sse = 0.0;
        for y in cy - half..cy + half {
            for x in cx - half..cx + half {
                let mut acc = 0.0;
                for ky in -r..=r {
                    for kx in -r..=r {
                        let (sx, sy) = ((x as isize + kx) as usize, (y as isize + ky) as usize);
                        acc += kern[((ky + r) as usize) * n + (kx + r) as usize]
                            * sharp[sy * w + sx] as f64;
                    }
                }
                sse += (acc - blurred[y * w + x] as f64).powi(2);
            }
        }
        if sse < best.0 {
            best = (sse, d);
        }
    }
    best.1
}

/// The fast renderer's blur measured from its own pixels (the disc that best turns its
/// all-in-focus image into its render) against the diameter its blur map gives, from half a
/// pixel to 20 px: it grows with every step of the diameter past 1.13 px (no staircase), and from 2 px it is
/// within 5 % of the disc. A box whose side was rounded to an odd number of pixels measured
/// 1.68 / 1.15 / 1.04 / 1.11 times the disc at 2 / 5 / 10 / 20 px and did not change between
/// 1.25 and 1.5 px.
#[test]
fn the_fast_blur_grows_continuously_and_matches_a_disc_of_its_diameter() {
    let centre = plane_centres()[1];
    let focused = focus_on(&centre);
    let w = SENSOR.width_px as usize;
    let at = |offset_mm: f64| {
        let mut p = focused;
        p.sensor_distance_mm += offset_mm;
        let mut frame = render_fast(&rig(&p), &SENSOR, &scene());
        let c = pixel_of(&p, &centre);
        // The render is the irradiance, vignetted (by the bellows factor, here 0.83, nearly
        // flat over the window); the blur is measured on the radiance it came from.
        let window = |v: &[f32]| -> f64 {
            (c.1 - 30..c.1 + 30)
                .flat_map(|y| (c.0 - 30..c.0 + 30).map(move |x| y * w + x))
                .map(|k| v[k] as f64)
                .sum()
        };
        let gain = (window(&frame.sharp) / window(&frame.radiance)) as f32;
        assert!(
            (0.5..1.0).contains(&(1.0 / gain)),
            "vignetting {}",
            1.0 / gain
        );
        frame.radiance.iter_mut().for_each(|v| *v *= gain);
        (frame, c)
    };
    let (probe, c) = at(0.1);
    let per_mm = probe.blur_px[c.1 * w + c.0] as f64 / 0.1;
    let mut last_rms = -1.0;
    let mut ratios = Vec::new();
    // Below 1.13 px the box (of the disc's area) lies inside the pixel: no blur until then.
    for d in [0.5, 1.25, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0] {
        let (frame, c) = at(d / per_mm);
        let map = frame.blur_px[c.1 * w + c.0] as f64;
        assert!((map - d).abs() < 0.02 * d, "blur map {map} for {d}");
        let half = 12;
        let mut sq = 0.0;
        for y in c.1 - half..c.1 + half {
            for x in c.0 - half..c.0 + half {
                sq += (frame.radiance[y * w + x] as f64 - frame.sharp[y * w + x] as f64).powi(2);
            }
        }
        let rms = (sq / (4 * half * half) as f64).sqrt();
        assert!(
            rms > last_rms,
            "{d} px blurs no more than the diameter before it"
        );
        last_rms = rms;
        if d >= 2.0 {
            let fit = fitted_disc(
                &frame.sharp,
                &frame.radiance,
                w,
                c,
                half,
                (0.6 * d, 1.6 * d),
            );
            eprintln!("diameter {d} px: measured {fit:.3} px ({:.3})", fit / d);
            ratios.push((d, fit / d));
        }
    }
    assert!(
        ratios.iter().all(|(_, r)| (r - 1.0).abs() < 0.05),
        "measured over asked: {ratios:?}"
    );
}

/// Chessboard corners found in a sharp render against where the model (scheimd's optics, not
/// the simulator's tracer) images them, on a calibration board turned 7 degrees in its plane
/// and tilted 20 degrees away: sampling each pixel at its centre snaps edges to the pixel grid
/// and misplaces the corners by about 0.3 px; 36 chief rays over each pixel's area put them
/// within 0.03 px (at 100 rays 0.022 px: what is left is the corner estimator's own error on
/// slanted edges; on an untilted, unturned board 36 rays measure 0.017 px).
#[test]
fn chessboard_corners_in_a_supersampled_render_sit_where_the_model_images_them() {
    use scheim_sim::camera::render::{FastOptions, FastRenderer};
    let (square, cols, rows) = (2.0, 9u32, 6u32);
    let centre = Vector3::new(0.37, -0.21, -2000.0);
    let tilt = 20f64.to_radians();
    let rotation = 7f64.to_radians();
    let normal = Vector3::new(0.0, tilt.sin(), tilt.cos());
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane {
            center_mm: [centre.x, centre.y, centre.z],
            normal: [normal.x, normal.y, normal.z],
            width_mm: 40.0,
            height_mm: 40.0,
            texture: Texture::Chessboard {
                inner_corners: [cols, rows],
                square_mm: square,
            },
            rotation_deg: rotation.to_degrees(),
        }],
    };
    // The board's axes in {C} as the scene format documents them: u along the projection of
    // x onto the plane, v = n x u, both turned about n by the rotation.
    let u0 = (Vector3::x() - normal * normal.x).normalize();
    let v0 = normal.cross(&u0);
    let u = u0 * rotation.cos() + v0 * rotation.sin();
    let v = v0 * rotation.cos() - u0 * rotation.sin();
    let pose = focus_on(&centre);
    let im = Imaging::new(&lens(), &pose).unwrap();
    let pitch = SENSOR.pixel_pitch_um * 1e-3;
    let w = SENSOR.width_px as usize;
    let rms_error = |supersample: u32| {
        let mut renderer = FastRenderer::default();
        let frame = renderer.render_with(
            &rig(&pose),
            &SENSOR,
            &scene,
            FastOptions::supersampled(supersample),
        );
        let mut sq = 0.0;
        let mut n = 0;
        for r in 0..rows {
            for c in 0..cols {
                let a = (c as f64 - (cols - 1) as f64 / 2.0) * square;
                let b = (r as f64 - (rows - 1) as f64 / 2.0) * square;
                let corner = centre + u * a + v * b;
                let p = im.chief_ray_image(&corner).unwrap();
                let truth = (
                    p.x / pitch + SENSOR.width_px as f64 / 2.0,
                    p.y / pitch + SENSOR.height_px as f64 / 2.0,
                );
                // Start a little off, as a detector's first guess would be.
                let found = refine_corner(&frame.radiance, w, (truth.0 + 0.6, truth.1 - 0.4), 4);
                sq += (found.0 - truth.0).powi(2) + (found.1 - truth.1).powi(2);
                n += 1;
            }
        }
        (sq / n as f64).sqrt()
    };
    let point = rms_error(1);
    let area = rms_error(6);
    eprintln!("corner RMS error: {point:.3} px sampled at the centre, {area:.4} px over 6 x 6");
    assert!(area < 0.03, "{area} px RMS over the pixel's area");
    assert!(
        point > 2.0 * area,
        "{point} vs {area}: the test cannot tell them apart"
    );
}
