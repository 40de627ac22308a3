//! The fast renderer's physics against physics it did not write.
//!
//! * Blur across depth edges, against the exact renderer: a defocused near plate half in front
//!   of a sharp far one. Through the pupil, pixels on both sides of the near plate's edge see
//!   part near plate, part far plate; the fast renderer's layers must give the same light,
//!   where one image of nearest hits blurred pixel by pixel cannot.
//! * Diffraction: the edge spread of an in-focus slanted edge against the Airy pattern's,
//!   integrated here from J1's integral (not the simulator's series) over the pixel.

use scheim_sim::camera::render::Diffraction;
use scheim_sim::camera::render::{
    render_exact_region, FastOptions, FastRenderer, Occlusion, SensorSpec,
};
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheimd::hardware::sim_camera::optical_rig;
use scheimd::optics::{
    solve_focus, Axis, AxisSet, FocusProblem, FocusTarget, Lens, Limits, Plane, Pose,
};

const SENSOR: SensorSpec = SensorSpec {
    pixel_pitch_um: 10.0,
    width_px: 240,
    height_px: 160,
    pivot_px: None,
};

/// The far plate at 2.04 m, focused; the near one at `near_z` covers x < 0 (its right edge on
/// the axis).
fn scene(near_z: f64, far: Texture) -> Scene {
    Scene {
        background: 0.1,
        planes: vec![
            TexturedPlane {
                rotation_deg: 0.0,
                center_mm: [0.0, 0.0, -2040.0],
                normal: [0.0, 0.0, 1.0],
                width_mm: 400.0,
                height_mm: 400.0,
                texture: far,
            },
            TexturedPlane {
                rotation_deg: 0.0,
                center_mm: [-100.0, 0.0, near_z],
                normal: [0.0, 0.0, 1.0],
                width_mm: 200.0,
                height_mm: 400.0,
                texture: Texture::Uniform { radiance: 0.9 },
            },
        ],
    }
}

/// One square plate of `texture`, `side_mm` across, facing the camera on the axis at `z`.
fn facing_plate(z: f64, side_mm: f64, texture: Texture, background: f64) -> Scene {
    Scene {
        background,
        planes: vec![TexturedPlane {
            rotation_deg: 0.0,
            center_mm: [0.0, 0.0, z],
            normal: [0.0, 0.0, 1.0],
            width_mm: side_mm,
            height_mm: side_mm,
            texture,
        }],
    }
}

/// The pose (sensor distance only) that focuses the far plate.
fn focused_pose() -> Pose {
    focus_at(&scheimd::bench::iris_lens(), -2040.0)
}

/// The pose (sensor distance only) that focuses the fronto-parallel plane at `z` (mm, {C}).
fn focus_at(lens: &Lens, z: f64) -> Pose {
    let far = nalgebra::Vector3::new(0.0, 0.0, z);
    let sol = solve_focus(&FocusProblem {
        lens: *lens,
        current: Pose::fronto_parallel(160.0),
        axes: AxisSet::of(&[Axis::SensorDistance]),
        limits: Limits::none(),
        target: FocusTarget::on_plane(Plane::through(&far, &nalgebra::Vector3::z()).unwrap(), &far),
    });
    assert!(sol.reachable);
    sol.pose
}

