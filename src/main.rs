//! `scheimd`: command-line entry point.

use clap::{Parser, Subcommand};
use scheimd::api::json::parse_json;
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
    /// Run the daemon: on the rig of a config file, or on the built-in simulated rig.
    Serve {
        /// The rig's config (config/sim.toml is the built-in simulated rig, the default).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Address to bind the HTTP API to (overrides http.bind).
        #[arg(long)]
        bind: Option<std::net::SocketAddr>,
        /// Sweep storage directory (overrides storage.dir).
        #[arg(long)]
        storage: Option<PathBuf>,
    },
    /// Speed and memory figures of the daemon on the built-in simulated rig, as JSON.
    BenchDaemon {
        /// Only the software- against hardware-triggered sweeps at 0, 8 and 16 ms of link
        /// latency (about a minute instead of four).
        #[arg(long)]
        triggered: bool,
    },
    /// The built-in rig under random faults, sweeps back to back; checks exactly-once moves,
    /// frame labels against the simulator's truth, fault events, terminal sweeps and memory.
    /// Prints a JSON report; fails when a check fails.
    Soak {
        /// How long to run.
        #[arg(long, default_value_t = 1.0)]
        minutes: f64,
        /// Seeds the choice and timing of the faults.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The stage's clock against the wall's (moves run this many times faster).
        #[arg(long, default_value_t = 4.0)]
        time_scale: f64,
    },
    /// Validate a TOML config and explain what it configures.
    CheckConfig {
        /// The config file (config/sim.toml is the built-in simulated rig).
        file: PathBuf,
    },
    /// Calibrate the rig from views of a chessboard (corners at stage poses, JSON in on stdin
    /// or --input): the parameters with their standard deviations as JSON; --out writes the
    /// profile.
    Calibrate {
        #[command(flatten)]
        input: InputArgs,
        /// Write the calibration profile (the result, with provenance) to this file.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also print seed 001's Table 1 on stderr: every model fitted to the same corners
        /// (classical, fixed pupil, moving pupil), a parameter per row, with standard deviations.
        #[arg(long)]
        table: bool,
    },
    /// Work on a stored sweep's directory, offline (what the API's sweep products do).
    Sweep {
        #[command(subcommand)]
        command: SweepCommand,
    },
    /// Optics calculations: JSON in (stdin or --input), JSON out.
    Optics {
        #[command(subcommand)]
        command: OpticsCommand,
    },
}

