#!/usr/bin/env bash
# Prints the path of a Chromium for the Rerun web-viewer test, installing
# Debian's `chromium` package first when none is on PATH.
set -euo pipefail
if ! command -v chromium >/dev/null 2>&1; then
  echo "installing chromium for the Rerun viewer test" >&2
  apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >&2
fi
command -v chromium
