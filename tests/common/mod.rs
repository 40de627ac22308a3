//! HTTP/1.1 over a real loopback socket, and the built-in rig served on an ephemeral port.
#![allow(dead_code)]

#[cfg(feature = "aravis")]
pub mod fake_gv;
pub mod images;

use scheimd::rig::{SimRig, SimRigOptions};
use scheimd::serve::{serve_on_loopback, ServeLimits};
use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

pub struct Reply {
    pub status: u16,
    pub content_type: String,
    pub body: Vec<u8>,
    /// Every header, names as sent.
    pub headers: Vec<(String, String)>,
}

impl Reply {
    /// The first header named `name` (any case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }

    /// The body as text, for an assertion's message.
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// One request with `Connection: close` and extra headers.
pub fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> Reply {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(60)))
        .expect("timeout");
    // The defaults, unless the caller gives its own (a test of a wrong Host or Content-Type).
    let given = |name: &str| headers.iter().any(|(k, _)| k.eq_ignore_ascii_case(name));
    let mut head = format!("{method} {path} HTTP/1.1\r\nConnection: close\r\n");
    if !given("Host") {
        head.push_str(&format!("Host: {addr}\r\n"));
    }
    if !given("Content-Type") {
        head.push_str("Content-Type: application/json\r\n");
    }
    head.push_str(&format!("Content-Length: {}\r\n", body.len()));
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).expect("write");
    s.write_all(body.as_bytes()).expect("write");
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).expect("read");
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("header end");
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("status");
    let content_type = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type:")
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_default();
    let chunked = head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked");
    let mut body = raw[split + 4..].to_vec();
    if chunked {
        body = dechunk(&body);
    }
    let headers = head
        .lines()
        .skip(1)
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    Reply {
        status,
        content_type,
        body,
        headers,
    }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap_or(0);
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 2 + n + 2..];
    }
}

pub fn http(addr: SocketAddr, method: &str, path: &str, body: &str) -> Reply {
    request(addr, method, path, &[], body)
}

/// Polls an operation until it is no longer running.
pub fn wait_op(addr: SocketAddr, url: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let v = http(addr, "GET", url, "").json();
        if v["state"] != "running" {
            return v;
        }
        assert!(Instant::now() < deadline, "operation {url} never finished");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Moves the stage to `targets` (`{"sensor_distance_mm": ...}`, ...) and waits for the move
/// to succeed.
pub fn move_stage(addr: SocketAddr, targets: Value) {
    let r = http(addr, "POST", "/v1/stage/move", &targets.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().expect("url"))["state"],
        "succeeded"
    );
}

/// Polls a sweep until it has ended; returns its manifest.
pub fn wait_sweep(addr: SocketAddr, id: &str, timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let v = http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json();
        if v["state"] != "running" {
            return v;
        }
        assert!(Instant::now() < deadline, "sweep {id} never finished: {v}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

pub struct Served {
    pub rt: tokio::runtime::Runtime,
    pub rig: SimRig,
    pub addr: SocketAddr,
}

/// The built-in rig on 127.0.0.1:0, link up, every axis homed.
pub fn serve_rig(options: SimRigOptions) -> Served {
    serve_rig_with(options, ServeLimits::default())
}

/// As [`serve_rig`], with other connection limits.
pub fn serve_rig_with(options: SimRigOptions, limits: ServeLimits) -> Served {
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let rig = rt.block_on(async { SimRig::start(options) }).expect("rig");
    let addr = serve_on_loopback(&rt, rig.state.clone(), limits).expect("bound");
    let deadline = Instant::now() + Duration::from_secs(10);
    while http(addr, "GET", "/v1/status", "").json()["stage"]["link_up"] != true {
        assert!(Instant::now() < deadline, "link never came up");
        std::thread::sleep(Duration::from_millis(50));
    }
    let r = http(addr, "POST", "/v1/stage/home", "");
    assert_eq!(r.status, 202);
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().expect("url"))["state"],
        "succeeded"
    );
    Served { rt, rig, addr }
}

