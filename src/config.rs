//! The daemon's configuration: TOML, validated as a whole, every error naming its key
//! (`axes[2].soft_max`, `http.token`). `scheimd check-config FILE` runs this and explains what it
//! read.

use crate::calibration::profile::{ActiveCalibration, Profile};
use crate::hardware::stage::AxisConfig;
use crate::optics::{InvalidInput, Lens, LensDatasheet, SensorGrid};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// The lens: inline in either form, or a profile file (JSON or TOML, relative to the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum LensSpec {
    Profile { profile: PathBuf },
    Pupils(Lens),
    Datasheet(LensDatasheet),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// A serial device path, or "sim" for the built-in simulated rig.
    pub port: String,
    #[serde(default = "default_baud")]
    pub baud: u32,
}

fn default_baud() -> u32 {
    115_200
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraBackend {
    Sim,
    Aravis,
    V4l2,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub backend: CameraBackend,
    /// Aravis: device id or address; V4L2: /dev/videoN. Unused for the simulator.
    #[serde(default)]
    pub device: Option<String>,
    #[serde(default = "default_exposure")]
    pub exposure_us: f64,
    #[serde(default)]
    pub gain_db: f64,
    #[serde(default = "default_format")]
    pub pixel_format: crate::hardware::PixelFormat,
    /// Aravis: the camera's input that the stage controller's trigger output is wired to, as
    /// its GenICam name (SFNC `TriggerSource`, e.g. "Line0"). With it sweeps run triggered
    /// by the stage (README "Triggered sweeps"); absent, the camera is triggered in software.
    #[serde(default)]
    pub trigger_line: Option<String>,
    /// The sensor's shutter, for a wired trigger: `"global"` (the default; the next move
    /// starts once the exposure ends) or `"rolling"` (the pose is held through the readout).
    #[serde(default)]
    pub shutter: crate::hardware::camera::Shutter,
    /// A full frame's readout (us): what a rolling shutter holds the pose for after the
    /// exposure (required with it); for a global shutter only reported.
    #[serde(default)]
    pub readout_us: Option<f64>,
}

impl CameraConfig {
    /// The trigger input the config says is wired, if any.
    pub fn trigger_input(&self) -> Option<(String, crate::hardware::camera::TriggerInput)> {
        let line = self.trigger_line.clone()?;
        Some((
            line,
            crate::hardware::camera::TriggerInput {
                global_shutter: self.shutter == crate::hardware::camera::Shutter::Global,
                readout_us: self.readout_us.unwrap_or(0.0),
            },
        ))
    }
}

/// `[camera] trigger_line`, `shutter` and `readout_us`: a GenICam line name on an Aravis
/// camera (the simulated rig says `[sim] trigger_wired`; V4L2 has no trigger input), and a
/// rolling shutter's readout.
fn check_trigger_wiring(c: &CameraConfig) -> Result<(), InvalidInput> {
    if let Some(line) = &c.trigger_line {
        let named = !line.is_empty()
            && line.len() <= 64
            && line.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_');
        if !named {
            return Err(InvalidInput::new(
                "camera.trigger_line",
                format!("{line:?} is not a GenICam line name (such as \"Line0\")"),
            ));
        }
        match c.backend {
            CameraBackend::Aravis => {}
            CameraBackend::Sim => {
                return Err(InvalidInput::new(
                    "camera.trigger_line",
                    "the simulated camera's input is wired by [sim] trigger_wired",
                ))
            }
            CameraBackend::V4l2 => {
                return Err(InvalidInput::new(
                    "camera.trigger_line",
                    "a V4L2 camera has no trigger input",
                ))
            }
        }
    }
    if let Some(r) = c.readout_us {
        if !(r.is_finite() && r > 0.0 && r <= 1e6) {
            return Err(InvalidInput::new(
                "camera.readout_us",
                "must be > 0 and at most 1 s (1000000 us)",
            ));
        }
    }
    let rolling = c.shutter == crate::hardware::camera::Shutter::Rolling;
    if rolling && c.trigger_line.is_some() && c.readout_us.is_none() {
        return Err(InvalidInput::new(
            "camera.readout_us",
            "a rolling shutter on a wired trigger needs its readout: the pose is held through it",
        ));
    }
    Ok(())
}

fn default_exposure() -> f64 {
    10_000.0
}
fn default_format() -> crate::hardware::PixelFormat {
    crate::hardware::PixelFormat::Mono8
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StorageConfig {
    pub dir: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HttpConfig {
    #[serde(default = "default_bind")]
    pub bind: String,
    /// Bearer token for mutating calls; required when bound off loopback.
    #[serde(default)]
    pub token: Option<String>,
    /// Host names (besides its addresses, and `localhost` on loopback) under which browsers
    /// may reach the daemon; any other `Host` or `Origin` is refused (DNS rebinding).
    #[serde(default)]
    pub allowed_hosts: Vec<String>,
    /// Connections served at once; more are answered 503 and closed.
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// Seconds a client has to send a request's headers, and an idle keep-alive connection
    /// stays open.
    #[serde(default = "default_header_timeout")]
    pub header_read_timeout_s: f64,
}

fn default_bind() -> String {
    "127.0.0.1:8080".into()
}

fn default_max_connections() -> usize {
    crate::serve::DEFAULT_MAX_CONNECTIONS
}

fn default_header_timeout() -> f64 {
    crate::serve::DEFAULT_HEADER_READ_TIMEOUT.as_secs_f64()
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            bind: default_bind(),
            token: None,
            allowed_hosts: Vec::new(),
            max_connections: default_max_connections(),
            header_read_timeout_s: default_header_timeout(),
        }
    }
}

/// The file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    pub lens: LensSpec,
    /// A calibration profile (what `scheimd calibrate --out` writes), relative to the config:
    /// the optics then use the lens, sensor and axis zeros it measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<PathBuf>,
    pub sensor: SensorGrid,
    pub axes: Vec<AxisConfig>,
    pub stage: StageConfig,
    pub camera: CameraConfig,
    pub storage: StorageConfig,
    #[serde(default)]
    pub http: HttpConfig,
    #[serde(default)]
    pub sim: SimConfig,
}

