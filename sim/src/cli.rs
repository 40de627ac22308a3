//! `scheim-sim`: command line of the simulated rig.

use crate::stage::firmware::default_axes;
use crate::stage::serve::{serve, SimOptions};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "scheim-sim", version, about = "Simulated Scheimpflug rig")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    stage: StageArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the simulated stage firmware on a pty (the default).
    Stage(StageArgs),
    /// Render one frame of a scene through the thick-lens ray tracer: by default the fast
    /// renderer (one chief ray per pixel, or per subsample with --supersample, the blur as a
    /// box of the disc's second moment, layered across depth edges), with --exact N the exact
    /// one (N pupil rays a pixel).
    Render(RenderArgs),
    /// Render speed and the fast renderer's error against the exact one, as JSON.
    BenchRender,
}

#[derive(clap::Args, Clone)]
struct RenderArgs {
    /// Scene JSON (file, or inline when it starts with '{').
    #[arg(long)]
    scene: String,
    /// Lens JSON (file or inline): scheimd's pupil form or its data-sheet form (as in
    /// config/lenses), optionally with "entrance_pupil_motion": {"eps1_mm", "eps2_mm"} (seed
    /// 001's moving entrance pupil), "radial_distortion": {"k1", "k2"}, or "front_rim":
    /// {"radius_mm", "distance_mm"} (a rim that far in front of the entrance pupil clips
    /// off-axis bundles: the lens's own vignetting).
    #[arg(long)]
    lens: String,
    /// Pose JSON in degrees and mm (file or inline).
    #[arg(long)]
    pose: String,
    /// Sensor JSON {pixel_pitch_um, width_px, height_px, pivot_px: [u, v], tilt_error_deg:
    /// [tilt, swing], roll_error_deg} (the last three: how the sensor truly sits in its mount);
    /// fields left out take their defaults, 3.45 um, 1280 x 1024, centred, square.
    #[arg(long)]
    sensor: Option<String>,
    /// Photometry JSON {exposure_us, gain, electrons_per_second, full_well_e, read_noise_e, bit_depth, seed, noise, black_level_dn, dark_current_e_per_s}; fields left out take their defaults (black level 1/64 of full scale, 1 e-/s dark current); "noise": false renders the noiseless signal.
    #[arg(long)]
    photometry: Option<String>,
    /// Output image (PNG; 16-bit when bit_depth is 16).
    #[arg(long)]
    out: PathBuf,
    /// Directory for the ground truth: sharp image, depth map, blur map.
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Render exactly with this many pupil samples a pixel instead of the fast renderer.
    #[arg(long)]
    exact: Option<usize>,
    /// Fast renderer: K x K chief rays per pixel, spread over its area (1: its centre; 4 to 6
    /// put sharp edges and chessboard corners within a few hundredths of a pixel of where the
    /// optics images them, at about K^2 times the ray pass's cost).
    #[arg(long, default_value_t = 1)]
    supersample: u32,
    /// Fast renderer: how blur meets occlusion. "layered" (the default): each plane a layer
    /// blurred by its own blur, so a defocused near plane spreads over what lies behind it;
    /// "gather": one image of nearest hits, each pixel blurred by its own blur (cheaper).
    #[arg(long, default_value = "layered", value_parser = ["layered", "gather"])]
    occlusion: String,
    /// Fast renderer: diffraction, the Airy pattern of the pupil at this wavelength (nm; 850
    /// is the iris band). Off unless given: it costs a convolution of the frame.
    #[arg(long)]
    diffraction_nm: Option<f64>,
}

#[derive(clap::Args, Clone)]
struct StageArgs {
    /// Probability that a byte is lost, each direction.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Probability that a byte has one bit flipped, each direction.
    #[arg(long, default_value_t = 0.0)]
    corrupt_rate: f64,
    /// One-way latency of every byte (ms).
    #[arg(long, default_value_t = 0.0)]
    latency_ms: f64,
    /// Seed of the fault injection.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulated seconds per real second.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Keep this path a symlink to the current pty (it survives `unplug`).
    #[arg(long)]
    link: Option<PathBuf>,
    /// Unix socket for run-time fault injection (see the module docs of stage::serve).
    #[arg(long)]
    control: Option<PathBuf>,
    /// Backlash of every axis (steps).
    #[arg(long, default_value_t = 0.0)]
    backlash: f64,
}

fn check_probability(name: &str, p: f64) -> Result<(), String> {
    if (0.0..=1.0).contains(&p) {
        Ok(())
    } else {
        Err(format!("--{name} must be within [0, 1], got {p}"))
    }
}

fn run_stage(a: StageArgs) -> Result<(), String> {
    check_probability("drop-rate", a.drop_rate)?;
    check_probability("corrupt-rate", a.corrupt_rate)?;
    if !(a.latency_ms.is_finite() && a.latency_ms >= 0.0) {
        return Err("--latency-ms must be >= 0".into());
    }
    if !(a.time_scale.is_finite() && a.time_scale > 0.0) {
        return Err("--time-scale must be > 0".into());
    }
    if !(a.backlash.is_finite() && a.backlash >= 0.0) {
        return Err("--backlash must be >= 0".into());
    }
    let mut axes = default_axes();
    for ax in &mut axes {
        ax.backlash = a.backlash;
    }
    // Axes power up somewhere inside their travel, not at home.
    let start_positions = axes
        .iter()
        .enumerate()
        .map(|(i, s)| (s.min_steps as f64 + s.max_steps as f64) * 0.5 + 137.0 * (i as f64 + 1.0))
        .collect();
    serve(SimOptions {
        axes,
        start_positions,
        drop_rate: a.drop_rate,
        corrupt_rate: a.corrupt_rate,
        latency_ms: a.latency_ms,
        seed: a.seed,
        time_scale: a.time_scale,
        link: a.link,
        control: a.control,
    })
    .map_err(|e| format!("scheim-sim: {e}"))
}

/// Entry point of the `scheim-sim` binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Stage(a)) => run_stage(a),
        None => run_stage(cli.stage),
        Some(Command::Render(r)) => {
            crate::camera::cli::render_command(&crate::camera::cli::RenderArgs {
                scene: &r.scene,
                lens: &r.lens,
                pose: &r.pose,
                sensor: r.sensor.as_deref(),
                photometry: r.photometry.as_deref(),
                out: &r.out,
                truth: r.truth.as_deref(),
                exact_samples: r.exact,
                supersample: r.supersample,
                occlusion: if r.occlusion == "gather" {
                    crate::camera::render::Occlusion::Gather
                } else {
                    crate::camera::render::Occlusion::Layered
                },
                diffraction_nm: r.diffraction_nm,
            })
        }
        Some(Command::BenchRender) => crate::camera::bench::bench_command(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{e}");
            ExitCode::from(2)
        }
    }
}
