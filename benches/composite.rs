//! Issue 14's composite and depth-from-focus figures, as JSON on stdout: one focal stack of the
//! built-in rig (1280 x 1024, 12-bit with noise, the scene of tests/common/focus_stack.rs),
//! fused three ways in the same run and each held against the simulator's true all-in-focus
//! image (PSNR over the pixels 48 px in from the border):
//!
//! - ours: `quality::composite::fuse` (the model's registration, Laplacian energy per pixel,
//!   a hard mask blended over a Laplacian pyramid);
//! - a plain argmax of the absolute Laplacian per pixel, on the same registered frames;
//! - enfuse (Debian package `enfuse`, of enblend-enfuse) with its focus-stacking options
//!   (`--exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask`), on the
//!   same registered frames written as 16-bit TIFF; skipped (null) when it is not installed.
//!
//! Times are wall-clock, best of three for ours and the argmax (enfuse once: its process, not
//! the writing of its inputs), in megapixels of output per second; ours includes reading
//! nothing (the frames are in memory) but does its registration warps. Depth from focus: RMSE
//! against the truth's depth map on the textured pixels away from depth edges, and its time
//! per megapixel. Run: `cargo bench --bench composite`.

#[path = "../tests/common/focus_stack.rs"]
mod focus_stack;

use focus_stack::*;
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::quality::composite::fuse;
use scheimd::quality::depth::depth_map;
use scheimd::quality::refine::refine_depth;
use scheimd::quality::register::{model_registration, Registration};
use scheimd::quality::stack::warp;
use std::time::Instant;

const FRAMES: usize = 17;
const MARGIN: usize = 48;

fn best_of<T>(runs: usize, mut f: impl FnMut() -> T) -> (T, f64) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..runs {
        let t = Instant::now();
        let r = f();
        best = best.min(t.elapsed().as_secs_f64());
        out = Some(r);
    }
    (out.expect("a run"), best)
}

/// The plain baseline: each pixel from the frame whose absolute 4-neighbour Laplacian is
/// largest there.
fn argmax_laplacian(frames: &[Vec<f32>], w: usize, h: usize) -> Vec<f32> {
    let mut best = vec![f32::NEG_INFINITY; w * h];
    let mut out = vec![0.0f32; w * h];
    for f in frames {
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                let l = (4.0 * f[i] - f[i - 1] - f[i + 1] - f[i - w] - f[i + w]).abs();
                if l > best[i] {
                    best[i] = l;
                    out[i] = f[i];
                }
            }
        }
    }
    out
}

fn write_tiff16(path: &std::path::Path, w: usize, h: usize, data: &[f32]) {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(
        w as u32,
        h as u32,
        data.iter()
            .map(|v| v.round().clamp(0.0, 65535.0) as u16)
            .collect::<Vec<_>>(),
    )
    .expect("size");
    img.save(path).expect("a TIFF written");
}

fn enfuse(frames: &[Vec<f32>], w: usize, h: usize) -> Option<(Vec<f32>, f64)> {
    match run_enfuse(frames, w, h) {
        Ok(r) => Some(r),
        Err(e) => {
            eprintln!("enfuse: {e}");
            None
        }
    }
}

