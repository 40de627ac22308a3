//! The all-in-focus composite, the model's registration and depth from focus (`quality`)
//! against the simulator's ground truth: a focal sweep of a scene with depth (a far wall, a
//! near plate occluding it, a plate at mid depth, a plate turned 55 deg, and a plate with
//! nothing on it), rendered by the simulator's renderer of the built-in lens (its ideal truth),
//! 12-bit with noise. The truth is the simulator's: its all-in-focus image and depth map of the
//! reference frame, and where its own chief rays image scene points in every frame.

#[path = "common/focus_stack.rs"]
mod focus_stack;

use focus_stack::*;
use nalgebra::Vector3;
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::quality::composite::fuse;
use scheimd::quality::depth::depth_map;
use scheimd::quality::refine::refine_depth;
use scheimd::quality::register::{model_registration, Registration};
use scheimd::quality::stack::NO_FRAME;

const W: u32 = 320;
const H: u32 = 256;

/// The model's homographies register every frame to the reference to the residual they
/// report, judged by where the truth's own chief rays image points of every plate; the
/// composite beats the best single frame against the true all-in-focus image by 8 dB, on the
/// pixels away from the frame's border; its index map is right on each plate; depth from
/// focus is within its bound of the truth, and its confidence low on the blank plate; the
/// generative refinement is nearer the truth than the focus peak it starts from.
#[test]
fn a_focal_sweep_fuses_and_gives_depth_against_the_truth() {
    let config = Config::builtin().expect("the built-in rig");
    let truth = SimTruth::default();
    let (scene, blank) = scene();
    let spec = sensor(4);
    let s = sweep(&config, &truth, &scene, &spec, 17);
    let optics = daemon_optics(&config, &spec);
    let r = s.poses.len() / 2;
    let regs: Vec<Registration> = s
        .poses
        .iter()
        .enumerate()
        .map(|(k, pose)| {
            model_registration(&optics, k, &s.poses[r], pose, [1800.0, 2200.0])
                .expect("a registration")
        })
        .collect();

    // Registration against the truth's correspondences: points on every plate.
    let mut worst = 0.0f64;
    for reg in &regs {
        let mut sum = 0.0;
        let mut n = 0;
        for p in &scene.planes {
            for (du, dv) in [
                (-0.3, -0.3),
                (0.3, -0.2),
                (0.0, 0.0),
                (-0.2, 0.3),
                (0.3, 0.3),
            ] {
                let t = p.normal;
                let c = Vector3::from(p.center_mm);
                let u_axis = Vector3::new(t[2], 0.0, -t[0]);
                let x = c
                    + u_axis * (du * p.width_mm.min(50.0))
                    + Vector3::y() * (dv * p.height_mm.min(40.0));
                let (Some(a), Some(b)) = (
                    truth_pixel(&s.rigs[r], &spec, &x),
                    truth_pixel(&s.rigs[reg.index], &spec, &x),
                ) else {
                    continue;
                };
                let q = reg
                    .map(&nalgebra::Vector2::new(a[0], a[1]))
                    .expect("a finite map");
                sum += (q.x - b[0]).powi(2) + (q.y - b[1]).powi(2);
                n += 1;
            }
        }
        let rms = (sum / n as f64).sqrt();
        worst = worst.max(rms);
        assert!(
            rms <= reg.residual_px + 0.01,
            "frame {}: truth says {rms} px, the model {} px",
            reg.index,
            reg.residual_px
        );
    }
    let scale = regs[0].homography[0][0] / regs[s.poses.len() - 1].homography[0][0];
    eprintln!(
        "registration: worst {worst:.2e} px against the truth; the stack's magnification \
         changes by {:.2} %",
        (scale - 1.0).abs() * 100.0
    );
    assert!(
        (scale - 1.0).abs() > 0.005,
        "the frames do need registering"
    );

    let (w, h) = (W as usize, H as usize);
    let homographies: Vec<_> = regs.iter().map(Registration::matrix).collect();
    let stack = fuse(w, h, &homographies, |k| Ok::<_, ()>(s.frames[k].clone())).unwrap();

    // Away from the border, where every frame covers the reference (the near frames see 3 %
    // less field).
    let margin = 12;
    let inner = |i: usize| {
        let (x, y) = (i % w, i / w);
        x >= margin && y >= margin && x < w - margin && y < h - margin
    };
    // The halo band: pixels a defocused nearer plate's blur reaches across one of its edges in
    // some frame (within that frame's blur radius of a depth edge, the nearer side's blur).
    // There no frame holds the farther plate sharp and unveiled, so no composite can give the
    // truth back; it is reported, and the composite is held to the truth off it.
    let truth_ref = &s.sharp_dn[r];
    let mut halo = vec![false; w * h];
    let true_depth_r: Vec<f32> = s.truth[r].depth_mm.clone();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let z = true_depth_r[i];
            let step = [i - 1, i + 1, i - w, i + w]
                .iter()
                .any(|&j| (true_depth_r[j] - z).abs() > 5.0);
            if !step {
                continue;
            }
            let reach = s
                .truth
                .iter()
                .map(|t| t.blur_px[i])
                .fold(0f32, f32::max)
                .ceil() as usize
                / 2
                + 2;
            for yy in y.saturating_sub(reach)..(y + reach + 1).min(h) {
                for xx in x.saturating_sub(reach)..(x + reach + 1).min(w) {
                    halo[yy * w + xx] = true;
                }
            }
        }
    }
    let off_halo = |i: usize| inner(i) && !halo[i];
    let in_halo = |i: usize| inner(i) && halo[i];
    let fused = psnr(&stack.composite, truth_ref, off_halo);
    let single: Vec<f64> = (0..s.frames.len())
        .map(|k| psnr(&s.frames[k], &s.sharp_dn[k], off_halo))
        .collect();
    let best = single.iter().cloned().fold(f64::MIN, f64::max);
    let halo_share = (0..w * h).filter(|&i| in_halo(i)).count() as f64
        / (0..w * h).filter(|&i| inner(i)).count() as f64;
    let fused_halo = psnr(&stack.composite, truth_ref, in_halo);
    let best_halo = (0..s.frames.len())
        .map(|k| psnr(&s.frames[k], &s.sharp_dn[k], in_halo))
        .fold(f64::MIN, f64::max);
    eprintln!(
        "PSNR off the halo band: composite {fused:.2} dB, best single frame {best:.2} dB \
         ({single:.1?}); in the band ({:.0} % of the frame): composite {fused_halo:.2} dB, best \
         frame {best_halo:.2} dB",
        halo_share * 100.0
    );
    assert!(
        fused > best + 8.0,
        "composite {fused:.2} dB, best frame {best:.2} dB"
    );
    assert!(
        fused_halo > best_halo,
        "in the halo band the composite should still beat any one frame: {fused_halo:.2} dB \
         against {best_halo:.2} dB"
    );

    // Depth from focus against the truth's depth map, on textured pixels away from depth
    // edges (no truth depth within 6 px differing by more than 5 mm).
    let depth = depth_map(&optics, &s.poses[r], &s.poses, &stack).expect("a depth map");
    let refined = refine_depth(
        &optics,
        &s.poses[r],
        &s.poses,
        &homographies,
        &stack,
        &depth,
        |k| Ok::<_, ()>(s.frames[k].clone()),
    )
    .unwrap()
    .expect("a refined depth map");
    let true_depth: Vec<f64> = s.truth[r].depth_mm.iter().map(|z| -*z as f64).collect();
    let edge = |i: usize| {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        (-6..=6).any(|dy| {
            (-6..=6).any(|dx| {
                let (xx, yy) = (x + dx, y + dy);
                xx < 0
                    || yy < 0
                    || xx >= w as isize
                    || yy >= h as isize
                    || (true_depth[yy as usize * w + xx as usize] - true_depth[i]).abs() > 5.0
            })
        })
    };
    // The blank plate's pixels: where the truth sees it.
    let on_blank = |i: usize| (true_depth[i] + blank[2]).abs() < 0.5;
    // The truth's frame position per pixel: where its depth is in focus, between the frames.
    let focus_at: Vec<f64> = s.poses.iter().map(|p| p.sensor_distance_mm).collect();
    let (mut se_mm, mut se_frames, mut n) = (0.0, 0.0, 0usize);
    let (mut se_refined_mm, mut se_refined_frames) = (0.0, 0.0);
    let (mut conf_textured, mut n_textured, mut conf_blank, mut n_blank) = (0.0, 0, 0.0, 0);
    for i in (0..w * h).filter(|&i| inner(i) && !edge(i)) {
        if on_blank(i) {
            conf_blank += depth.confidence[i] as f64;
            n_blank += 1;
            continue;
        }
        conf_textured += depth.confidence[i] as f64;
        n_textured += 1;
        let d = depth.depth_mm[i] as f64;
        assert!(d.is_finite(), "pixel {i} has no depth");
        se_mm += (d - true_depth[i]).powi(2);
        let x = Vector3::new(0.0, 0.0, -true_depth[i]);
        let sharp_at = in_focus_mm(&truth, &config, &x);
        let position = (sharp_at - focus_at[0]) / (focus_at[1] - focus_at[0]);
        se_frames += (depth.position[i] as f64 - position).powi(2);
        se_refined_mm += (refined.depth_mm[i] as f64 - true_depth[i]).powi(2);
        se_refined_frames += (refined.position[i] as f64 - position).powi(2);
        n += 1;
    }
    let rmse_mm = (se_mm / n as f64).sqrt();
    let rmse_frames = (se_frames / n as f64).sqrt();
    let refined_mm = (se_refined_mm / n as f64).sqrt();
    let refined_frames = (se_refined_frames / n as f64).sqrt();
    let spacing = 300.0 / (s.poses.len() - 1) as f64;
    let (conf_textured, conf_blank) = (
        conf_textured / n_textured as f64,
        conf_blank / n_blank as f64,
    );
    eprintln!(
        "depth: RMSE {rmse_mm:.2} mm ({rmse_frames:.3} frames; frames {spacing:.1} mm apart) \
         over {n} px; confidence {conf_textured:.3} textured, {conf_blank:.3} blank ({n_blank} px)"
    );
    eprintln!("depth refined generatively: RMSE {refined_mm:.2} mm ({refined_frames:.3} frames)");
    assert!(rmse_frames < 0.25, "{rmse_frames} frames");
    // Seed 001's generative refinement, synthesising each frame's blur from the composite
    // through the model, halves the focus peak's error here (0.46 against 0.95 mm).
    assert!(
        refined_mm < 0.65 * rmse_mm,
        "refined {refined_mm} mm against the focus peak's {rmse_mm} mm"
    );
    assert!(rmse_mm < 0.25 * spacing, "{rmse_mm} mm");
    assert!(n_blank > 200 && conf_blank < 0.5 * conf_textured);

    // The index map: on each textured plate's centre the frame nearest its focus.
    for p in scene.planes.iter().filter(|p| p.normal[0] == 0.0) {
        let c = Vector3::from(p.center_mm);
        if (c - Vector3::from(blank)).norm() < 1.0 {
            continue;
        }
        let px = truth_pixel(&s.rigs[r], &spec, &c).unwrap();
        let i = px[1] as usize * w + px[0] as usize;
        let want = ((in_focus_mm(&truth, &config, &c) - focus_at[0]) / (focus_at[1] - focus_at[0]))
            .round() as u16;
        assert_ne!(stack.index[i], NO_FRAME);
        assert!(
            stack.index[i].abs_diff(want) <= 1,
            "plate at {:?}: frame {} chosen, {want} sharpest",
            p.center_mm,
            stack.index[i]
        );
    }
}