#[test]
fn a_defocused_near_edge_spills_over_a_sharp_far_plate_as_the_exact_render_does() {
    let lens = scheimd::bench::iris_lens();
    let pose = focused_pose();
    let rig = optical_rig(&lens, &pose);
    for (far, name) in [
        (Texture::Uniform { radiance: 0.2 }, "uniform"),
        (
            Texture::Random {
                feature_mm: 1.0,
                seed: 3,
            },
            "random texture",
        ),
    ] {
        let scene = scene(-1900.0, far);
        let mut renderer = FastRenderer::default();
        let render = |renderer: &mut FastRenderer, occlusion| {
            renderer
                .render_with(
                    &rig,
                    &SENSOR,
                    &scene,
                    FastOptions {
                        occlusion,
                        ..FastOptions::default()
                    },
                )
                .clone()
        };
        let layered = render(&mut renderer, Occlusion::Layered);
        let gather = render(&mut renderer, Occlusion::Gather);
        let (w, h) = (SENSOR.width_px as usize, SENSOR.height_px as usize);
        // The near plate's blur at its edge, and the window across the edge: 2.5 blur
        // diameters wide, 8 rows.
        let row = &layered.blur_px[(h / 2) * w..(h / 2 + 1) * w];
        let blur = row.iter().copied().fold(0.0, f32::max);
        assert!(
            blur > 15.0,
            "the near plate should be well out of focus: {blur} px"
        );
        let half = (1.25 * blur) as usize;
        let (x0, y0, ww, hh) = (w / 2 - half, h / 2 - 4, 2 * half, 8);
        let exact = render_exact_region(&rig, &SENSOR, &scene, 400, (x0, y0, ww, hh));
        let worst = |r: &scheim_sim::camera::render::Rendered| {
            let mut worst: f32 = 0.0;
            for y in 0..hh {
                for x in 0..ww {
                    let d = r.radiance[(y0 + y) * w + x0 + x] - exact[y * ww + x];
                    worst = worst.max(d.abs());
                }
            }
            worst
        };
        let (e_layered, e_gather) = (worst(&layered), worst(&gather));
        println!(
            "{name}: near blur {blur:.1} px; largest difference from the exact render across \
             the edge: layered {e_layered:.3}, gather {e_gather:.3} (full scale 1)"
        );
        assert!(e_layered < 0.04, "{name}: layered {e_layered}");
        assert!(
            e_gather > 0.15,
            "{name}: the gather path should miss the spill: {e_gather}"
        );
    }
}

/// J1 from its integral, `(1/pi) int_0^pi cos(t - x sin t) dt`: the trapezoid rule on a
/// periodic integrand converges geometrically (exact to 1e-15 here with 400 points).
fn j1(x: f64) -> f64 {
    let n = 400;
    let h = std::f64::consts::PI / n as f64;
    let mut sum = 0.0;
    for k in 0..=n {
        let t = k as f64 * h;
        let wgt = if k == 0 || k == n { 0.5 } else { 1.0 };
        sum += wgt * (t - x * t.sin()).cos();
    }
    sum * h / std::f64::consts::PI
}

/// The edge spread of the Airy pattern for `lambda N` (pixels) seen through a pixel of side 1:
/// the point spread integrated over half-planes, tabulated at `d` (pixels from the edge).
fn airy_edge_spread(lambda_n_px: f64, d: &[f64]) -> Vec<f64> {
    // The line spread on a fine grid: the PSF summed along y, out to 60 lambda N.
    let step = lambda_n_px / 40.0;
    let reach = 60.0 * lambda_n_px;
    let m = (reach / step) as i64;
    // The PSF tabulated over v every 1/200 (J1 is smooth on that scale), read linearly.
    let v_max = std::f64::consts::PI * reach * 1.5 / lambda_n_px;
    let dv = 0.005;
    let table: Vec<f64> = (0..=(v_max / dv) as usize + 1)
        .map(|k| {
            let v = k as f64 * dv;
            if v < 1e-9 {
                1.0
            } else {
                (2.0 * j1(v) / v).powi(2)
            }
        })
        .collect();
    let psf = |r: f64| {
        let t = std::f64::consts::PI * r / lambda_n_px / dv;
        let k = t as usize;
        let f = t - k as f64;
        table[k] * (1.0 - f) + table[k + 1] * f
    };
    let xs: Vec<f64> = (-m..=m).map(|i| i as f64 * step).collect();
    let lsf: Vec<f64> = xs
        .iter()
        .map(|&x| xs.iter().map(|&y| psf((x * x + y * y).sqrt())).sum::<f64>())
        .collect();
    let total: f64 = lsf.iter().sum();
    let mut cum = Vec::with_capacity(xs.len());
    let mut acc = 0.0;
    for v in &lsf {
        acc += v / total;
        cum.push(acc);
    }
    let esf = |x: f64| {
        let i = ((x + reach) / step).floor();
        if i < 0.0 {
            0.0
        } else if i as usize >= cum.len() - 1 {
            1.0
        } else {
            cum[i as usize]
        }
    };
    // Through a pixel: the mean over its width (the edge is near vertical).
    d.iter()
        .map(|&x| {
            (0..50)
                .map(|k| esf(x - 0.5 + (k as f64 + 0.5) / 50.0))
                .sum::<f64>()
                / 50.0
        })
        .collect()
}

