#!/usr/bin/env bash
# Runs every test, the hardware backends included (features aravis and v4l2), a one-minute
# fault soak, schemathesis against the daemon's OpenAPI document, a generated client's flow,
# then the operator's page in headless Chromium (which scripts/browser_test.sh installs,
# with playwright-core from npm, when missing). Installs the Debian
# packages first when they are missing: libaravis-dev and libusb-1.0-0-dev to build the
# Aravis backend, aravis-tools for the fake GigE Vision camera the tests run, libclang-dev for
# nokhwa's V4L2 bindings.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
command -v pkg-config >/dev/null 2>&1 || need+=(pkg-config)
pkg-config --exists aravis-0.8 2>/dev/null || need+=(libaravis-dev)
dpkg -s libusb-1.0-0-dev >/dev/null 2>&1 || need+=(libusb-1.0-0-dev)
command -v arv-fake-gv-camera-0.8 >/dev/null 2>&1 || need+=(aravis-tools)
dpkg -s libclang-dev >/dev/null 2>&1 || need+=(libclang-dev)
if [ ${#need[@]} -gt 0 ]; then
  echo "installing ${need[*]}" >&2
  sudo=""
  [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get update
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends "${need[@]}"
fi

cargo test --workspace --features aravis,v4l2 "$@"

# A one-minute fault soak on the built-in rig (README, "Fault soak"): sweeps back to back, a
# fault every few seconds; fails unless no move was lost or doubled, no frame mislabelled,
# every fault surfaced and every sweep ended. Its JSON report is printed.
RUST_LOG=warn cargo run --quiet --features aravis,v4l2 --bin scheimd -- soak --minutes 1 --seed 11

# The API against its own OpenAPI document (PyPI schemathesis, in a venv under target/).
./scripts/schemathesis.sh

# Acquisition software's flow through a Python client generated from the same document
# (PyPI openapi-python-client, in a venv under target/).
./scripts/generated_client.sh

# The operator's page (GET /) in headless Chromium (Debian chromium, npm playwright-core):
# home, jog, drag the volume, a planned sweep, the stage unplugged and back; screenshots in
# target/browser-shots/.
./scripts/browser_test.sh