/// A tilt sweep the model gets wrong: the truth's lens turns about a point 1 mm behind its
/// entrance pupil (the config's lens turns about its pupil) and its tilt axis homes 0.2 deg
/// off, over a wall of random texture 2 m away. Judged by where the truth's chief rays image
/// points of the wall: the model's homographies misplace it by pixels; the pixels measure
/// that to within a quarter of a pixel of the truth's figure, correct it, and after the
/// correction the truth puts the frames within 0.25 px of each other. The ideal focal sweep's
/// frames (the model right) are measured right and left alone.
#[test]
fn the_pixels_correct_a_registration_the_model_gets_wrong() {
    use scheimd::quality::align::CORRECT_ABOVE_PX;
    let config = Config::builtin().expect("the built-in rig");
    let mut truth = SimTruth {
        entrance_pupil_mm: Some(config.lens.entrance_pupil_mm + 1.0),
        ..SimTruth::default()
    };
    truth.axis_zero.lens_tilt_deg = 0.2;
    let wall = plate([0.0, 0.0, -2000.0], 0.0, [300.0, 300.0], random(0.5, 7));
    let scene = scheim_sim::camera::scene::Scene {
        background: 0.1,
        planes: vec![wall],
    };
    let spec = sensor(4);
    let d = in_focus_mm(&truth, &config, &Vector3::new(0.0, 0.0, -2000.0));
    let poses: Vec<scheimd::optics::Pose> = (0..7)
        .map(|k| scheimd::optics::Pose {
            lens_tilt: (k as f64 - 3.0).to_radians(),
            ..scheimd::optics::Pose::fronto_parallel(d)
        })
        .collect();
    let mut renderer = scheim_sim::camera::render::FastRenderer::default();
    let rigs: Vec<_> = poses.iter().map(|p| truth.rig(&config.lens, p)).collect();
    let frames: Vec<Vec<f32>> = rigs
        .iter()
        .enumerate()
        .map(|(k, rig)| {
            let r = renderer.render_with(
                rig,
                &spec,
                &scene,
                scheim_sim::camera::render::FastOptions::supersampled(2),
            );
            scheim_sim::camera::photometry::to_digital(
                &r.radiance,
                &photometry(30 + k as u64, true),
            )
            .iter()
            .map(|&v| v as f32)
            .collect()
        })
        .collect();
    let optics = daemon_optics(&config, &spec);
    let r = 3;
    // The truth's misregistration of `h` for frame k: RMS over points of the wall.
    let truth_error = |k: usize, h: &nalgebra::Matrix3<f64>| {
        let (mut sum, mut n) = (0.0, 0);
        for j in -4..=4 {
            for i in -5..=5 {
                let x = Vector3::new(i as f64 * 4.5, j as f64 * 4.5, -2000.0);
                let (Some(a), Some(b)) = (
                    truth_pixel(&rigs[r], &spec, &x),
                    truth_pixel(&rigs[k], &spec, &x),
                ) else {
                    continue;
                };
                let q = scheimd::quality::register::apply(h, &nalgebra::Vector2::new(a[0], a[1]))
                    .expect("a finite map");
                sum += (q.x - b[0]).powi(2) + (q.y - b[1]).powi(2);
                n += 1;
            }
        }
        (sum / n as f64).sqrt()
    };
    let mut worst_model = 0.0f64;
    for k in 0..poses.len() {
        let mut reg = model_registration(&optics, k, &poses[r], &poses[k], [1900.0, 2100.0])
            .expect("a registration");
        let model = truth_error(k, &reg.matrix());
        reg.check_on_pixels(&frames[r], &frames[k], W as usize, H as usize);
        let check = reg.image.clone().expect("checked");
        let after = truth_error(k, &reg.matrix());
        eprintln!(
            "frame {k}: the truth says the model is off {model:.2} px, the pixels {:.2} px \
             ({} tiles); corrected {}: the truth {after:.3} px, the pixels {:?}",
            check.measured_px.unwrap_or(f64::NAN),
            check.tiles,
            check.corrected,
            check.after_px
        );
        assert!(check.tiles >= 30, "frame {k}: {check:?}");
        let measured = check.measured_px.expect("judged");
        assert!(
            (measured - model).abs() < 0.25,
            "frame {k}: measured {measured} px, truth {model} px"
        );
        if model > 2.0 * CORRECT_ABOVE_PX {
            assert!(check.corrected, "frame {k}: {check:?}");
        }
        assert!(
            after < 0.25,
            "frame {k}: after the correction {after} px off"
        );
        worst_model = worst_model.max(model);
    }
    assert!(
        worst_model > 2.0,
        "the model must be wrong here: {worst_model} px"
    );

    // The ideal focal sweep: the model right. Frames in like focus to the reference are
    // judged and agree; frames far out of focus from it cannot be judged (their correlation a
    // plateau as wide as the blur); none is corrected.
    let ideal = SimTruth::default();
    let (scene, _) = focus_stack::scene();
    let s = sweep(&config, &ideal, &scene, &spec, 9);
    let r = s.poses.len() / 2;
    for (k, pose) in s.poses.iter().enumerate() {
        let mut reg = model_registration(&optics, k, &s.poses[r], pose, [1800.0, 2200.0])
            .expect("a registration");
        let model = reg.matrix();
        reg.check_on_pixels(&s.frames[r], &s.frames[k], W as usize, H as usize);
        let check = reg.image.clone().expect("checked");
        eprintln!("focal frame {k}: {check:?}");
        assert!(
            !check.corrected && reg.matrix() == model,
            "focal frame {k}: {check:?}"
        );
        if k.abs_diff(r) <= 1 {
            assert!(
                check.tiles >= 20 && check.measured_px.is_some_and(|m| m < 0.1),
                "focal frame {k}: {check:?}"
            );
        }
    }
}
