#!/usr/bin/env bash
# The daemon's OpenAPI document checked by openapi-spec-validator, a Python client generated
# from it (PyPI openapi-python-client; both pinned, in a venv of its own under target/), then
# acquisition software's flow through it
# (tests/generated_client/flow.py) against `scheimd serve` on the built-in simulated rig. Fails
# if the generator cannot read the document or any step's answer does not parse.
# Usage: scripts/generated_client.sh [path to a built scheimd binary]
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/lib.sh
target="${CARGO_TARGET_DIR:-$PWD/target}"
bin="${1:-$target/debug/scheimd}"
[ -x "$bin" ] || cargo build --bin scheimd
venv="$target/generated-client-venv"
python_venv "$venv" openapi-python-client "openapi-python-client==0.29.1" "openapi-spec-validator==0.9.0"
work=$(mktemp -d)
port=$(free_port)
trap 'stop_daemon; rm -rf "$work"' EXIT
start_daemon "$bin" "$work" "$port"
"$venv/bin/python" -c "import urllib.request, sys; sys.stdout.buffer.write(urllib.request.urlopen('http://127.0.0.1:$port/v1/openapi.json').read())" > "$work/openapi.json"
# The document is valid OpenAPI 3.1 by the specification's own schema.
"$venv/bin/openapi-spec-validator" "$work/openapi.json"
out="$target/generated-client"
rm -rf "$out"
mkdir -p "$out"
# The generator formats its output with ruff, which its venv holds.
PATH="$venv/bin:$PATH" "$venv/bin/openapi-python-client" generate --path "$work/openapi.json" \
  --output-path "$out/scheimd_client" --meta none --config tests/generated_client/config.yaml \
  > "$work/generate.log" 2>&1 || { cat "$work/generate.log" >&2; exit 1; }
if grep -q "WARNING" "$work/generate.log" && grep "WARNING" "$work/generate.log" | grep -v -q "GET /v1/camera/live"; then
  # Only the MJPEG stream (multipart/x-mixed-replace) is beyond a generated client.
  cat "$work/generate.log" >&2
  echo "the generator skipped parts of the document" >&2
  exit 1
fi
PYTHONPATH="$out" "$venv/bin/python" tests/generated_client/flow.py "http://127.0.0.1:$port"
daemon_survived "$work"
