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
    let args = match cli.command {
        Some(Command::Stage(a)) => a,
        None => cli.stage,
    };
    match run_stage(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{e}");
            ExitCode::from(2)
        }
    }
}
