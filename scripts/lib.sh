# Shared by the scripts that run tools against a live daemon (schemathesis.sh,
# generated_client.sh, browser_test.sh): Debian packages on demand, a Python venv of pinned
# tools, a free port, and `scheimd serve` started and waited for. Source it; it sets nothing
# until a function is called.

# apt_install PACKAGE...: installs the Debian packages, through sudo when not root.
apt_install() {
  local sudo=""
  [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get update
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends "$@"
}

# python_venv DIR MARKER REQUIREMENT...: a venv at DIR holding the pinned requirements, made
# unless DIR/bin/MARKER already exists.
python_venv() {
  local venv=$1 marker=$2
  shift 2
  [ -x "$venv/bin/$marker" ] && return 0
  if ! python3 -m venv "$venv" 2>/dev/null; then
    # Debian's own python3 keeps venv in a package of its own.
    apt_install python3-venv
    rm -rf "$venv"
    python3 -m venv "$venv"
  fi
  "$venv/bin/pip" install --quiet "$@"
}

# free_port: prints a TCP port free on loopback now.
free_port() {
  python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# start_daemon BIN WORK PORT [ARG...]: `BIN serve` on 127.0.0.1:PORT storing under WORK, its
# output in WORK/daemon.out and WORK/daemon.log; sets `daemon` to its pid and returns once it
# prints its URL (or fails after 20 s).
start_daemon() {
  local bin=$1 work=$2 port=$3
  shift 3
  "$bin" serve --bind "127.0.0.1:$port" --storage "$work/sweeps" "$@" \
    > "$work/daemon.out" 2> "$work/daemon.log" &
  daemon=$!
  for _ in $(seq 200); do
    grep -q http:// "$work/daemon.out" 2>/dev/null && return 0
    kill -0 "$daemon" 2>/dev/null || break
    sleep 0.1
  done
  echo "scheimd did not start:" >&2
  tail -20 "$work/daemon.log" >&2
  return 1
}

# daemon_survived WORK: fails, with the log's tail, if the daemon started by start_daemon died.
daemon_survived() {
  if ! kill -0 "$daemon" 2>/dev/null; then
    echo "scheimd died during the run:" >&2
    tail -20 "$1/daemon.log" >&2
    return 1
  fi
}

# stop_daemon: ends the daemon start_daemon started, if any (for an EXIT trap).
stop_daemon() {
  if [ -n "${daemon:-}" ]; then
    kill "$daemon" 2>/dev/null || true
    wait "$daemon" 2>/dev/null || true
  fi
}
