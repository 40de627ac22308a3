//! `scheimd`: command-line entry point.

use clap::{Parser, Subcommand};
use scheimd::api::error::parse_json;
use scheimd::api::{optics as api_optics, ApiError};
use std::io::Read;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "scheimd",
    version,
    about = "Controller for a motorized Scheimpflug iris camera"
)]
struct Cli {
    /// With no command: `serve` on the built-in simulated rig.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the daemon (today: on the built-in simulated rig).
    Serve {
        /// Address to bind the HTTP API to.
        #[arg(long, default_value = "127.0.0.1:8080")]
        bind: std::net::SocketAddr,
    },
    /// Validate a TOML config and explain what it configures.
    CheckConfig {
        /// The config file (config/sim.toml is the built-in simulated rig).
        file: PathBuf,
    },
    /// Optics calculations: JSON in (stdin or --input), JSON out.
    Optics {
        #[command(subcommand)]
        command: OpticsCommand,
    },
}

#[derive(Subcommand)]
enum OpticsCommand {
    /// Chief-ray image points, conjugates, magnification and blur of world points.
    Project(InputArgs),
    /// The pose that puts the plane of sharp focus on a requested plane.
    Focus(InputArgs),
    /// Best pose, coverage, iris resolution and sweeps for an iris capture volume.
    Volume(InputArgs),
    /// Speed figures of the optics as JSON (single thread).
    Bench {
        /// Points in the projection benchmark.
        #[arg(long, default_value_t = 100_000)]
        points: usize,
        /// Seconds spent measuring each figure.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
    },
}

#[derive(clap::Args)]
struct InputArgs {
    /// JSON request file; stdin when absent.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Pretty-print the response.
    #[arg(long)]
    pretty: bool,
}

fn read_input(args: &InputArgs) -> Result<String, ApiError> {
    match &args.input {
        Some(path) => std::fs::read_to_string(path)
            .map_err(|e| ApiError::malformed(format!("cannot read {}: {e}", path.display()), None)),
        None => {
            let mut s = String::new();
            std::io::stdin()
                .read_to_string(&mut s)
                .map_err(|e| ApiError::malformed(format!("cannot read stdin: {e}"), None))?;
            Ok(s)
        }
    }
}

fn print_json<T: serde::Serialize>(value: &T, pretty: bool) -> Result<(), ApiError> {
    let text = if pretty {
        serde_json::to_string_pretty(value)
    } else {
        serde_json::to_string(value)
    }
    .map_err(|e| ApiError::malformed(format!("cannot encode the response: {e}"), None))?;
    println!("{text}");
    Ok(())
}

fn run_json<Req, Resp>(
    args: &InputArgs,
    handler: fn(&Req) -> Result<Resp, ApiError>,
) -> Result<(), ApiError>
where
    Req: serde::de::DeserializeOwned,
    Resp: serde::Serialize,
{
    let body = read_input(args)?;
    let req: Req = parse_json(&body)?;
    let resp = handler(&req)?;
    print_json(&resp, args.pretty)
}

fn serve(bind: std::net::SocketAddr) -> Result<(), ApiError> {
    if !bind.ip().is_loopback() {
        return Err(ApiError::invalid_field(
            "bind",
            "binding off loopback needs a config with an http.token (not supported by the built-in rig yet)",
        ));
    }
    let runtime = tokio::runtime::Runtime::new()
        .map_err(|e| ApiError::malformed(format!("cannot start the runtime: {e}"), None))?;
    runtime.block_on(async {
        let rig = scheimd::rig::SimRig::start().map_err(|e| ApiError::malformed(format!("cannot start the simulated rig: {e}"), None))?;
        scheimd::rig::serve(rig.state.clone(), bind, |addr| {
            println!("scheimd on the built-in simulated rig: http://{addr}/v1/status");
            println!("try: curl -s http://{addr}/v1/status");
            println!("     curl -s -X POST http://{addr}/v1/stage/home");
            println!("     curl -s -X POST -d '{{\"sensor_distance_mm\": 160}}' http://{addr}/v1/stage/move");
            println!("     curl -s -o frame.png http://{addr}/v1/camera/frame");
        })
        .await
        .map_err(|e| ApiError::malformed(format!("cannot serve on {bind}: {e}"), None))
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let command = cli.command.unwrap_or(Command::Serve {
        bind: std::net::SocketAddr::from(([127, 0, 0, 1], 8080)),
    });
    let result = match command {
        Command::Serve { bind } => serve(bind),
        Command::CheckConfig { file } => match scheimd::config::Config::load(&file) {
            Ok(c) => {
                print!("{}", c.explain());
                println!("{}: ok", file.display());
                Ok(())
            }
            Err(e) => Err(ApiError::from(e)),
        },
        Command::Optics { command } => match command {
            OpticsCommand::Project(a) => run_json(&a, api_optics::project),
            OpticsCommand::Focus(a) => run_json(&a, api_optics::focus),
            OpticsCommand::Volume(a) => run_json(&a, api_optics::volume),
            OpticsCommand::Bench { points, seconds } => {
                if points == 0 || !(seconds > 0.0 && seconds.is_finite()) {
                    Err(ApiError::invalid_field(
                        "points",
                        "--points and --seconds must be > 0",
                    ))
                } else {
                    let report =
                        scheimd::bench::run_optics_bench(points, Duration::from_secs_f64(seconds));
                    print_json(&report, true)
                }
            }
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            if let Ok(json) = serde_json::to_string(&e) {
                eprintln!("{json}");
            }
            ExitCode::from(2)
        }
    }
}
