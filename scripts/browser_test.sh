#!/usr/bin/env bash
# The operator's page (GET /) in a real browser: Debian's Chromium, headless, driven by
# playwright-core (npm, pinned in tests/browser/package-lock.json; no browser download) through
# tests/browser/page.test.mjs, against `scheimd serve` on a simulated rig whose stage is a
# separate scheim-sim with a control socket, so that the test can unplug it. Screenshots of every
# step land in target/browser-shots/. Installs chromium (apt) and the npm package when they are
# missing; with no Chromium to be had it fails, saying so, rather than skipping.
# With --bench first, instead: what the open page costs a sweep, on the built-in rig
# (tests/browser/page_load.mjs, JSON; best with release binaries).
# Usage: scripts/browser_test.sh [--bench] [scheimd binary] [scheim-sim binary]
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/lib.sh
bench=0
if [ "${1:-}" = --bench ]; then
  bench=1
  shift
fi
target="${CARGO_TARGET_DIR:-$PWD/target}"
bin="${1:-$target/debug/scheimd}"
sim="${2:-$target/debug/scheim-sim}"
[ -x "$bin" ] && [ -x "$sim" ] || cargo build --bin scheimd --bin scheim-sim
chromium="${CHROMIUM:-/usr/bin/chromium}"
[ -x "$chromium" ] || apt_install chromium || true
if [ ! -x "$chromium" ]; then
  echo "browser test: no Chromium at $chromium (Debian package chromium, or set CHROMIUM)" >&2
  exit 1
fi
if ! command -v npm >/dev/null 2>&1; then
  echo "browser test: npm is needed for playwright-core (Debian packages nodejs and npm)" >&2
  exit 1
fi
(cd tests/browser && npm ci --no-audit --no-fund --loglevel=error)

work=$(mktemp -d)
if [ $bench = 1 ]; then
  trap 'stop_daemon; rm -rf "$work"' EXIT
  port=$(free_port)
  start_daemon "$bin" "$work" "$port"
  SCHEIMD_URL="http://127.0.0.1:$port" DAEMON_PID="$daemon" CHROMIUM="$chromium" \
    node tests/browser/page_load.mjs
  exit 0
fi
trap 'stop_daemon; [ -n "${stage:-}" ] && kill "$stage" 2>/dev/null; rm -rf "$work"' EXIT
# The stage: scheim-sim's firmware on a pty that `$work/stage` follows across an unplug.
"$sim" stage --link "$work/stage" --control "$work/control" > "$work/stage.out" 2>&1 &
stage=$!
for _ in $(seq 100); do
  [ -S "$work/control" ] && [ -e "$work/stage" ] && break
  sleep 0.1
done
# config/sim.toml's rig on that stage, the simulated camera rendering at the measured pose.
sed -e "s|^port = \"sim\"|port = \"$work/stage\"|" \
    -e "s|profile = \"lenses/|profile = \"$PWD/config/lenses/|" config/sim.toml > "$work/rig.toml"
port=$(free_port)
start_daemon "$bin" "$work" "$port" --config "$work/rig.toml"
first=$daemon
# A second daemon, the built-in rig asking for a bearer token.
token="browser-test-token-$(date +%s)-$$"
sed -e "s|^\[http\]|[http]\ntoken = \"$token\"|" \
    -e "s|profile = \"lenses/|profile = \"$PWD/config/lenses/|" config/sim.toml > "$work/token.toml"
mkdir -p "$work/second"
token_port=$(free_port)
start_daemon "$bin" "$work/second" "$token_port" --config "$work/token.toml"
second=$daemon
trap 'kill "$first" "$second" 2>/dev/null; [ -n "${stage:-}" ] && kill "$stage" 2>/dev/null; rm -rf "$work"' EXIT
shots="$target/browser-shots"
rm -rf "$shots"
mkdir -p "$shots"
SCHEIMD_URL="http://127.0.0.1:$port" SIM_CONTROL="$work/control" SHOTS_DIR="$shots" \
  TOKEN_URL="http://127.0.0.1:$token_port" TOKEN="$token" \
  CHROMIUM="$chromium" node tests/browser/page.test.mjs
daemon=$first
daemon_survived "$work"
daemon=$second
daemon_survived "$work/second"
