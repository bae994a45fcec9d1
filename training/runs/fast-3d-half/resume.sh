#!/usr/bin/env bash
# Resumes the fast-3d-half fine-tune (training/runs/RULE-2026-12-22.txt) from its checkpoint, in the
# background at nice 19, with the flags it was started with. Needs the texture library
# (training/textures/README.md). Stop it with SIGTERM: it finishes the step, validates and
# writes ckpt.pt. Run from the repository root.
set -euo pipefail
VENV=$(.ci/venv.sh)
(cd training && [ -f "${SCV_CACHE_DIR:-$HOME/.cache/scv-stereo}/textures/manifest.tsv" ] || "$VENV/bin/python" -m scv.textures build)
exec nice -n 19 "$VENV/bin/python" training/train.py --config fast --name fast-3d-half --resume --minutes "${MINUTES:-900}" \
  --scenes3d-frac 0.3 --long-iters-frac 0.1 --long-iters 16 --deep-frac 0.25 --deep-max-iters 96 \
  --lr 1.2e-4 --warmup 1 --anneal-start 32975 --anneal-steps 3000 --val3d-size 12 \
  --render-scale-frac 0.9 --max-render-scale 2 --large-disp-frac 0.15 --workers 1 --threads 1 --no-progress
