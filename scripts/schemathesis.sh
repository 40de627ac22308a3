#!/usr/bin/env bash
# Schemathesis (PyPI, 4.x, in a venv of its own under target/) against `scheimd serve` on the
# built-in simulated rig, with tests/schemathesis/schemathesis.toml: every check, the stateful
# phase included, a fixed seed, bounded examples. Any failure fails the script.
# Usage: scripts/schemathesis.sh [path to a built scheimd binary]
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/lib.sh
bin="${1:-${CARGO_TARGET_DIR:-$PWD/target}/debug/scheimd}"
[ -x "$bin" ] || cargo build --bin scheimd
venv="${CARGO_TARGET_DIR:-$PWD/target}/schemathesis-venv"
python_venv "$venv" schemathesis "schemathesis==4.32.5"
work=$(mktemp -d)
port=$(free_port)
trap 'stop_daemon; rm -rf "$work"' EXIT
start_daemon "$bin" "$work" "$port"
report="${CARGO_TARGET_DIR:-$PWD/target}/schemathesis-report"
"$venv/bin/schemathesis" --config-file tests/schemathesis/schemathesis.toml run \
  "http://127.0.0.1:$port/v1/openapi.json" \
  --no-color --report junit --report-dir "$report"
daemon_survived "$work"
echo "schemathesis: no failures (report in $report)"