pub fn temp_storage(name: &str) -> std::path::PathBuf {
    let p = std::env::temp_dir().join(format!("scheimd-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    p
}

/// Variance of the 4-neighbour Laplacian over a window (a standard focus measure).
/// The variance of 3 x 3 means over a window: the texture's contrast at scales a defocus blur of
/// several pixels removes, with the sensor's pixel noise averaged down ninefold (the Laplacian,
/// which answers mostly to single-pixel detail, is dominated by that noise once the blur spans a
/// few pixels).
pub fn local_contrast(
    img: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>,
    cx: f64,
    cy: f64,
    half: i64,
) -> f64 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (cx, cy) = (cx.round() as i64, cy.round() as i64);
    let p = |x: i64, y: i64| img.get_pixel(x as u32, y as u32).0[0] as f64;
    let mut vals = Vec::new();
    for y in (cy - half).max(1)..(cy + half).min(h - 1) {
        for x in (cx - half).max(1)..(cx + half).min(w - 1) {
            let m: f64 = (-1..=1)
                .flat_map(|dy| (-1..=1).map(move |dx| (dx, dy)))
                .map(|(dx, dy)| p(x + dx, y + dy))
                .sum::<f64>()
                / 9.0;
            vals.push(m);
        }
    }
    let n = vals.len().max(1) as f64;
    let mean = vals.iter().sum::<f64>() / n;
    vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n
}

pub fn laplacian_variance(
    img: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>,
    cx: f64,
    cy: f64,
    half: i64,
) -> f64 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (cx, cy) = (cx.round() as i64, cy.round() as i64);
    let mut vals = Vec::new();
    for y in (cy - half).max(1)..(cy + half).min(h - 1) {
        for x in (cx - half).max(1)..(cx + half).min(w - 1) {
            let p = |x: i64, y: i64| img.get_pixel(x as u32, y as u32).0[0] as f64;
            vals.push(4.0 * p(x, y) - p(x - 1, y) - p(x + 1, y) - p(x, y - 1) - p(x, y + 1));
        }
    }
    let n = vals.len().max(1) as f64;
    let mean = vals.iter().sum::<f64>() / n;
    vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n
}

/// Starts `scheimd` with `args`; returns the child and the address it printed.
pub fn spawn_scheimd(
    args: &[&std::ffi::OsStr],
    envs: &[(&str, &std::ffi::OsStr)],
) -> (std::process::Child, SocketAddr) {
    spawn_scheimd_under(&[], args, envs)
}

/// As [`spawn_scheimd`], the daemon run by `wrapper` (`["prlimit", "--nofile=64"]`, say).
pub fn spawn_scheimd_under(
    wrapper: &[&str],
    args: &[&std::ffi::OsStr],
    envs: &[(&str, &std::ffi::OsStr)],
) -> (std::process::Child, SocketAddr) {
    use std::io::BufRead;
    let bin = env!("CARGO_BIN_EXE_scheimd");
    let mut cmd = match wrapper.split_first() {
        Some((first, rest)) => {
            let mut c = std::process::Command::new(first);
            c.args(rest).arg(bin);
            c
        }
        None => std::process::Command::new(bin),
    };
    cmd.args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .env_remove("NOTIFY_SOCKET");
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("spawn scheimd");
    let mut reader = std::io::BufReader::new(child.stdout.take().expect("stdout"));
    let mut line = String::new();
    reader.read_line(&mut line).expect("first line");
    // Keep reading, as a terminal or journald would.
    std::thread::spawn(move || std::io::copy(&mut reader, &mut std::io::sink()));
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split("/v1/status").next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    (child, addr)
}

/// Waits for the link, then homes every axis.
pub fn home(addr: SocketAddr) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while http(addr, "GET", "/v1/status", "").json()["stage"]["link_up"] != true {
        assert!(Instant::now() < deadline, "link never came up");
        std::thread::sleep(Duration::from_millis(50));
    }
    let r = http(addr, "POST", "/v1/stage/home", "");
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().expect("url"))["state"],
        "succeeded"
    );
}

