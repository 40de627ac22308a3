#!/usr/bin/env bash
# Checks config/scheimd.service (installing systemd and strace when they are missing):
# - `systemd-analyze verify`: any output fails (verify only warns about unknown keys);
# - `systemd-analyze security`: the exposure score must be at most 1.5;
# - scripts/check-syscalls.py: the daemon, under strace through homing, a sweep, frames, events
#   and an emergency stop, calls nothing the unit's filters deny.
# Usage: scripts/verify-unit.sh [path to a built scheimd binary]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-${CARGO_TARGET_DIR:-$PWD/target}/debug/scheimd}"
[ -x "$bin" ] || cargo build --bin scheimd
need=()
command -v systemd-analyze >/dev/null 2>&1 || need+=(systemd)
command -v strace >/dev/null 2>&1 || need+=(strace)
if [ ${#need[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get update
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends "${need[@]}"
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
score=$(systemd-analyze security --offline=true "$dir/scheimd.service" 2>/dev/null \
  | sed -n 's/.*Overall exposure level for scheimd.service: \([0-9.]*\).*/\1/p')
if [ -z "$score" ] || ! awk -v s="$score" 'BEGIN { exit !(s <= 1.5) }'; then
  echo "systemd-analyze security: exposure ${score:-unknown}, more than 1.5" >&2
  systemd-analyze security --offline=true "$dir/scheimd.service" >&2 || true
  exit 1
fi
echo "config/scheimd.service: exposure $score (at most 1.5)"
python3 scripts/check-syscalls.py "$bin"
