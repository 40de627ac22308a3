#!/usr/bin/env bash
# Schemathesis (PyPI, 4.x, in a venv of its own under target/) against `scheimd serve` on the
# built-in simulated rig, with tests/schemathesis/schemathesis.toml: every check, the stateful
# phase included, a fixed seed, bounded examples. Any failure fails the script.
# Usage: scripts/schemathesis.sh [path to a built scheimd binary]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-${CARGO_TARGET_DIR:-$PWD/target}/debug/scheimd}"
[ -x "$bin" ] || cargo build --bin scheimd
venv="${CARGO_TARGET_DIR:-$PWD/target}/schemathesis-venv"
if [ ! -x "$venv/bin/schemathesis" ]; then
  if ! python3 -m venv "$venv" 2>/dev/null; then
    # Debian's own python3 keeps venv in a package of its own.
    sudo=""
    [ "$(id -u)" = 0 ] || sudo="sudo"
    $sudo apt-get update
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends python3-venv
    rm -rf "$venv"
    python3 -m venv "$venv"
  fi
  "$venv/bin/pip" install --quiet "schemathesis==4.32.5"
fi
work=$(mktemp -d)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$bin" serve --bind "127.0.0.1:$port" --storage "$work/sweeps" > "$work/daemon.out" 2> "$work/daemon.log" &
daemon=$!
trap 'kill $daemon 2>/dev/null; wait $daemon 2>/dev/null; rm -rf "$work"' EXIT
for _ in $(seq 100); do
  grep -q http:// "$work/daemon.out" 2>/dev/null && break
  sleep 0.1
done
report="${CARGO_TARGET_DIR:-$PWD/target}/schemathesis-report"
"$venv/bin/schemathesis" --config-file tests/schemathesis/schemathesis.toml run \
  "http://127.0.0.1:$port/v1/openapi.json" \
  --no-color --report junit --report-dir "$report"
if ! kill -0 $daemon 2>/dev/null; then
  echo "scheimd died during the run:" >&2
  tail -20 "$work/daemon.log" >&2
  exit 1
fi
echo "schemathesis: no failures (report in $report)"
