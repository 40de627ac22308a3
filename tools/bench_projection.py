#!/usr/bin/env python3
"""Projection speed of scheimd against OpenCV's cv2.projectPoints, in the same run.

OpenCV is given its tilted-sensor model (14 distortion coefficients, tauX and tauY set), the
closest thing it has to a Scheimpflug camera, on the same number of points; both run on one
thread. Needs `pip install numpy opencv-python-headless`.

    cargo build --release
    python3 tools/bench_projection.py [--points 100000] [--seconds 1]
"""
import argparse
import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np


def opencv_points_per_second(n, seconds):
    cv2.setNumThreads(1)
    rng = np.random.default_rng(1)
    pts = np.column_stack(
        [rng.uniform(-200, 200, n), rng.uniform(-150, 150, n), rng.uniform(1700, 2300, n)]
    ).astype(np.float64)
    # f = 150 mm at 3.45 um pixels, a sensor tilted by 3 deg and swung by 1.5 deg.
    fx = 150.0 / 0.00345
    camera = np.array([[fx, 0, 1024.0], [0, fx, 768.0], [0, 0, 1]], dtype=np.float64)
    dist = np.zeros(14)
    dist[12] = np.radians(3.0)  # tauX
    dist[13] = np.radians(1.5)  # tauY
    rvec = np.array([0.07, -0.035, 0.0])
    tvec = np.zeros(3)
    cv2.projectPoints(pts, rvec, tvec, camera, dist)
    best = float("inf")
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        t0 = time.perf_counter()
        cv2.projectPoints(pts, rvec, tvec, camera, dist)
        best = min(best, time.perf_counter() - t0)
    return n / best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--scheimd", default=os.path.join("target", "release", "scheimd"))
    args = ap.parse_args()
    ours = json.loads(
        subprocess.check_output(
            [args.scheimd, "optics", "bench", "--points", str(args.points), "--seconds", str(args.seconds)]
        )
    )
    cv = opencv_points_per_second(args.points, args.seconds)
    report = {
        "points": args.points,
        "opencv_version": cv2.__version__,
        "opencv_points_per_second": cv,
        "scheimd_points_per_second": ours["projection_points_per_second"],
        "scheimd_naive_points_per_second": ours["naive_points_per_second"],
        "scheimd_over_opencv": ours["projection_points_per_second"] / cv,
        "naive_over_opencv": ours["naive_points_per_second"] / cv,
        "scheimd": ours,
    }
    json.dump(report, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