/// An edge spread tabulated at `d` scaled to run from 0 to 1 between its mean levels 20 to 40 px
/// either side of the edge.
fn normalised(d: &[f64], e: &[f64]) -> Vec<f64> {
    let level = |lo: f64, hi: f64| {
        let v: Vec<f64> = d
            .iter()
            .zip(e)
            .filter(|(x, _)| (lo..hi).contains(*x))
            .map(|(_, v)| *v)
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let (dark, bright) = (level(-40.0, -20.0), level(20.0, 40.0));
    e.iter().map(|v| (v - dark) / (bright - dark)).collect()
}

/// Distance from `lo` to `hi` (fractions of the step) of a rising edge spread tabulated at `d`.
fn rise(d: &[f64], e: &[f64], (lo, hi): (f64, f64)) -> f64 {
    let cross = |level: f64| {
        let k = e
            .iter()
            .position(|&v| v >= level)
            .expect("the edge spread rises");
        let (x0, x1, e0, e1) = (d[k - 1], d[k], e[k - 1], e[k]);
        x0 + (level - e0) / (e1 - e0) * (x1 - x0)
    };
    cross(hi) - cross(lo)
}

#[test]
fn diffraction_spreads_an_edge_as_the_airy_pattern_does() {
    const EDGE: SensorSpec = SensorSpec {
        pixel_pitch_um: 3.45,
        width_px: 128,
        height_px: 128,
        pivot_px: None,
    };
    let z = -2000.0;
    let angle = 5f64.to_radians();
    let scene = facing_plate(
        z,
        400.0,
        Texture::SlantedEdge {
            angle_deg: 90.0 - angle.to_degrees(),
        },
        0.1,
    );
    let pitch = EDGE.pixel_pitch_um * 1e-3;
    for f_number in [16.0, 8.0] {
        let lens = Lens {
            f_number,
            ..scheimd::bench::iris_lens()
        };
        let pose = focus_at(&lens, z);
        let rig = optical_rig(&lens, &pose);
        let mut renderer = FastRenderer::default();
        let mut spread = |diffraction| {
            let frame = renderer.render_with(
                &rig,
                &EDGE,
                &scene,
                FastOptions {
                    diffraction,
                    ..FastOptions::supersampled(4)
                },
            );
            // The edge's image: two of its points through the tracer's chief rays; each
            // pixel's signed distance from it, in pixels, and its value over the unvignetted
            // levels either side.
            let on_edge = |t: f64| {
                let x = nalgebra::Vector3::new(
                    t * (90f64.to_radians() - angle).cos(),
                    t * (90f64.to_radians() - angle).sin(),
                    z,
                );
                let p = rig.chief_ray_image(&x).expect("the edge images");
                (p.x / pitch + 64.0 - 0.5, p.y / pitch + 64.0 - 0.5)
            };
            let (a, b) = (on_edge(-5.0), on_edge(5.0));
            let (nx, ny) = (b.1 - a.1, -(b.0 - a.0));
            let len = (nx * nx + ny * ny).sqrt();
            let mut samples = Vec::new();
            for y in 32..96 {
                for x in 16..112 {
                    let d = ((x as f64 - a.0) * nx + (y as f64 - a.1) * ny) / len;
                    samples.push((d, frame.radiance[y * 128 + x] as f64));
                }
            }
            samples
        };
        for (name, diffraction) in [
            ("geometric", None),
            ("diffraction", Some(Diffraction::default())),
        ] {
            let samples = spread(diffraction);
            // Bins of a tenth of a pixel; the levels far from the edge; rising by distance.
            let bin = 0.25;
            let mut sums = std::collections::BTreeMap::<i64, (f64, usize)>::new();
            for &(d, v) in &samples {
                let e = sums.entry((d / bin).round() as i64).or_default();
                e.0 += v;
                e.1 += 1;
            }
            let mut d: Vec<f64> = sums.keys().map(|&k| k as f64 * bin).collect();
            let mut e: Vec<f64> = sums.values().map(|(s, n)| s / *n as f64).collect();
            if e[0] > e[e.len() - 1] {
                d = d.iter().rev().map(|x| -x).collect();
                e.reverse();
            }
            let e = normalised(&d, &e);
            // The physics: the working f-number from the tracer's exit pupil.
            let (exit, radius) = rig.exit_pupil().unwrap();
            let n_w = (rig.sensor_pivot() - exit).norm() / (2.0 * radius);
            let lambda_n_px = 850e-6 * n_w / pitch;
            let grid: Vec<f64> = (-800..=800).map(|k| k as f64 * 0.05).collect();
            let airy = airy_edge_spread(lambda_n_px, &grid);
            // Normalised as the render is, by its levels 20 to 40 px from the edge (the
            // pattern's far rings have not all arrived there).
            let airy = normalised(&grid, &airy);
            let core = rise(&d, &e, (0.2, 0.8)) / rise(&grid, &airy, (0.2, 0.8));
            let full = rise(&d, &e, (0.1, 0.9)) / rise(&grid, &airy, (0.1, 0.9));
            println!(
                "f/{f_number} (N_w {n_w:.2}, lambda N {lambda_n_px:.2} px), {name}: edge rise \
                 20-80 % {:.3} px, 10-90 % {:.3} px; over the Airy pattern's through a pixel: \
                 {core:.3}, {full:.3}",
                rise(&d, &e, (0.2, 0.8)),
                rise(&d, &e, (0.1, 0.9)),
            );
            match diffraction {
                // The core at f/8 is two pixels across: the grid widens it (module doc).
                Some(_) => {
                    assert!((full - 1.0).abs() < 0.03, "f/{f_number}: 10-90 % {full}");
                    let core_bound = if f_number >= 16.0 { 0.03 } else { 0.15 };
                    assert!(
                        (core - 1.0).abs() < core_bound,
                        "f/{f_number}: 20-80 % {core}"
                    );
                }
                None => assert!(full < 0.6, "f/{f_number}: geometric {full}"),
            }
        }
    }
}

#[test]
fn a_rolling_shutter_shears_a_frame_taken_while_the_lens_swings() {
    // Ten-row bands of a 160-row frame, the lens swinging 3 deg over the readout (turning
    // about its entrance pupil, the lens moves the image only a little: -0.18 of the angle
    // through the pupils' magnification, about 9 px a degree here).
    const SHEAR: SensorSpec = SensorSpec {
        pixel_pitch_um: 10.0,
        width_px: 240,
        height_px: 160,
        pivot_px: None,
    };
    let (w, h, bands) = (240usize, 160usize, 16usize);
    let lens = scheimd::bench::iris_lens();
    let z = -2000.0;
    let still = focus_at(&lens, z);
    let scene = facing_plate(z, 600.0, Texture::SlantedEdge { angle_deg: 90.0 }, 0.1);
    let rig_at = |b: usize| {
        let mut pose = still;
        pose.lens_swing = (3.0 * b as f64 / (bands - 1) as f64).to_radians();
        optical_rig(&lens, &pose)
    };
    let rigs: Vec<_> = (0..bands).map(rig_at).collect();
    let mut renderer = FastRenderer::default();
    let options = FastOptions::supersampled(4);
    let rolling = renderer
        .render_rolling(&rigs, &SHEAR, &scene, options)
        .clone();
    let global = renderer
        .render_with(&rigs[0], &SHEAR, &scene, options)
        .clone();
    // Where the edge crosses a row: its 50 % level between the levels 8 px either side (the
    // vignetting slopes across the row, so levels far away would move the crossing).
    let crossing = |img: &[f32], row: usize| {
        let r = &img[row * w..(row + 1) * w];
        let at = |mid: f64, from: usize, to: usize| {
            let k = (from.max(1)..to.min(w))
                .find(|&i| (r[i - 1] as f64 - mid) * (r[i] as f64 - mid) <= 0.0)
                .expect("the edge is in the row");
            let (v0, v1) = (r[k - 1] as f64, r[k] as f64);
            (k - 1) as f64 + (mid - v0) / (v1 - v0)
        };
        let rough = at(0.5 * (r[5] + r[w - 6]) as f64, 1, w).round() as usize;
        at(
            0.5 * (r[rough - 8] + r[rough + 8]) as f64,
            rough - 4,
            rough + 5,
        )
    };
    // Where the tracer's chief rays image the edge (the scene's line u = 0) on a row.
    let pitch = SHEAR.pixel_pitch_um * 1e-3;
    let predicted = |rig: &scheim_sim::raytrace::OpticalRig, row: usize| {
        let px = |y: f64| {
            let p = rig
                .chief_ray_image(&nalgebra::Vector3::new(0.0, y, z))
                .expect("the edge images");
            (
                p.x / pitch + w as f64 / 2.0 - 0.5,
                p.y / pitch + h as f64 / 2.0 - 0.5,
            )
        };
        let (a, b) = (px(-60.0), px(60.0));
        a.0 + (row as f64 - a.1) / (b.1 - a.1) * (b.0 - a.0)
    };
    let mut worst: f64 = 0.0;
    let band_rows = h / bands;
    for (b, rig) in rigs.iter().enumerate() {
        let row = b * band_rows + band_rows / 2;
        let err = crossing(&rolling.radiance, row) - predicted(rig, row);
        worst = worst.max(err.abs());
    }
    let top = crossing(&rolling.radiance, band_rows / 2);
    let bottom = crossing(&rolling.radiance, h - band_rows / 2);
    let global_shear =
        crossing(&global.radiance, h - band_rows / 2) - crossing(&global.radiance, band_rows / 2);
    println!(
        "rolling shutter: the edge moves {:.2} px from the first band to the last (global \
         shutter: {global_shear:.3} px); each band's edge within {worst:.3} px of the tracer's",
        bottom - top
    );
    // A sharp edge sampled 4 x 4 a pixel is located to about a tenth of a pixel.
    assert!(
        worst < 0.15,
        "a band's edge is {worst} px from where its pose images it"
    );
    assert!(
        (bottom - top).abs() > 20.0,
        "the shear should show: {}",
        bottom - top
    );
    assert!(
        global_shear.abs() < 0.5,
        "a global shutter has no shear: {global_shear}"
    );
}

#[test]
fn the_lens_rim_darkens_the_corners_as_traced_rays_find() {
    use scheim_sim::raytrace::{FrontRim, OpticalRig, ThickLens};
    // A short lens wide open (an 8.2 mm f/1.4 of the Cinegon's pupils) whose front rim, 10 mm
    // before the entrance pupil and 6 mm across, starts to cut bundles 17 deg off the axis.
    const WIDE: SensorSpec = SensorSpec {
        pixel_pitch_um: 9.9,
        width_px: 656,
        height_px: 494,
        pivot_px: None,
    };
    let (f, a_n) = (8.2, 6.5);
    let m_p = 1.0 / (1.0 - a_n / f);
    let z_e2 = a_n - 3.0 - f * (m_p - 1.0);
    let z = -1000.0;
    // Newton's conjugate of the plane at z, from H (a_n from E) to H' (3 mm before H).
    let sensor_distance = (a_n - 3.0) + f - f * f / (z - (a_n - f));
    let ideal = OpticalRig::new(
        ThickLens::from_pupils(f, m_p, 0.0, z_e2, 1.4),
        0.0,
        0.0,
        0.0,
        0.0,
        sensor_distance,
    );
    let rim = FrontRim {
        radius_mm: 6.0,
        distance_mm: 10.0,
    };
    let rimmed = ideal.with_front_rim(rim);
    let scene = facing_plate(z, 1e5, Texture::Uniform { radiance: 0.5 }, 0.0);
    let mut renderer = FastRenderer::default();
    let plain = renderer.render(&ideal, &WIDE, &scene).clone();
    let cut = renderer.render(&rimmed, &WIDE, &scene).clone();
    let (w, h) = (656usize, 494usize);
    let mut worst: f64 = 0.0;
    let mut corner = 1.0;
    for (i, j) in [
        (w / 2, h / 2),
        (w / 2 + 150, h / 2),
        (w - 40, h / 2 + 60),
        (w - 1, h - 1),
        (0, 0),
        (w - 1, 0),
    ] {
        let fast = cut.radiance[j * w + i] as f64 / plain.radiance[j * w + i] as f64;
        // The exact renderer counts the pupil's rays the rim lets through.
        let traced = |rig: &OpticalRig| {
            render_exact_region(rig, &WIDE, &scene, 1200, (i, j, 1, 1))[0] as f64
        };
        let exact = traced(&rimmed) / traced(&ideal);
        println!("pixel ({i}, {j}): the rim passes {fast:.4} (closed form), {exact:.4} (rays)");
        worst = worst.max((fast - exact).abs());
        if (i, j) == (0, 0) {
            corner = exact;
        }
    }
    assert!(corner < 0.8, "the corner should be cut: {corner}");
    assert!(worst < 0.01, "closed form against traced rays: {worst}");
}

#[test]
fn away_from_depth_edges_the_layers_render_what_one_image_does() {
    // Five plates at 1.88 to 2.14 m, some in front of others, focused at 2 m; supersampled
    // (fractional coverage) and not.
    let plate = |c: [f64; 3], size: f64, seed| TexturedPlane {
        rotation_deg: 0.0,
        center_mm: c,
        normal: [0.0, 0.0, 1.0],
        width_mm: size,
        height_mm: size,
        texture: Texture::Random {
            feature_mm: 0.5,
            seed,
        },
    };
    let scene = Scene {
        background: 0.1,
        planes: vec![
            plate([-16.0, -12.0, -1880.0], 22.0, 2),
            plate([-1.0, 18.0, -1960.0], 6.0, 3),
            plate([15.0, 0.0, -2010.0], 30.0, 4),
            plate([0.0, 0.0, -2140.0], 300.0, 1),
        ],
    };
    let lens = scheimd::bench::iris_lens();
    let rig = optical_rig(&lens, &focus_at(&lens, -2000.0));
    let (w, h) = (SENSOR.width_px as usize, SENSOR.height_px as usize);
    for k in [1, 2] {
        let mut renderer = FastRenderer::default();
        let mut options = FastOptions::supersampled(k);
        let layered = renderer.render_with(&rig, &SENSOR, &scene, options).clone();
        options.occlusion = Occlusion::Gather;
        let gather = renderer.render_with(&rig, &SENSOR, &scene, options).clone();
        // Pixels farther from every depth edge than the largest blur radius there.
        let reach = layered.blur_px.iter().fold(0f32, |m, v| m.max(*v)) as usize / 2 + 2;
        let depth = &layered.depth_mm;
        let near_edge = |x: usize, y: usize| {
            (y.saturating_sub(reach)..(y + reach + 1).min(h)).any(|yy| {
                (x.saturating_sub(reach)..(x + reach + 1).min(w)).any(|xx| {
                    let (a, b) = (depth[yy * w + xx], depth[y * w + x]);
                    a.is_nan() != b.is_nan() || (a - b).abs() > 5.0
                })
            })
        };
        let (mut worst, mut n): (f32, usize) = (0.0, 0);
        for y in 0..h {
            for x in 0..w {
                if near_edge(x, y) {
                    continue;
                }
                let q = y * w + x;
                worst = worst.max((layered.radiance[q] - gather.radiance[q]).abs());
                assert_eq!(layered.depth_mm[q].to_bits(), gather.depth_mm[q].to_bits());
                n += 1;
            }
        }
        println!("supersample {k}: {n} px away from depth edges, layered and gather differ by at most {worst:.2e}");
        assert!(n > 2000, "too few pixels away from the edges: {n}");
        assert!(worst < 1e-3, "supersample {k}: {worst}");
    }
}