fn run_enfuse(frames: &[Vec<f32>], w: usize, h: usize) -> Result<(Vec<f32>, f64), String> {
    let dir = std::env::temp_dir().join(format!("scheimd-enfuse-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let mut inputs = vec![];
    for (k, f) in frames.iter().enumerate() {
        let p = dir.join(format!("f{k:03}.tif"));
        write_tiff16(&p, w, h, f);
        inputs.push(p);
    }
    let out = dir.join("out.tif");
    let t = Instant::now();
    let status = std::process::Command::new("enfuse")
        .args([
            "--exposure-weight=0",
            "--saturation-weight=0",
            "--contrast-weight=1",
            "--hard-mask",
            "--depth=16",
        ])
        .arg(format!("--output={}", out.display()))
        .args(&inputs)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .map_err(|e| format!("not run ({e}): install Debian's enfuse"))?;
    let elapsed = t.elapsed().as_secs_f64();
    if !status.success() {
        return Err(format!("failed: {status}"));
    }
    // enfuse writes grey and alpha, which image does not read: the tiff crate, first sample.
    let bytes = std::fs::read(&out).map_err(|e| e.to_string())?;
    let mut d =
        tiff::decoder::Decoder::new(std::io::Cursor::new(bytes)).map_err(|e| e.to_string())?;
    let samples = match d.colortype().map_err(|e| e.to_string())? {
        tiff::ColorType::Gray(16) => 1,
        tiff::ColorType::GrayA(16)
        | tiff::ColorType::Multiband {
            bit_depth: 16,
            num_samples: 2,
        } => 2,
        other => return Err(format!("enfuse wrote {other:?}")),
    };
    let pixels = match d.read_image().map_err(|e| e.to_string())? {
        tiff::decoder::DecodingResult::U16(v) => v,
        _ => return Err("enfuse wrote other than 16 bit".into()),
    };
    let _ = std::fs::remove_dir_all(&dir);
    Ok((
        pixels.iter().step_by(samples).map(|v| *v as f32).collect(),
        elapsed,
    ))
}

fn main() {
    // Only run when asked for by name or by `cargo bench` (its --bench flag).
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let config = Config::builtin().expect("the built-in rig");
    let truth = SimTruth::default();
    let (scene, blank) = scene();
    let spec = sensor(1);
    let (w, h) = (spec.width_px as usize, spec.height_px as usize);
    let t = Instant::now();
    let s = sweep(&config, &truth, &scene, &spec, FRAMES);
    let render_s = t.elapsed().as_secs_f64();
    let optics = daemon_optics(&config, &spec);
    let r = FRAMES / 2;
    let regs: Vec<Registration> = s
        .poses
        .iter()
        .enumerate()
        .map(|(k, p)| {
            model_registration(&optics, k, &s.poses[r], p, [1800.0, 2200.0]).expect("registered")
        })
        .collect();
    let homographies: Vec<_> = regs.iter().map(Registration::matrix).collect();
    let inner = |i: usize| {
        let (x, y) = (i % w, i / w);
        x >= MARGIN && y >= MARGIN && x < w - MARGIN && y < h - MARGIN
    };
    let truth_dn = &s.sharp_dn[r];
    let mp = (w * h) as f64 / 1e6;

    let (stack, ours_s) = best_of(3, || {
        fuse(w, h, &homographies, |k| Ok::<_, ()>(s.frames[k].clone())).expect("fused")
    });
    let ours_psnr = psnr(&stack.composite, truth_dn, inner);

    let registered: Vec<Vec<f32>> = s
        .frames
        .iter()
        .zip(&homographies)
        .map(|(f, m)| warp(f, w, h, m).0)
        .collect();
    let (baseline, argmax_s) = best_of(3, || argmax_laplacian(&registered, w, h));
    let argmax_psnr = psnr(&baseline, truth_dn, inner);
    let enfused = enfuse(&registered, w, h);
    let best_single = (0..FRAMES)
        .map(|k| psnr(&s.frames[k], &s.sharp_dn[k], inner))
        .fold(f64::MIN, f64::max);

    let (depth, depth_s) = best_of(3, || {
        depth_map(&optics, &s.poses[r], &s.poses, &stack).expect("a depth map")
    });
    let (refined, refined_s) = best_of(1, || {
        refine_depth(
            &optics,
            &s.poses[r],
            &s.poses,
            &homographies,
            &stack,
            &depth,
            |k| Ok::<_, ()>(s.frames[k].clone()),
        )
        .expect("frames of the stack's size")
        .expect("a refined depth map")
    });
    let true_depth: Vec<f64> = s.truth[r].depth_mm.iter().map(|z| -*z as f64).collect();
    let edge = |i: usize| {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        (-24..=24).step_by(4).any(|dy| {
            (-24..=24).step_by(4).any(|dx| {
                let (xx, yy) = (x + dx, y + dy);
                xx < 0
                    || yy < 0
                    || xx >= w as isize
                    || yy >= h as isize
                    || (true_depth[yy as usize * w + xx as usize] - true_depth[i]).abs() > 5.0
            })
        })
    };
    let (mut se, mut se_refined, mut n) = (0.0, 0.0, 0usize);
    for i in (0..w * h).filter(|&i| inner(i) && (true_depth[i] + blank[2]).abs() > 0.5 && !edge(i))
    {
        se += (depth.depth_mm[i] as f64 - true_depth[i]).powi(2);
        se_refined += (refined.depth_mm[i] as f64 - true_depth[i]).powi(2);
        n += 1;
    }
    let report = serde_json::json!({
        "stack": { "frames": FRAMES, "width_px": w, "height_px": h, "bit_depth": 12, "render_s": render_s },
        "psnr_db": {
            "ours": ours_psnr,
            "argmax_laplacian": argmax_psnr,
            "enfuse_hard_mask": enfused.as_ref().map(|(img, _)| psnr(img, truth_dn, inner)),
            "best_single_frame": best_single,
        },
        "megapixels_per_s": {
            "ours": mp / ours_s,
            "argmax_laplacian": mp / argmax_s,
            "enfuse_hard_mask": enfused.as_ref().map(|(_, t)| mp / t),
        },
        "seconds": { "ours": ours_s, "argmax_laplacian": argmax_s, "enfuse_hard_mask": enfused.as_ref().map(|(_, t)| *t) },
        "ours_speed_over_enfuse": enfused.as_ref().map(|(_, t)| t / ours_s),
        "depth_from_focus": {
            "rmse_mm": (se / n as f64).sqrt(),
            "pixels": n,
            "frame_spacing_mm": 300.0 / (FRAMES - 1) as f64,
            "seconds_per_megapixel": depth_s / mp,
        },
        "depth_refined_generatively": {
            "rmse_mm": (se_refined / n as f64).sqrt(),
            "seconds_per_megapixel": refined_s / mp,
        },
    });
    println!("{}", serde_json::to_string_pretty(&report).expect("JSON"));
}
