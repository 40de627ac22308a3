"""Acquisition software's flow through a client generated from scheimd's OpenAPI document
(openapi-python-client), against a running daemon on the built-in simulated rig: status, home,
a move, a sweep to completion, a frame downloaded as a typed file (a TIFF that carries its
record), the manifest, the sweep list, a cancelled sweep. Every answer is parsed into the
generated models; any step the document does not describe fails the run.

Usage: python3 flow.py http://127.0.0.1:PORT (the generated package `scheimd_client` importable)
"""

import json
import sys
import time

from scheimd_client import AuthenticatedClient
from scheimd_client.api.default import (
    cancel_sweep,
    get_operation,
    get_status,
    get_sweep,
    get_sweep_frame,
    home_axes,
    list_sweeps,
    move_axes,
    start_sweep,
)
from scheimd_client.models import (
    Accepted,
    AxisTargets,
    Manifest,
    Problem,
    StatusResponse,
    SweepAccepted,
    SweepSummary,
)
from scheimd_client.types import File


def check(value, kind, what):
    """The answer parsed as the model the document names, or the run fails saying why."""
    if isinstance(value, Problem):
        sys.exit(f"{what}: problem {value.to_dict()}")
    if not isinstance(value, kind):
        sys.exit(f"{what}: expected {kind.__name__}, got {type(value).__name__}: {value!r}")
    return value


def wait_operation(client, accepted, what):
    check(accepted, Accepted, what)
    op_id = int(accepted.url.rsplit("/", 1)[1])
    for _ in range(600):
        op = get_operation.sync(id=op_id, client=client)
        state = op.state.value if hasattr(op.state, "value") else op.state
        if state != "running":
            if state != "succeeded":
                sys.exit(f"{what}: operation {op_id} {state}: {op.to_dict()}")
            return op
        time.sleep(0.05)
    sys.exit(f"{what}: operation {op_id} never ended")


def wait_sweep(client, sweep_id, until):
    for _ in range(1200):
        m = check(get_sweep.sync(id=sweep_id, client=client), Manifest, "manifest")
        state = m.state.value
        if state in until:
            return m
        if state != "running":
            sys.exit(f"sweep {sweep_id} ended {state}: {m.error}")
        time.sleep(0.05)
    sys.exit(f"sweep {sweep_id} never ended")


def main(base):
    # No token is configured on loopback; the generated client always sends one, and a daemon
    # without a token ignores it.
    client = AuthenticatedClient(base_url=base, token="unused", raise_on_unexpected_status=True, timeout=30)
    status = check(get_status.sync(client=client), StatusResponse, "status")
    if not status.stage.link_up:
        sys.exit(f"status: the link is down: {status.to_dict()}")
    steps = ["status"]

    accepted = home_axes.sync(client=client)
    wait_operation(client, accepted, "home")
    steps.append("home")

    accepted = move_axes.sync(client=client, body=AxisTargets(sensor_distance_mm=158.0))
    wait_operation(client, accepted, "move")
    status = get_status.sync(client=client)
    distance = [a for a in status.stage.axes if a.axis.value == "sensor_distance"][0]
    if abs(distance.measured - 158.0) > 0.01:
        sys.exit(f"move: the sensor stands at {distance.measured}")
    steps.append("move")

    body = {"scan": {"axis": "sensor_distance", "start": 158.0, "stop": 160.0, "step": 0.5}, "format": "tiff"}
    sweep = check(start_sweep.sync(client=client, body=body), SweepAccepted, "sweep")
    manifest = wait_sweep(client, sweep.id, {"completed"})
    if len(manifest.frames) != 5:
        sys.exit(f"sweep: {len(manifest.frames)} frames")
    steps.append("sweep")

    frame = check(get_sweep_frame.sync(id=sweep.id, index=0, client=client), File, "frame")
    data = frame.payload.read()
    if data[:4] != b"II*\x00":
        sys.exit(f"frame: not a little-endian TIFF: {data[:8]!r}")
    # The file carries its manifest record (ImageDescription).
    if f'"file":"{manifest.frames[0].file}"'.encode() not in data:
        sys.exit("frame: the TIFF does not carry its record")
    steps.append("frame")

    listed = list_sweeps.sync(client=client)
    ids = [check(s, SweepSummary, "list").id for s in listed]
    if sweep.id not in ids:
        sys.exit(f"list: {sweep.id} not in {ids}")
    steps.append("list")

    body = {"scan": {"axis": "sensor_distance", "start": 150.0, "stop": 190.0, "step": 0.25}, "format": "png"}
    long = check(start_sweep.sync(client=client, body=body), SweepAccepted, "sweep")
    time.sleep(0.5)
    check(cancel_sweep.sync(id=long.id, client=client), SweepSummary, "cancel")
    manifest = wait_sweep(client, long.id, {"cancelled"})
    steps.append("cancel")
    print(json.dumps({"generated_client": "openapi-python-client", "steps": steps, "cancelled_after_frames": len(manifest.frames)}))


if __name__ == "__main__":
    main(sys.argv[1])