/// `[sim]`: what only the simulator reads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// `[sim.truth]`: how the simulated rig truly differs from this config (axis zero offsets,
    /// the sensor off square, rolled or off centre), which the daemon is never told; its
    /// simulated camera renders it, so the rig, like a real one, is not its data sheet.
    #[serde(default)]
    pub truth: crate::hardware::sim_camera::SimTruth,
    /// `[sim.camera]`: how the simulated camera renders (shutter, occlusion, diffraction).
    #[serde(default)]
    pub camera: crate::hardware::sim_camera::SimCameraOptions,
    /// The simulated stage's trigger output wired to the simulated camera's trigger input
    /// (default true): sweeps run triggered. False: no cable, sweeps trigger in software.
    #[serde(default = "wired")]
    pub trigger_wired: bool,
}

fn wired() -> bool {
    true
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            truth: Default::default(),
            camera: Default::default(),
            trigger_wired: true,
        }
    }
}

/// A validated configuration, the lens resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// The lens and sensor as configured (a calibration starts from these).
    pub lens: Lens,
    pub sensor: SensorGrid,
    /// The calibration the optics run with, if the config names one.
    pub calibration: Option<ActiveCalibration>,
    pub axes: Vec<AxisConfig>,
    pub stage: StageConfig,
    pub camera: CameraConfig,
    pub storage: StorageConfig,
    pub bind: SocketAddr,
    pub token: Option<String>,
    pub allowed_hosts: Vec<String>,
    pub limits: crate::serve::ServeLimits,
    /// `[sim.truth]`, for the simulated camera only.
    pub sim_truth: crate::hardware::sim_camera::SimTruth,
    /// `[sim.camera]`, for the simulated camera only.
    pub sim_camera: crate::hardware::sim_camera::SimCameraOptions,
    /// `[sim] trigger_wired`, for the built-in simulated rig only.
    pub sim_trigger_wired: bool,
}