#[derive(Subcommand)]
enum SweepCommand {
    /// The all-in-focus composite, its index map and depth from focus of the sweep in DIR,
    /// written beside its frames and named in its manifest; prints what was made (JSON).
    Composite {
        /// The sweep's directory (holding manifest.json and its frames).
        dir: PathBuf,
        /// The rig the sweep was taken on (its lens, sensor and calibration); the built-in
        /// simulated rig when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// How depth is found: `focus-peak` (each pixel's focus peak) or `generative` (the
        /// peak refined by synthesising the frames' blur from the composite; slower, finer).
        #[arg(long, default_value = "focus-peak")]
        depth: scheimd::acquisition::products::DepthMethod,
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

/// `scheimd sweep composite`: [`scheimd::acquisition::products::make_products`] on a directory.
fn sweep_composite(
    dir: &std::path::Path,
    config: Option<&std::path::Path>,
    method: scheimd::acquisition::products::DepthMethod,
) -> Result<(), ApiError> {
    use scheimd::acquisition::products::{make_products, record_products, ProductError};
    use scheimd::acquisition::storage::SweepStore;
    let config = match config {
        Some(path) => scheimd::config::Config::load(path),
        None => scheimd::config::Config::builtin(),
    }
    .map_err(ApiError::from)?;
    let optics = match &config.calibration {
        Some(active) => active.rig,
        None => scheimd::optics::RigOptics {
            lens: config.lens,
            sensor: config.sensor,
            geometry: scheimd::optics::RigGeometry::nominal(),
        },
    };
    // The sweep's directory is a sweep of the store its parent is: the store reads and writes
    // its manifest as the daemon does.
    let (Some(root), Some(id)) = (dir.parent(), dir.file_name().and_then(|n| n.to_str())) else {
        return Err(ApiError::invalid_field(
            "dir",
            format!("{}: not a sweep directory", dir.display()),
        ));
    };
    let io = |e: std::io::Error| {
        ApiError::problem(
            500,
            "io",
            "Reading or writing the sweep failed",
            format!("{}: {e}", dir.display()),
        )
    };
    let store = SweepStore::open(root).map_err(io)?;
    let manifest = store.load(id).map_err(io)?.ok_or_else(|| {
        ApiError::invalid_field("dir", format!("{}: no sweep manifest there", dir.display()))
    })?;
    let products = make_products(dir, &manifest, &optics, method).map_err(|e| match e {
        ProductError::Unusable(m) => {
            ApiError::problem(422, "sweep-unusable", "The sweep cannot be fused", m)
        }
        ProductError::Io(m) => {
            ApiError::problem(500, "io", "Reading or writing the sweep failed", m)
        }
    })?;
    record_products(&store, id, products.clone()).map_err(io)?;
    print_json(&products, true)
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

/// `scheimd soak`: the report on stdout; a failed check fails the command.
fn soak(minutes: f64, seed: u64, time_scale: f64) -> Result<(), ApiError> {
    if !(minutes.is_finite() && minutes > 0.0 && minutes <= 24.0 * 60.0) {
        return Err(ApiError::invalid_field("minutes", "must be in (0, 1440]"));
    }
    if !(time_scale.is_finite() && (0.1..=20.0).contains(&time_scale)) {
        return Err(ApiError::invalid_field(
            "time_scale",
            "must be in [0.1, 20]",
        ));
    }
    let options = scheimd::soak::SoakOptions {
        minutes,
        seed,
        time_scale,
        ..Default::default()
    };
    let report = scheimd::soak::run(&options)
        .map_err(|e| ApiError::problem(500, "soak", "The soak could not run", e))?;
    print_json(&report, true)?;
    if report["ok"] == true {
        Ok(())
    } else {
        Err(ApiError::problem(
            500,
            "soak",
            "A soak check failed",
            report["failures"].to_string(),
        ))
    }
}

/// The CLI computes; only `scheimd serve` moves a rig.
fn no_apply(apply: bool) -> Result<(), ApiError> {
    if apply {
        return Err(ApiError::invalid_field(
            "apply",
            "only the daemon moves a rig: POST this body to /v1/optics/... instead",
        ));
    }
    Ok(())
}

fn focus_cli(req: &api_optics::FocusRequest) -> Result<api_optics::FocusResponse, ApiError> {
    no_apply(req.apply)?;
    api_optics::focus(req)
}

fn volume_cli(req: &api_optics::VolumeRequest) -> Result<api_optics::VolumeResponse, ApiError> {
    no_apply(req.apply)?;
    api_optics::volume(req)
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

/// `scheimd calibrate`: the result on stdout (with `table`, the model comparison on stderr); with
/// `out`, the profile written atomically (a
/// temporary file renamed over it), and only when the fit succeeded.
fn calibrate(args: &InputArgs, out: Option<&std::path::Path>, table: bool) -> Result<(), ApiError> {
    let body = read_input(args)?;
    let req: scheimd::api::calibration::CalibrationRequest = parse_json(&body)?;
    let base = args
        .input
        .as_deref()
        .and_then(std::path::Path::parent)
        .unwrap_or(std::path::Path::new("."));
    let result = scheimd::api::calibration::calibrate(&req, base)?;
    if table {
        eprint!(
            "{}",
            scheimd::api::calibration::comparison_table(&result.comparison)
        );
    }
    if let Some(path) = out {
        let text = serde_json::to_string_pretty(&result)
            .map_err(|e| ApiError::malformed(format!("cannot encode the profile: {e}"), None))?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text + "\n")
            .and_then(|()| std::fs::rename(&tmp, path))
            .map_err(|e| {
                let _ = std::fs::remove_file(&tmp);
                ApiError::invalid_field("out", format!("cannot write {}: {e}", path.display()))
            })?;
    }
    print_json(&result, args.pretty)
}

/// The runtime's blocking pool (tokio's default is 512 threads).
const MAX_BLOCKING_THREADS: usize = 64;

fn serve(
    config: Option<PathBuf>,
    bind: Option<std::net::SocketAddr>,
    storage: Option<PathBuf>,
) -> Result<(), ApiError> {
    // No config: the built-in simulated rig, config/sim.toml as compiled in.
    let config = match config {
        Some(f) => scheimd::config::Config::load(&f),
        None => scheimd::config::Config::builtin(),
    }
    .map_err(ApiError::from)?;
    let bind = bind.unwrap_or(config.bind);
    let token = config.token.clone();
    if !bind.ip().is_loopback() && token.is_none() {
        return Err(ApiError::invalid_field(
            "http.token",
            "binding off loopback needs a config with an http.token",
        ));
    }
    let storage = storage.unwrap_or_else(|| config.storage.dir.clone());
    // Blocking work (captures, encoding, file IO) runs on at most this many threads, so that
    // the whole daemon stays inside the unit's TasksMax=128.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .max_blocking_threads(MAX_BLOCKING_THREADS)
        .build()
        .map_err(|e| ApiError::malformed(format!("cannot start the runtime: {e}"), None))?;
    let result = runtime.block_on(async {
        let state = scheimd::rig::from_config(&config, &storage, token.clone())
            .map_err(|e| ApiError::problem(503, "rig-unavailable", "The rig cannot be started", e))?;
        let sim = config.stage.port == "sim";
        let limits = config.limits;
        scheimd::serve::serve(state.state.clone(), bind, limits, |addr| {
            // Written so that a closed stdout cannot take the daemon down.
            let say = |line: String| {
                use std::io::Write;
                let _ = writeln!(std::io::stdout(), "{line}");
            };
            let rig = if sim { "the built-in simulated rig" } else { "the configured rig" };
            say(format!("scheimd on {rig}: http://{addr}/v1/status (sweeps in {})", storage.display()));
            say(format!("the operator's page: http://{addr}/ (open it in a browser)"));
            say(format!("try: curl -s http://{addr}/v1/status"));
            say(format!("     curl -s -X POST http://{addr}/v1/stage/home"));
            say(format!("     curl -s --json '{{\"sensor_distance_mm\": 160}}' http://{addr}/v1/stage/move"));
            say(format!("     curl -s -o frame.png http://{addr}/v1/camera/frame"));
            say(format!("     curl -s --json '{{\"scan\": {{\"axis\": \"sensor_distance\", \"start\": 158, \"stop\": 162, \"step\": 1}}}}' http://{addr}/v1/sweeps"));
            say(format!("     curl -sN http://{addr}/v1/events"));
        })
        .await
        .map_err(|e| ApiError::malformed(format!("cannot serve on {bind}: {e}"), None))
    });
    // Blocking tasks (a capture in flight) get a moment; then the process exits.
    runtime.shutdown_timeout(Duration::from_secs(1));
    result
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let command = cli.command.unwrap_or(Command::Serve {
        config: None,
        bind: None,
        storage: None,
    });
    let result = match command {
        Command::Serve {
            config,
            bind,
            storage,
        } => serve(config, bind, storage),
        Command::BenchDaemon { triggered } => scheimd::bench_daemon::run(triggered)
            .map_err(|e| ApiError::problem(500, "bench", "The benchmark failed", e))
            .and_then(|v| print_json(&v, true)),
        Command::Soak {
            minutes,
            seed,
            time_scale,
        } => soak(minutes, seed, time_scale),
        Command::CheckConfig { file } => match scheimd::config::Config::load(&file) {
            Ok(c) => {
                print!("{}", c.explain());
                println!("{}: ok", file.display());
                Ok(())
            }
            Err(e) => Err(ApiError::from(e)),
        },
        Command::Calibrate { input, out, table } => calibrate(&input, out.as_deref(), table),
        Command::Sweep {
            command: SweepCommand::Composite { dir, config, depth },
        } => sweep_composite(&dir, config.as_deref(), depth),
        Command::Optics { command } => match command {
            OpticsCommand::Project(a) => run_json(&a, api_optics::project),
            OpticsCommand::Focus(a) => run_json(&a, focus_cli),
            OpticsCommand::Volume(a) => run_json(&a, volume_cli),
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
