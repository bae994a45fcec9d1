#!/usr/bin/env bash
# Render an .rrd in the Rerun web viewer (pinned rerun-sdk CLI) in headless
# Chromium (software GL) and save a screenshot.
#
# Usage: screenshot.sh FILE.rrd OUT.png [WIDTHxHEIGHT] [VIRTUAL_TIME_MS]
# Needs `rerun` (the venv's) and Chromium ($CHROMIUM, else `chromium` on PATH); picks free ports itself.
set -euo pipefail
rrd="$1"; out="$2"; size="${3:-1600x1000}"; budget="${4:-40000}"
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
grpc_port="$(free_port)"; web_port="$(free_port)"
work="$(mktemp -d)"
rerun --serve-web --web-viewer-port "$web_port" --port "$grpc_port" "$rrd" >"$work/rerun.log" 2>&1 &
rerun_pid=$!
# The `rerun` entry point is a Python wrapper that runs the viewer binary as its child: stop the
# children first, or the binary outlives this script.
cleanup() {
  pkill -TERM -P "$rerun_pid" 2>/dev/null || true
  kill "$rerun_pid" 2>/dev/null || true
  wait "$rerun_pid" 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT
for _ in $(seq 1 300); do
  if python3 -c "import socket,sys; s=socket.socket(); sys.exit(s.connect_ex(('127.0.0.1',$web_port)))" 2>/dev/null \
     && python3 -c "import socket,sys; s=socket.socket(); sys.exit(s.connect_ex(('127.0.0.1',$grpc_port)))" 2>/dev/null; then
    break
  fi
  if ! kill -0 "$rerun_pid" 2>/dev/null; then cat "$work/rerun.log" >&2; exit 1; fi
  sleep 0.1
done
url="http://127.0.0.1:${web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A${grpc_port}%2Fproxy&renderer=webgl"
"${CHROMIUM:-chromium}" --headless=new --no-sandbox --use-angle=swiftshader --enable-unsafe-swiftshader \
  --disable-background-networking --disable-component-update --disable-sync --no-first-run \
  --disable-quic --user-data-dir="$work/profile" --window-size="${size/x/,}" \
  --virtual-time-budget="$budget" --screenshot="$out" "$url" >"$work/chromium.log" 2>&1 || {
  cat "$work/chromium.log" >&2; exit 1; }
test -s "$out"