/// Shortest bearer token accepted.
pub const MIN_TOKEN_LEN: usize = 16;

/// Where the built-in rig's files are found: compiled in, so that plain `scheimd` runs the
/// rig of config/sim.toml without the source tree.
const BUILTIN_BASE: &str = "<built-in>";
const BUILTIN_FILES: &[(&str, &str)] = &[
    ("sim.toml", include_str!("../config/sim.toml")),
    (
        "lenses/iris-150mm.json",
        include_str!("../config/lenses/iris-150mm.json"),
    ),
];

/// A file's text, from the compiled-in copies when `path` is under [`BUILTIN_BASE`].
fn read_text(path: &Path) -> std::io::Result<String> {
    match path.strip_prefix(BUILTIN_BASE) {
        Ok(rel) => BUILTIN_FILES
            .iter()
            .find(|(name, _)| Path::new(name) == rel)
            .map(|(_, text)| text.to_string())
            .ok_or_else(|| std::io::Error::from(std::io::ErrorKind::NotFound)),
        Err(_) => std::fs::read_to_string(path),
    }
}

fn load_lens_profile(path: &Path) -> Result<Lens, InvalidInput> {
    let text = read_text(path).map_err(|e| {
        InvalidInput::new(
            "lens.profile",
            format!("cannot read {}: {e}", path.display()),
        )
    })?;
    let spec: LensSpec = if path.extension().is_some_and(|e| e == "toml") {
        toml::from_str(&text)
            .map_err(|e| InvalidInput::new("lens.profile", format!("{}: {e}", path.display())))?
    } else {
        serde_json::from_str(&text)
            .map_err(|e| InvalidInput::new("lens.profile", format!("{}: {e}", path.display())))?
    };
    match spec {
        LensSpec::Pupils(l) => l.validate().map(|_| l),
        LensSpec::Datasheet(d) => Lens::from_datasheet(&d),
        LensSpec::Profile { .. } => Err(InvalidInput::new(
            "lens.profile",
            "a profile cannot point at another profile",
        )),
    }
}

/// A calibration profile, checked against the config's lens and sensor; errors name
/// `calibration` (or the profile's field under it).
fn load_calibration(
    path: &Path,
    lens: &Lens,
    sensor: &SensorGrid,
) -> Result<ActiveCalibration, InvalidInput> {
    let text = read_text(path).map_err(|e| {
        InvalidInput::new(
            "calibration",
            format!("cannot read {}: {e}", path.display()),
        )
    })?;
    let in_file =
        |e: InvalidInput| InvalidInput::new(e.field, format!("{}: {}", path.display(), e.message));
    let profile = Profile::parse(&text).map_err(in_file)?;
    let rig = profile.rig_optics(lens, sensor).map_err(in_file)?;
    Ok(ActiveCalibration {
        path: path.to_path_buf(),
        profile,
        rig,
    })
}

