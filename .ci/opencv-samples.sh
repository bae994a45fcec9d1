#!/usr/bin/env bash
# Prints the directory of OpenCV's sample images (the left01..right14 stereo chessboards the
# calibration test calibrates a real camera from), installing Debian's `opencv-doc` package
# first when they are missing.
set -euo pipefail
dir=/usr/share/doc/opencv-doc/examples/data
if [ ! -f "$dir/left01.jpg" ]; then
  echo "installing opencv-doc for the OpenCV sample stereo chessboards" >&2
  apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends opencv-doc >&2
fi
echo "$dir"
