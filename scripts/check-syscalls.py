#!/usr/bin/env python3
"""Runs scheimd on the built-in rig under strace through a scenario that touches every
subsystem (homing, a move, a sweep, frames, events, camera settings, an emergency stop and its
clear, SIGTERM), then checks what it did against config/scheimd.service: every system call
inside the unit's SystemCallFilter (the allowed groups, minus the denied ones, nested groups
expanded by systemd-analyze), every socket family inside RestrictAddressFamilies, and a clean
exit. Usage: scripts/check-syscalls.py path/to/scheimd"""
import json, os, re, signal, subprocess, sys, tempfile, time, urllib.request

UNIT = os.path.join(os.path.dirname(__file__), "..", "config", "scheimd.service")


def unit_values(key):
    vals = []
    for line in open(UNIT):
        line = line.strip()
        if line.startswith(key + "="):
            vals.append(line.split("=", 1)[1])
    return vals


def expand(name, seen=None):
    seen = seen if seen is not None else set()
    if not name.startswith("@"):
        return {name}
    if name in seen:
        return set()
    seen.add(name)
    out = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True, text=True, check=True).stdout
    calls = set()
    for line in out.splitlines()[1:]:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        calls |= expand(line, seen)
    return calls


def call(port, method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def main():
    binary = sys.argv[1]
    allowed, denied = set(), set()
    for f in unit_values("SystemCallFilter"):
        deny = f.startswith("~")
        for g in f.lstrip("~").split():
            (denied if deny else allowed).update(expand(g))
    allowed -= denied
    families = set(" ".join(unit_values("RestrictAddressFamilies")).split())
    tmp = tempfile.mkdtemp(prefix="scheimd-syscalls-")
    trace = os.path.join(tmp, "trace")
    port = 18000 + os.getpid() % 1000
    p = subprocess.Popen(["strace", "-f", "-qq", "-o", trace, binary, "serve", "--bind", f"127.0.0.1:{port}",
                          "--storage", os.path.join(tmp, "sweeps")], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    line = p.stdout.readline().decode()
    assert "http://" in line, f"scheimd did not start: {line!r}"
    deadline = time.time() + 30
    while json.loads(call(port, "GET", "/v1/status")[1])["stage"]["link_up"] is not True:
        assert time.time() < deadline, "the link never came up"
        time.sleep(0.1)

    def op(status_body):
        status, body = status_body
        assert status == 202, (status, body)
        url = json.loads(body)["url"]
        while json.loads(call(port, "GET", url)[1])["state"] == "running":
            time.sleep(0.05)

    op(call(port, "POST", "/v1/stage/home"))
    op(call(port, "POST", "/v1/stage/move", {"sensor_distance_mm": 160}))
    status, body = call(port, "POST", "/v1/sweeps", {"scan": {"axis": "sensor_distance", "start": 158, "stop": 160, "step": 1}})
    assert status == 202, body
    sid = json.loads(body)["id"]
    while json.loads(call(port, "GET", f"/v1/sweeps/{sid}")[1])["state"] == "running":
        time.sleep(0.1)
    assert call(port, "GET", f"/v1/sweeps/{sid}/frames/0")[0] == 200
    assert call(port, "GET", "/v1/camera/frame?format=tiff")[0] == 200
    settings = json.loads(call(port, "GET", "/v1/camera/settings")[1])
    assert call(port, "PUT", "/v1/camera/settings", settings)[0] == 200
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/events", timeout=1).read(100)
    except Exception:
        pass
    assert call(port, "POST", "/v1/stage/emergency-stop")[0] == 200
    time.sleep(0.5)
    assert call(port, "POST", "/v1/stage/clear-faults")[0] == 200
    assert call(port, "GET", "/metrics")[0] == 200
    # strace runs scheimd as its child: the signal goes to the daemon, strace reports its exit.
    children = open(f"/proc/{p.pid}/task/{p.pid}/children").read().split()
    assert children, "no daemon under strace"
    os.kill(int(children[0]), signal.SIGTERM)
    code = p.wait(timeout=30)
    assert code == 0, f"scheimd exited {code} on SIGTERM"

    used, sockets = set(), set()
    for l in open(trace):
        m = re.match(r"^\d+\s+([a-z_0-9]+)\(", l)
        if m:
            used.add(m.group(1))
        for fam in re.findall(r"socket\((AF_[A-Z0-9]+)", l):
            sockets.add(fam)
    bad_calls = sorted(used - allowed)
    bad_families = sorted(sockets - families)
    print(f"{len(used)} distinct system calls, socket families {sorted(sockets)}")
    if bad_calls or bad_families:
        print(f"outside the unit's filters: calls {bad_calls}, families {bad_families}", file=sys.stderr)
        sys.exit(1)
    print("config/scheimd.service: the daemon stays inside its system call and socket filters")


if __name__ == "__main__":
    main()