impl Config {
    /// Parses and validates a config file; relative paths resolve against its directory.
    pub fn load(path: &Path) -> Result<Config, InvalidInput> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| InvalidInput::new("", format!("cannot read {}: {e}", path.display())))?;
        Config::parse(&text, path.parent().unwrap_or(Path::new(".")))
    }

    /// The built-in simulated rig: config/sim.toml as compiled in (its lens profile too), the
    /// rig plain `scheimd` serves.
    pub fn builtin() -> Result<Config, InvalidInput> {
        let base = Path::new(BUILTIN_BASE);
        let text = read_text(&base.join("sim.toml"))
            .map_err(|e| InvalidInput::new("", format!("the built-in config: {e}")))?;
        Config::parse(&text, base)
    }

    pub fn parse(text: &str, base: &Path) -> Result<Config, InvalidInput> {
        let de = toml::Deserializer::new(text);
        let file: ConfigFile = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            InvalidInput::new(
                if path == "." { String::new() } else { path },
                e.into_inner().message().to_string(),
            )
        })?;
        Config::validate(file, base)
    }

    pub fn validate(file: ConfigFile, base: &Path) -> Result<Config, InvalidInput> {
        let lens = match &file.lens {
            LensSpec::Pupils(l) => l.validate().map(|_| *l)?,
            LensSpec::Datasheet(d) => Lens::from_datasheet(d)?,
            LensSpec::Profile { profile } => load_lens_profile(&base.join(profile))?,
        };
        file.sensor.validate()?;
        let calibration = match &file.calibration {
            Some(rel) => Some(load_calibration(&base.join(rel), &lens, &file.sensor)?),
            None => None,
        };
        if file.axes.is_empty() {
            return Err(InvalidInput::new("axes", "a rig needs at least one axis"));
        }
        let mut names = HashSet::new();
        let mut numbers = HashSet::new();
        for (i, a) in file.axes.iter().enumerate() {
            let field = format!("axes[{i}]");
            a.validate(&field)?;
            if !names.insert(a.axis) {
                return Err(InvalidInput::new(
                    format!("{field}.axis"),
                    format!("{} is configured twice", a.axis),
                ));
            }
            if !numbers.insert(a.firmware_axis) {
                return Err(InvalidInput::new(
                    format!("{field}.firmware_axis"),
                    format!("firmware axis {} is used twice", a.firmware_axis),
                ));
            }
        }
        if file.stage.port.trim().is_empty() {
            return Err(InvalidInput::new(
                "stage.port",
                "must be a serial device path or \"sim\"",
            ));
        }
        if file.stage.baud == 0 {
            return Err(InvalidInput::new("stage.baud", "must be > 0"));
        }
        file.sim.truth.validate("sim.truth")?;
        file.sim.truth.check_with(&lens, "sim.truth")?;
        file.sim.camera.validate("sim.camera")?;
        let c = &file.camera;
        if !(c.exposure_us.is_finite() && c.exposure_us > 0.0) {
            return Err(InvalidInput::new("camera.exposure_us", "must be > 0"));
        }
        if !(c.gain_db.is_finite() && (0.0..=48.0).contains(&c.gain_db)) {
            return Err(InvalidInput::new(
                "camera.gain_db",
                "must be within 0..=48 dB",
            ));
        }
        if c.backend != CameraBackend::Sim
            && c.device.as_deref().is_none_or(|d| d.trim().is_empty())
        {
            return Err(InvalidInput::new(
                "camera.device",
                "the aravis and v4l2 backends need a device",
            ));
        }
        check_trigger_wiring(c)?;
        if file.storage.dir.as_os_str().is_empty() {
            return Err(InvalidInput::new("storage.dir", "must not be empty"));
        }
        let bind: SocketAddr = file.http.bind.parse().map_err(|e| {
            InvalidInput::new(
                "http.bind",
                format!("{:?} is not an address:port ({e})", file.http.bind),
            )
        })?;
        let token = file.http.token.clone();
        if let Some(t) = &token {
            // A header value carries visible ASCII; white space would be trimmed off it, and a
            // token of spaces is no secret.
            if t.len() < MIN_TOKEN_LEN || !t.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(InvalidInput::new(
                    "http.token",
                    format!(
                        "must be at least {MIN_TOKEN_LEN} visible ASCII characters, no white \
                         space"
                    ),
                ));
            }
            let distinct: std::collections::BTreeSet<u8> = t.bytes().collect();
            if distinct.len() < 8 {
                return Err(InvalidInput::new(
                    "http.token",
                    "is too regular: use a random string (openssl rand -hex 24)",
                ));
            }
        }
        for (i, h) in file.http.allowed_hosts.iter().enumerate() {
            let plain = !h.is_empty()
                && h.len() <= 253
                && h.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.');
            if !plain {
                return Err(InvalidInput::new(
                    format!("http.allowed_hosts[{i}]"),
                    format!("{h:?} is not a host name"),
                ));
            }
        }
        if !(1..=65_536).contains(&file.http.max_connections) {
            return Err(InvalidInput::new(
                "http.max_connections",
                "must be 1 to 65536",
            ));
        }
        let t = file.http.header_read_timeout_s;
        if !(t.is_finite() && (0.1..=3600.0).contains(&t)) {
            return Err(InvalidInput::new(
                "http.header_read_timeout_s",
                "must be 0.1 to 3600 seconds",
            ));
        }
        if !bind.ip().is_loopback() && token.is_none() {
            return Err(InvalidInput::new(
                "http.token",
                format!("binding to {bind} (not loopback) needs a token"),
            ));
        }
        let storage = StorageConfig {
            dir: if file.storage.dir.is_absolute() {
                file.storage.dir.clone()
            } else {
                base.join(&file.storage.dir)
            },
        };
        Ok(Config {
            lens,
            sensor: file.sensor,
            calibration,
            axes: file.axes,
            stage: file.stage,
            camera: file.camera,
            storage,
            bind,
            token,
            allowed_hosts: file.http.allowed_hosts.clone(),
            limits: crate::serve::ServeLimits {
                max_connections: file.http.max_connections,
                header_read_timeout: std::time::Duration::from_secs_f64(t),
            },
            sim_truth: file.sim.truth,
            sim_camera: file.sim.camera,
            sim_trigger_wired: file.sim.trigger_wired,
        })
    }

    /// What `check-config` prints: the resolved values a person would want to see.
    pub fn explain(&self) -> String {
        let l = &self.lens;
        let mut out = String::new();
        out.push_str(&format!(
            "lens: f = {} mm, N = {}, m_p = {:.4}, entrance pupil {} mm and exit pupil {} mm from the pivot\n      principal points H at {:.3} mm, H' at {:.3} mm\n",
            l.focal_length_mm,
            l.f_number,
            l.pupil_magnification,
            l.entrance_pupil_mm,
            l.exit_pupil_mm,
            l.front_principal_mm(),
            l.rear_principal_mm()
        ));
        let s = &self.sensor;
        out.push_str(&format!(
            "sensor: {} x {} px at {} um ({:.2} x {:.2} mm)\n",
            s.width_px,
            s.height_px,
            s.pixel_pitch_um,
            s.width_px as f64 * s.pitch_mm(),
            s.height_px as f64 * s.pitch_mm()
        ));
        match &self.calibration {
            None => out.push_str(
                "calibration: none (the optics use the lens, sensor and axes as written)\n",
            ),
            Some(c) => {
                let r = &c.rig;
                let g = &r.geometry;
                let pivot = r.sensor.pivot();
                out.push_str(&format!(
                    "calibration: {} ({}, {} views, rms {:.3} px, {})\n      entrance pupil {:.3} mm, exit pupil {:.3} mm; pivot pixel ({:.2}, {:.2})\n      axis zeros: lens tilt {:+.4} deg, lens swing {:+.4} deg, sensor tilt {:+.4} deg, sensor distance {:+.4} mm\n",
                    c.path.display(),
                    c.profile.model,
                    c.profile.provenance.views,
                    c.profile.rms_px,
                    c.profile.provenance.date,
                    r.lens.entrance_pupil_mm,
                    r.lens.exit_pupil_mm,
                    pivot.x,
                    pivot.y,
                    g.lens_tilt_zero.to_degrees(),
                    g.lens_swing_zero.to_degrees(),
                    g.sensor_tilt_zero.to_degrees(),
                    g.sensor_distance_zero_mm,
                ));
            }
        }
        for a in &self.axes {
            let unit = a.axis.external_unit();
            out.push_str(&format!(
                "axis {:<15} firmware #{}: {} steps/{unit}, soft limits [{}, {}] {unit}, {} {unit}/s, {} {unit}/s^2, settle {} ms; full-range move {:.2} s\n",
                a.axis.name(),
                a.firmware_axis,
                a.steps_per_unit,
                a.soft_min,
                a.soft_max,
                a.max_velocity,
                a.max_accel,
                a.settle_ms,
                a.move_time_s(a.soft_max - a.soft_min)
            ));
        }
        out.push_str(&format!(
            "stage: {} at {} baud\n",
            self.stage.port, self.stage.baud
        ));
        out.push_str(&format!(
            "camera: {:?}{} ({:?}, {} us, {} dB)\n",
            self.camera.backend,
            self.camera
                .device
                .as_ref()
                .map_or(String::new(), |d| format!(" {d}")),
            self.camera.pixel_format,
            self.camera.exposure_us,
            self.camera.gain_db
        ));
        let compiled = match self.camera.backend {
            CameraBackend::Aravis => cfg!(feature = "aravis"),
            CameraBackend::V4l2 => cfg!(feature = "v4l2"),
            CameraBackend::Sim => true,
        };
        if !compiled {
            out.push_str("warning: this scheimd was built without that camera backend's feature\n");
        }
        match self.camera.trigger_input() {
            Some((line, input)) => out.push_str(&format!(
                "camera trigger: {line} wired to the stage's trigger output ({} shutter{}): \
                 sweeps run triggered by the stage\n",
                if input.global_shutter {
                    "global"
                } else {
                    "rolling"
                },
                self.camera
                    .readout_us
                    .map_or(String::new(), |r| format!(", readout {r} us")),
            )),
            None if self.camera.backend != CameraBackend::Sim => out.push_str(
                "camera trigger: no trigger_line, so sweeps trigger the camera in software\n",
            ),
            None => {}
        }
        out.push_str(&format!("storage: {}\n", self.storage.dir.display()));
        out.push_str(&format!(
            "http: {}{}\n",
            self.bind,
            if self.token.is_some() {
                " (token required for mutating calls)"
            } else {
                " (loopback, no token)"
            }
        ));
        if !self.sim_trigger_wired {
            out.push_str(
                "sim.trigger_wired = false: no cable from the stage's trigger output to the \
                 camera; sweeps trigger in software\n",
            );
        }
        if self.sim_truth != crate::hardware::sim_camera::SimTruth::default() {
            out.push_str(&format!(
                "sim.truth: the simulated camera renders a rig that differs from this config \
                 (hidden from the daemon): {}\n",
                serde_json::to_string(&self.sim_truth).unwrap_or_default()
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built-in rig made perfect (no `[sim.truth]`), which these tests add to.
    fn sim_toml() -> String {
        std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/sim-ideal.toml"
        ))
        .unwrap()
    }

    #[test]
    fn the_built_in_rig_is_config_sim_toml_and_sim_ideal_is_it_without_its_truth() {
        let real = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sim.toml"))
            .unwrap();
        let builtin = Config::builtin().expect("the built-in config is valid");
        let from_file = Config::load(&base().join("sim.toml")).expect("sim.toml is valid");
        assert_eq!(builtin.sensor, from_file.sensor);
        assert_eq!(builtin.lens, from_file.lens);
        assert_eq!(builtin.sim_truth, from_file.sim_truth);
        assert_eq!(builtin.storage.dir, from_file.storage.dir);
        // The built-in rig needs calibrating: its truth is not its config.
        let truth = builtin.sim_truth;
        assert_ne!(truth, crate::hardware::sim_camera::SimTruth::default());
        assert!(truth.entrance_pupil_motion.is_some() && truth.entrance_pupil_mm.is_some());
        let ideal = Config::load(&base().join("sim-ideal.toml")).expect("sim-ideal is valid");
        assert_eq!(
            ideal.sim_truth,
            crate::hardware::sim_camera::SimTruth::default()
        );
        // Apart from their leading comments and the truth, the two files are one.
        let body = |text: &str| -> Vec<String> {
            let text = text
                .split("\n# How the simulated rig truly differs")
                .next()
                .unwrap_or(text);
            text.lines()
                .skip_while(|l| l.starts_with('#') || l.is_empty())
                .map(str::to_string)
                .collect()
        };
        assert_eq!(body(&real), body(&sim_toml()));
        let has_table = |text: &str| text.lines().any(|l| l.trim() == "[sim.truth]");
        assert!(has_table(&real) && !has_table(&sim_toml()));
    }

    fn base() -> PathBuf {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/config"))
    }

    #[test]
    fn shipped_configs_validate() {
        for name in ["sim.toml", "sim-ideal.toml", "rig-example.toml"] {
            let path = base().join(name);
            let c = Config::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!c.explain().is_empty());
        }
    }

    /// `[camera] trigger_line`: an Aravis camera's wired input, with its shutter; refused
    /// on the other backends and without a rolling shutter's readout, naming the key.
    #[test]
    fn the_camera_trigger_wiring_is_checked_and_explained() {
        let rig = std::fs::read_to_string(base().join("rig-example.toml")).expect("example");
        let c = Config::parse(&rig, &base()).expect("the example parses");
        let (line, input) = c.camera.trigger_input().expect("the example is wired");
        assert_eq!(line, "Line0");
        assert!(input.global_shutter);
        assert!(c.explain().contains("Line0 wired"), "{}", c.explain());
        let unwired = rig.replace("trigger_line = \"Line0\"\n", "");
        assert_ne!(unwired, rig);
        let c = Config::parse(&unwired, &base()).expect("unwired parses");
        assert!(c.camera.trigger_input().is_none());
        assert!(c.explain().contains("in software"), "{}", c.explain());
        let rolling = rig.replace(
            "shutter = \"global\"",
            "shutter = \"rolling\"\nreadout_us = 9000.0",
        );
        let input = Config::parse(&rolling, &base())
            .expect("rolling")
            .camera
            .trigger_input();
        assert_eq!(
            input.map(|i| (i.1.global_shutter, i.1.readout_us)),
            Some((false, 9000.0))
        );
        let sim = sim_toml().replace(
            "backend = \"sim\"",
            "backend = \"sim\"\ntrigger_line = \"Line0\"",
        );
        let cases = [
            (
                rig.replace("\"Line0\"", "\"Line 0\""),
                "camera.trigger_line",
            ),
            (rig.replace("\"Line0\"", "\"\""), "camera.trigger_line"),
            (
                rig.replace("shutter = \"global\"", "shutter = \"rolling\""),
                "camera.readout_us",
            ),
            (
                rig.replace(
                    "trigger_line = \"Line0\"",
                    "trigger_line = \"Line0\"\nreadout_us = -3.0",
                ),
                "camera.readout_us",
            ),
            (
                rig.replace("shutter = \"global\"", "shutter = \"sideways\""),
                "camera.shutter",
            ),
            (
                rig.replace("backend = \"aravis\"", "backend = \"v4l2\""),
                "camera.trigger_line",
            ),
            (sim, "camera.trigger_line"),
        ];
        for (text, key) in cases {
            let e = err(&text);
            assert!(format!("{e:?}").contains(key), "{key}: {e:?}");
        }
    }

    #[test]
    fn the_cinegon_profile_loads_from_its_data_sheet() {
        let l = load_lens_profile(&base().join("lenses/cinegon-1.4-8.2.json")).unwrap();
        assert!((l.pupil_magnification - 4.83).abs() < 0.01);
    }

    fn err(text: &str) -> InvalidInput {
        Config::parse(text, &base()).unwrap_err()
    }

    #[test]
    fn errors_name_the_key() {
        let good = sim_toml();
        assert!(Config::parse(&good, &base()).is_ok());
        let hidden = format!(
            "{good}\n[sim.truth]\naxis_zero = {{ sensor_distance_mm = 0.4 }}\nsensor_roll_error_deg = 0.3\n"
        );
        let truth = Config::parse(&hidden, &base())
            .expect("a truth parses")
            .sim_truth;
        assert_eq!(truth.axis_zero.sensor_distance_mm, 0.4);
        assert_eq!(truth.sensor_roll_error_deg, 0.3);
        // The trigger cable: wired unless the config says not.
        assert!(Config::parse(&good, &base()).unwrap().sim_trigger_wired);
        let unwired = format!("{good}\n[sim]\ntrigger_wired = false\n");
        assert!(!Config::parse(&unwired, &base()).unwrap().sim_trigger_wired);
        let bad = format!("{good}\n[sim]\ntrigger_wired = \"yes\"\n");
        let e = Config::parse(&bad, &base()).unwrap_err();
        assert!(format!("{e:?}").contains("trigger_wired"), "{e:?}");
        let cases = [
            (
                good.replace("soft_max = 15.0", "soft_max = \"x\""),
                "axes[0].soft_max",
            ),
            (
                good.replace("soft_max = 195.0", "soft_max = 100.0"),
                "axes[4].soft_min",
            ),
            (
                good.replace("firmware_axis = 1", "firmware_axis = 0"),
                "axes[1].firmware_axis",
            ),
            (
                good.replace("pixel_pitch_um = 3.45", "pixel_pitch_um = -1.0"),
                "sensor.pixel_pitch_um",
            ),
            (
                good.replace("bind = \"127.0.0.1:8080\"", "bind = \"0.0.0.0:8080\""),
                "http.token",
            ),
            (
                good.replace("bind = \"127.0.0.1:8080\"", "bind = \"localhost\""),
                "http.bind",
            ),
            (
                good.replace("[storage]", "[storage]\nextra = 1"),
                "storage.extra",
            ),
            (good.replace("port = \"sim\"", "port = \"\""), "stage.port"),
            (
                good.replace("[http]", "[http]\ntoken = \"                    \""),
                "http.token",
            ),
            (
                good.replace("[http]", "[http]\ntoken = \"aaaaaaaaaaaaaaaaaaaa\""),
                "http.token",
            ),
            (
                good.replace("[http]", "[http]\nallowed_hosts = [\"rig.lab\", \"a b\"]"),
                "http.allowed_hosts[1]",
            ),
            (
                format!("{good}\n[sim.truth]\naxis_zero = {{ sensor_distance_mm = 99.0 }}\n"),
                "sim.truth.axis_zero.sensor_distance_mm",
            ),
            (
                format!("{good}\n[sim.truth]\nentrance_pupil_motion = {{ eps1_mm = 1e9, eps2_mm = 0.0 }}\n"),
                "sim.truth.entrance_pupil_motion.eps1_mm",
            ),
            (
                format!("{good}\n[sim.truth]\nentrance_pupil_motion = {{ eps1_mm = 1.0 }}\n"),
                "sim.truth.entrance_pupil_motion",
            ),
            (
                good.replace("shutter = \"global\"", "shutter = \"global\"\ndiffraction_nm = 5.0"),
                "sim.camera.diffraction_nm",
            ),
            (
                format!("{good}\n[sim.truth]\nradial_distortion = {{ k1 = nan, k2 = 0.0 }}\n"),
                "sim.truth.radial_distortion.k1",
            ),
            (
                format!("{good}\n[sim.truth]\nentrance_pupil_mm = 2e4\n"),
                "sim.truth.entrance_pupil_mm",
            ),
            (
                format!("{good}\n[sim.truth]\nsensor_roll = 1.0\n"),
                "sim.truth.sensor_roll",
            ),
            (
                good.replace("[http]", "[http]\nmax_connections = 0"),
                "http.max_connections",
            ),
        ];
        for (text, key) in cases {
            let e = err(&text);
            assert_eq!(e.field, key, "{e}");
        }
    }
}
