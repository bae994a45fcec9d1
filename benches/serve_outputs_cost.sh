#!/usr/bin/env bash
# What a calibrated stream's outputs cost on `scvd serve` when nobody subscribes, and with
# subscribers: the same synthetic 640x480 camera (`scv stream --synthetic --rate 0`, 40 s) against
# (1) a stream without calibration, (2) a calibrated stream with no output subscriber, (3) the
# calibrated stream with Python subscribers of depth, points and confidence. Prints each run's
# camera summary and daemon status (take -> publish latency and compute p50: their difference
# is what the daemon adds to the engine), with the CPU model. Needs a release build and the
# venv; run from the repository root: benches/serve_outputs_cost.sh
set -u
root=$(pwd)
B=${CARGO_TARGET_DIR:-$HOME/.cache/scv-stereo/target}/release
VENV=$(.ci/venv.sh) || exit 1
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# A 640x480 rig: f 500 px, baseline 0.12 m, no distortion, already rectified.
m="[ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]"
i="[ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]"
{
  echo "%YAML:1.0"; echo "---"; echo "image_width: 640"; echo "image_height: 480"
  for k in M1 M2; do printf '%s: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: %s\n' "$k" "$m"; done
  for k in D1 D2; do printf '%s: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0., 0., 0., 0., 0. ]\n' "$k"; done
  for k in R1 R2; do printf '%s: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: %s\n' "$k" "$i"; done
  printf 'P1: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 500., 0., 320., 0., 0., 500., 240., 0., 0., 0., 1., 0. ]\n'
  printf 'P2: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 500., 0., 320., -60., 0., 500., 240., 0., 0., 0., 1., 0. ]\n'
} > "$work/rig.yml"
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(date -u +%F)"
runs=0
run() { # label, calibration flag (or empty), subscribed outputs
  runs=$((runs + 1))
  export SCV_DOMAIN="oc$$-$runs"
  # shellcheck disable=SC2086
  "$B/scvd" serve --stream cam0 $2 --model "$root/models/fast.safetensors" --threads 2 --input-scale 1 \
    > "$work/$1.out" 2> "$work/$1.err" &
  local daemon=$! subs=()
  sleep 3
  for o in $3; do
    "$VENV/bin/python" client/python/subscribe_disparity.py --stream cam0 --output "$o" --count 1000000 \
      --timeout 60 > /dev/null 2>&1 &
    subs+=($!)
  done
  sleep 2
  echo "== $1"
  "$B/scv" stream --synthetic --size 640x480 --rate 0 --seconds 40 --quiet 2>&1 | grep -E "latency|frames sent"
  "$B/scv" status --stream cam0 --timeout 2 | tr '|' '\n' | grep latency
  [ ${#subs[@]} -gt 0 ] && kill "${subs[@]}" 2>/dev/null
  kill -INT "$daemon"; wait "$daemon" || true
}
run "no-calibration" "" ""
run "calibrated-no-subscriber" "--calibration cam0=$work/rig.yml" ""
run "calibrated-depth-points-confidence" "--calibration cam0=$work/rig.yml" "depth points confidence"
