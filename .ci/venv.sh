#!/usr/bin/env bash
# Prints the path of the project's Python venv, creating it first if needed.
# The venv lives outside the clone, keyed by the hash of the pinned
# requirements, so CI runs and sessions reuse it; a missing one is built.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
req="$root/training/requirements.txt"
hash="$(sha256sum "$req" | cut -c1-16)"
cache="${SCV_CACHE_DIR:-$HOME/.cache/scv-stereo}"
venv="$cache/venv-$hash"
if [ ! -x "$venv/bin/python" ] || [ ! -f "$venv/.complete" ]; then
  rm -rf "$venv"
  mkdir -p "$cache"
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$req" >&2
  "$venv/bin/rerun" analytics disable >/dev/null 2>&1 || true
  touch "$venv/.complete"
fi
echo "$venv"
