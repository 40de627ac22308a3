#!/usr/bin/env bash
# Checks config/scheimd.service with `systemd-analyze verify` (installing systemd when it is
# missing). Any output fails the check: verify only warns about unknown keys, on stderr.
# Usage: scripts/verify-unit.sh [path to a built scheimd binary]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-${CARGO_TARGET_DIR:-$PWD/target}/debug/scheimd}"
[ -x "$bin" ] || cargo build --bin scheimd
if ! command -v systemd-analyze >/dev/null 2>&1; then
  sudo=""
  [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get update
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends systemd
fi
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
# verify checks that the ExecStart binary exists: point the unit at the one just built.
sed "s|/usr/local/bin/scheimd|$bin|g" config/scheimd.service > "$dir/scheimd.service"
if ! out=$(systemd-analyze verify "$dir/scheimd.service" 2>&1); then
  echo "$out" >&2
  exit 1
fi
if [ -n "$out" ]; then
  echo "systemd-analyze verify printed warnings:" >&2
  echo "$out" >&2
  exit 1
fi
echo "config/scheimd.service: systemd-analyze verify clean"
