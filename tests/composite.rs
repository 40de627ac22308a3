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
use scheimd::quality::register::{model_registration, Registration};
use scheimd::quality::stack::NO_FRAME;

const W: u32 = 320;
const H: u32 = 256;

/// The model's homographies register every frame to the reference to the residual they
/// report, judged by where the truth's own chief rays image points of every plate; the
/// composite beats the best single frame against the true all-in-focus image by 8 dB, on the
/// pixels away from the frame's border; its index map is right on each plate; depth from
/// focus is within its bound of the truth, and its confidence low on the blank plate.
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
    let truth_ref = &s.sharp_dn[r];
    let fused = psnr(&stack.composite, truth_ref, inner);
    let single: Vec<f64> = (0..s.frames.len())
        .map(|k| psnr(&s.frames[k], &s.sharp_dn[k], inner))
        .collect();
    let best = single.iter().cloned().fold(f64::MIN, f64::max);
    eprintln!("PSNR: composite {fused:.2} dB, best single frame {best:.2} dB ({single:.1?})");
    assert!(
        fused > best + 8.0,
        "composite {fused:.2} dB, best frame {best:.2} dB"
    );

    // Depth from focus against the truth's depth map, on textured pixels away from depth
    // edges (no truth depth within 6 px differing by more than 5 mm).
    let depth = depth_map(&optics, &s.poses[r], &s.poses, &stack).expect("a depth map");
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
        n += 1;
    }
    let rmse_mm = (se_mm / n as f64).sqrt();
    let rmse_frames = (se_frames / n as f64).sqrt();
    let spacing = 300.0 / (s.poses.len() - 1) as f64;
    let (conf_textured, conf_blank) = (
        conf_textured / n_textured as f64,
        conf_blank / n_blank as f64,
    );
    eprintln!(
        "depth: RMSE {rmse_mm:.2} mm ({rmse_frames:.3} frames; frames {spacing:.1} mm apart) \
         over {n} px; confidence {conf_textured:.3} textured, {conf_blank:.3} blank ({n_blank} px)"
    );
    assert!(rmse_frames < 0.25, "{rmse_frames} frames");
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
