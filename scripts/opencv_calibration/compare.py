"""Seed 001's moving-pupil fit (scheimd calibrate) against OpenCV's calibrateCamera on the same
corners: views.json (20 views of a rig whose pupil moves, m_p != 1, its sensor 3 deg off square
in tilt and swing, from one stage pose) and truth.json (the simulator's truth for them), both
written by tests/calibration.rs. Prints one JSON document: per model the RMS reprojection error
(px, OpenCV's figure: both coordinates over the number of corners), the sensor tilt recovered
off the lens axis (deg) and the fit time (s, best of several runs).

Usage: compare.py SCHEIMD_BINARY [DIR]
"""

import json
import math
import os
import subprocess
import sys
import time

import cv2
import numpy as np


def board_points(cols, rows, square):
    """The board's inner corners in its frame, row-major, centred (scheimd's numbering)."""
    return np.array(
        [
            [(c - (cols - 1) / 2) * square, (r - (rows - 1) / 2) * square, 0.0]
            for r in range(rows)
            for c in range(cols)
        ],
        dtype=np.float32,
    )


def best_time(f, runs):
    best, out = math.inf, None
    for _ in range(runs):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return best, out


def opencv_fit(objs, imgs, size, guess, flags, runs):
    def run():
        return cv2.calibrateCamera(
            objs,
            imgs,
            size,
            guess.copy(),
            np.zeros(14),
            flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12),
        )

    seconds, (rms, k, dist, _, _) = best_time(run, runs)
    dist = dist.ravel()
    out = {
        "rms_px": rms,
        "time_s": seconds,
        "fx_px": k[0, 0],
        "fy_px": k[1, 1],
        "principal_point_px": [k[0, 2], k[1, 2]],
        "k1": dist[0],
        "k2": dist[1],
        "p1": dist[2],
        "p2": dist[3],
    }
    if flags & cv2.CALIB_TILTED_MODEL:
        tau_x, tau_y = dist[12], dist[13]
        out["tau_deg"] = [math.degrees(tau_x), math.degrees(tau_y)]
        out["sensor_tilt_off_axis_deg"] = math.degrees(
            math.acos(math.cos(tau_x) * math.cos(tau_y))
        )
    return out


def main():
    binary = sys.argv[1]
    here = sys.argv[2] if len(sys.argv) > 2 else os.path.dirname(os.path.abspath(__file__))
    views_path = os.path.join(here, "views.json")
    with open(views_path) as f:
        req = json.load(f)
    with open(os.path.join(here, "truth.json")) as f:
        truth = json.load(f)
    cols, rows = req["target"]["inner_corners"]
    board = board_points(cols, rows, req["target"]["square_mm"])
    objs, imgs = [], []
    for v in req["views"]:
        keep = [i for i, c in enumerate(v["corners_px"]) if c is not None]
        objs.append(board[keep])
        # scheimd's pixel centres are at integer + 0.5, OpenCV's at integers.
        imgs.append(
            np.array([v["corners_px"][i] for i in keep], dtype=np.float32) - 0.5
        )
    sensor = req["sensor"]
    size = (sensor["width_px"], sensor["height_px"])
    pitch_mm = sensor["pixel_pitch_um"] * 1e-3
    f_px = req["views"][0]["pose"]["sensor_distance_mm"] / pitch_mm
    guess = np.array(
        [[f_px, 0, size[0] / 2], [0, f_px, size[1] / 2], [0, 0, 1]], dtype=np.float64
    )
    runs = 5
    report = {
        "corners": int(sum(len(o) for o in objs)),
        "views": len(objs),
        "noise_floor_px": truth["noise_px"] * math.sqrt(2),
        "truth": truth,
        "opencv": {"version": cv2.__version__},
    }
    # OpenCV's default (k1, k2, p1, p2, k3) and its tilted sensor (tau_x, tau_y, with the
    # rational and thin-prism terms it needs beside them held at 0 unless asked for).
    report["opencv"]["default"] = opencv_fit(objs, imgs, size, guess, 0, runs)
    report["opencv"]["tilted"] = opencv_fit(
        objs, imgs, size, guess, cv2.CALIB_TILTED_MODEL, runs
    )
    report["opencv"]["tilted_rational_thin_prism"] = opencv_fit(
        objs,
        imgs,
        size,
        guess,
        cv2.CALIB_TILTED_MODEL | cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL,
        runs,
    )

    def scheimd():
        out = subprocess.run(
            [binary, "calibrate", "--input", views_path],
            check=True,
            capture_output=True,
        )
        return json.loads(out.stdout)

    seconds, result = best_time(scheimd, runs)
    rows_out = {}
    for fit in result["comparison"]:
        p = fit["parameters"]
        row = {"rms_px": fit["rms_px"]}
        if "sensor_tilt_deg" in p:
            t, s = math.radians(p["sensor_tilt_deg"]), math.radians(p["sensor_swing_deg"])
            row["sensor_tilt_off_axis_deg"] = math.degrees(math.acos(math.cos(t) * math.cos(s)))
        rows_out[fit["model"]] = row
    report["scheimd"] = {
        "models": rows_out,
        "time_s_all_three_models_with_process_start": seconds,
    }
    json.dump(report, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