/// scheim-sim's stage firmware in its own process, at the link path `dir/ttySCHEIM`.
pub fn spawn_sim_stage(
    dir: &std::path::Path,
    extra: &[&str],
) -> (std::process::Child, std::path::PathBuf) {
    let link = dir.join("ttySCHEIM");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_scheim-sim"))
        .arg("stage")
        .args(extra)
        .arg("--link")
        .arg(&link)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn scheim-sim");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !link.exists() {
        assert!(Instant::now() < deadline, "no pty link");
        std::thread::sleep(Duration::from_millis(20));
    }
    (child, link)
}

/// config/sim-ideal.toml (the built-in rig with the model = the truth) with the stage on
/// `port`, sweeps under `storage`, and `camera` (a TOML
/// `[camera]` table) when given; written to `dir/rig.toml`.
pub fn rig_config(
    dir: &std::path::Path,
    port: &std::path::Path,
    storage: &std::path::Path,
    camera: Option<&str>,
) -> std::path::PathBuf {
    let sim_toml = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/sim-ideal.toml"
    ))
    .expect("sim-ideal.toml");
    let lens = concat!(env!("CARGO_MANIFEST_DIR"), "/config/lenses/iris-150mm.json");
    let mut config = sim_toml
        .replace(
            "lens = { profile = \"lenses/iris-150mm.json\" }",
            &format!("lens = {{ profile = \"{lens}\" }}"),
        )
        .replace("port = \"sim\"", &format!("port = \"{}\"", port.display()))
        .replace(
            "dir = \"/tmp/scheimd-sim/sweeps\"",
            &format!("dir = \"{}\"", storage.display()),
        );
    assert!(
        config.contains(&port.display().to_string()),
        "the config template changed"
    );
    if let Some(camera) = camera {
        config = config.replace(
            "[camera]\nbackend = \"sim\"\nexposure_us = 10000.0\n",
            camera,
        );
        assert!(config.contains(camera), "the config template changed");
    }
    let path = dir.join("rig.toml");
    std::fs::write(&path, config).expect("write config");
    path
}

