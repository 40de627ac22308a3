#!/usr/bin/env python3
"""GET /v1/status under wrk load at 1, 4 and 32 connections, next to a sweep's wall time with
and without that load, on the built-in rig. Prints one JSON document.

    cargo build --release && python3 tools/wrk_status.py    # needs wrk (Debian: apt install wrk)

Each load level runs wrk for exactly as long as one sweep (a 21-frame focal scan) takes, started
with the sweep; the sweep's wall time is its manifest's created -> finished span. The ratio is
the loaded sweep's time over the unloaded one, measured in the same run (after an untimed
first sweep; an unloaded one at the end shows the drift).
"""
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "scheimd")
ADDR = "127.0.0.1:18089"
SWEEP = {"scan": {"axis": "sensor_distance", "start": 158, "stop": 162, "step": 0.2}}


def call(method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request("http://%s%s" % (ADDR, path), data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req, timeout=60) as r:
        return json.loads(r.read() or b"null")


def wait_idle():
    for _ in range(600):
        st = call("GET", "/v1/status")
        if st["stage"]["link_up"] and st["operations_running"] == 0 and not st["sweeps_running"]:
            return
        time.sleep(0.1)
    sys.exit("the rig never came to rest")


def sweep_seconds(wrk_connections=None):
    """Runs one sweep, with wrk on /v1/status alongside when asked; returns (s, wrk figures)."""
    wrk = None
    if wrk_connections:
        # wrk runs until killed: started with the sweep, stopped when it ends.
        wrk = subprocess.Popen(
            ["wrk", "-t1", "-c%d" % wrk_connections, "-d600s", "--latency",
             "http://%s/v1/status" % ADDR],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(0.3)
    start = time.monotonic()
    created = call("POST", "/v1/sweeps", SWEEP)
    url = created["url"]
    while True:
        m = call("GET", url)
        if m["state"] != "running":
            break
        time.sleep(0.05)
    wall = time.monotonic() - start
    figures = None
    if wrk:
        wrk.send_signal(2)
        out = wrk.communicate(timeout=30)[0]
        rps = re.search(r"Requests/sec:\s+([\d.]+)", out)
        p50 = re.search(r"50%\s+([\d.]+)(us|ms|s)", out)
        p99 = re.search(r"99%\s+([\d.]+)(us|ms|s)", out)
        errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
        scale = {"us": 1e-3, "ms": 1.0, "s": 1e3}
        figures = {
            "connections": wrk_connections,
            "requests_per_s": float(rps.group(1)) if rps else None,
            "latency_p50_ms": float(p50.group(1)) * scale[p50.group(2)] if p50 else None,
            "latency_p99_ms": float(p99.group(1)) * scale[p99.group(2)] if p99 else None,
            "non_2xx": int(errors.group(1)) if errors else 0,
        }
    assert m["state"] == "completed", m["state"]
    frames = len(m["frames"])
    span = (m["finished_ms"] - m["created_ms"]) / 1e3 if m.get("finished_ms") and m.get("created_ms") else wall
    return span, frames, figures


def main():
    if not os.path.exists(BIN):
        sys.exit("build first: cargo build --release")
    storage = tempfile.mkdtemp(prefix="scheimd-wrk-")
    env = dict(os.environ, RUST_LOG="warn")
    daemon = subprocess.Popen([BIN, "serve", "--bind", ADDR, "--storage", storage], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(100):
            try:
                call("GET", "/v1/status")
                break
            except OSError:
                time.sleep(0.1)
        wait_idle()
        call("POST", "/v1/stage/home")
        wait_idle()
        # A first sweep, not timed: it starts from the home position, the others from the
        # last frame of the one before (a longer first move).
        sweep_seconds()
        wait_idle()
        base, frames, _ = sweep_seconds()
        wait_idle()
        rows = []
        for c in (1, 4, 32):
            loaded, _, figures = sweep_seconds(c)
            wait_idle()
            figures["sweep_s"] = loaded
            figures["sweep_ratio"] = loaded / base
            rows.append(figures)
        after, _, _ = sweep_seconds()
        print(json.dumps({"sweep": SWEEP, "frames": frames, "sweep_s_unloaded": base,
                          "sweep_s_unloaded_after": after, "under_load": rows}, indent=2))
    finally:
        daemon.terminate()
        daemon.wait(timeout=20)


if __name__ == "__main__":
    main()
