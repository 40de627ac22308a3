#!/usr/bin/env python3
"""CPU used by an idle daemon: `scheimd serve` on the built-in simulated rig, no client at all.

Usage: tools/idle_cpu.py BINARY [BINARY ...] [--seconds N]

For each binary (say, the one before a change and the one after, in the same run), starts
`BINARY serve` on a free loopback port with a fresh storage directory, waits for the stage link,
lets it settle for two seconds, then reads /proc for N seconds (default 10) and prints one JSON
object per binary: the percent of one core used by the stage driver's thread ("scheimd-stage",
the serial link and the motion core) and by the whole process (which also runs the simulated
firmware and camera in process, so it is an upper bound for a daemon on a real rig).
"""

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

TICK = os.sysconf("SC_CLK_TCK")


def cpu_ticks(stat_path):
    with open(stat_path) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    # utime and stime: fields 14 and 15 of stat(5), 12 and 13 after the name.
    return int(fields[11]) + int(fields[12])


def stage_thread(pid):
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/comm") as f:
            if f.read().strip() == "scheimd-stage":
                return f"/proc/{pid}/task/{tid}/stat"
    return None


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(binary, seconds):
    port = free_port()
    storage = tempfile.mkdtemp(prefix="scheimd-idle-")
    proc = subprocess.Popen(
        [binary, "serve", "--bind", f"127.0.0.1:{port}", "--storage", storage],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/status") as r:
                    if json.load(r)["stage"]["link_up"]:
                        break
            except OSError:
                pass
            if time.time() > deadline:
                raise SystemExit(f"{binary}: no stage link within 30 s")
            time.sleep(0.2)
        time.sleep(2)
        thread = stage_thread(proc.pid)
        if thread is None:
            raise SystemExit(f"{binary}: no thread named scheimd-stage")
        t0, s0, p0 = time.monotonic(), cpu_ticks(thread), cpu_ticks(f"/proc/{proc.pid}/stat")
        time.sleep(seconds)
        t1, s1, p1 = time.monotonic(), cpu_ticks(thread), cpu_ticks(f"/proc/{proc.pid}/stat")
        wall = t1 - t0
        return {
            "binary": binary,
            "seconds": round(wall, 2),
            "stage_thread_percent_of_core": round(100 * (s1 - s0) / TICK / wall, 3),
            "process_percent_of_core": round(100 * (p1 - p0) / TICK / wall, 3),
            "resolution_percent": round(100 / TICK / wall, 3),
        }
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def main():
    args = sys.argv[1:]
    seconds = 10.0
    if "--seconds" in args:
        i = args.index("--seconds")
        seconds = float(args[i + 1])
        del args[i : i + 2]
    if not args:
        raise SystemExit(__doc__)
    for binary in args:
        print(json.dumps(measure(binary, seconds)))


if __name__ == "__main__":
    main()