/// Waits until sweep `id` has stored `n` frames.
pub fn wait_frames(addr: SocketAddr, id: &str, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json()["frames"]
        .as_array()
        .map_or(0, |f| f.len())
        < n
    {
        assert!(
            Instant::now() < deadline,
            "sweep {id} never reached {n} frames"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Downloads every frame the manifest `m` lists: each is served with its stored type and
/// decodes to an image of the recorded width. Returns the camera sequence numbers.
pub fn frames_are_whole(addr: SocketAddr, id: &str, m: &Value) -> Vec<u64> {
    let mut seqs = Vec::new();
    for f in m["frames"].as_array().expect("frames") {
        let r = http(
            addr,
            "GET",
            &format!("/v1/sweeps/{id}/frames/{}", f["index"]),
            "",
        );
        assert_eq!(r.status, 200);
        let file = f["file"].as_str().expect("file");
        let mime = if file.ends_with(".png") {
            "image/png"
        } else {
            "image/tiff"
        };
        assert_eq!(r.content_type, mime);
        let img = image::load_from_memory(&r.body).expect("a whole frame");
        assert_eq!(img.width() as u64, f["width_px"].as_u64().expect("width"));
        seqs.push(f["camera_sequence"].as_u64().expect("sequence"));
    }
    seqs
}

/// The events `/v1/events` sends within 700 ms of connecting (resuming after `last` when
/// given): (id, SSE event name, the data as JSON) each.
#[allow(dead_code)]
pub fn read_events(addr: SocketAddr, last: Option<u64>) -> Vec<(u64, String, Value)> {
    let text = read_event_text(addr, last);
    let mut out = Vec::new();
    let (mut cur_id, mut kind) = (None, String::new());
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("id: ") {
            cur_id = v.trim().parse().ok();
        } else if let Some(v) = line.strip_prefix("event: ") {
            kind = v.trim().to_string();
        } else if let Some(v) = line.strip_prefix("data: ") {
            if let Some(i) = cur_id.take() {
                out.push((
                    i,
                    kind.clone(),
                    serde_json::from_str(v).unwrap_or(Value::Null),
                ));
            }
        }
    }
    out
}

/// The event stream's raw text for a moment (markers such as `gap` and `reset` included),
/// resumed after `last` when given.
pub fn read_event_text(addr: SocketAddr, last: Option<u64>) -> String {
    use std::io::{Read, Write};
    let mut sock = std::net::TcpStream::connect(addr).expect("connect");
    sock.set_read_timeout(Some(Duration::from_millis(700)))
        .expect("timeout");
    let extra = last
        .map(|l| format!("Last-Event-ID: {l}\r\n"))
        .unwrap_or_default();
    write!(
        sock,
        "GET /v1/events HTTP/1.1\r\nHost: {addr}\r\n{extra}\r\n"
    )
    .expect("write");
    let mut raw = Vec::new();
    let mut buf = [0u8; 65536];
    while let Ok(n) = sock.read(&mut buf) {
        if n == 0 {
            break;
        }
        raw.extend_from_slice(&buf[..n]);
    }
    String::from_utf8_lossy(&raw).to_string()
}

/// Checks `v` against a JSON Schema of the OpenAPI document `doc`, for the keywords the
/// daemon's schemas use (`$ref` into the components, `oneOf`, `anyOf`, `allOf`, `const`,
/// `enum`, `type`, `properties`, `required`, `items`, `minimum`); `Err` names where and why.
#[allow(dead_code)]
pub fn conforms(doc: &Value, schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    if let Some(r) = schema["$ref"].as_str() {
        let name = r.trim_start_matches("#/components/schemas/");
        let target = &doc["components"]["schemas"][name];
        if target.is_null() {
            return Err(format!("{at}: no schema {r}"));
        }
        return conforms(doc, target, v, at);
    }
    if let Some(c) = schema.get("const") {
        if c != v {
            return Err(format!("{at}: {v} is not {c}"));
        }
    }
    if let Some(e) = schema["enum"].as_array() {
        if !e.contains(v) {
            return Err(format!("{at}: {v} is not one of {e:?}"));
        }
    }
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(|x| x.as_str()).collect(),
            _ => vec![],
        };
        let is = |t: &str| match t {
            "null" => v.is_null(),
            "boolean" => v.is_boolean(),
            "integer" => v.is_i64() || v.is_u64(),
            "number" => v.is_number(),
            "string" => v.is_string(),
            "array" => v.is_array(),
            "object" => v.is_object(),
            _ => false,
        };
        if !types.iter().any(|t| is(t)) {
            return Err(format!("{at}: {v} is not of type {t}"));
        }
    }
    if let (Some(min), Some(x)) = (schema["minimum"].as_f64(), v.as_f64()) {
        if x < min {
            return Err(format!("{at}: {x} < {min}"));
        }
    }
    if let Some(obj) = v.as_object() {
        for r in schema["required"].as_array().into_iter().flatten() {
            let key = r.as_str().unwrap_or_default();
            if !obj.contains_key(key) {
                return Err(format!("{at}: {key} is missing"));
            }
        }
        if let Some(props) = schema["properties"].as_object() {
            for (k, s) in props {
                if let Some(x) = obj.get(k) {
                    conforms(doc, s, x, &format!("{at}.{k}"))?;
                }
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), v.as_array()) {
        for (i, x) in arr.iter().enumerate() {
            conforms(doc, items, x, &format!("{at}[{i}]"))?;
        }
    }
    for s in schema["allOf"].as_array().into_iter().flatten() {
        conforms(doc, s, v, at)?;
    }
    if let Some(any) = schema["anyOf"].as_array() {
        let errors: Vec<String> = any
            .iter()
            .filter_map(|s| conforms(doc, s, v, at).err())
            .collect();
        if errors.len() == any.len() {
            return Err(format!("{at}: matches none of anyOf: {errors:?}"));
        }
    }
    if let Some(one) = schema["oneOf"].as_array() {
        let matched = one
            .iter()
            .filter(|s| conforms(doc, s, v, at).is_ok())
            .count();
        if matched != 1 {
            return Err(format!("{at}: {v} matches {matched} of oneOf, not one"));
        }
    }
    Ok(())
}
