#!/usr/bin/env bash
# Issue 13's benchmark: scheimd's moving-pupil calibration against OpenCV's calibrateCamera
# (CALIB_TILTED_MODEL among its models) on the same corners (views.json, from the simulator's
# truth; see compare.py). Sets up its own venv (opencv-python-headless, numpy from PyPI) under
# target/ and builds the release binary. Prints one JSON document.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=target/opencv-venv
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet opencv-python-headless numpy
fi
cargo build --release --quiet --bin scheimd
"$venv/bin/python" scripts/opencv_calibration/compare.py target/release/scheimd
