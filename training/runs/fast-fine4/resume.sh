#!/usr/bin/env bash
# Resumes the fast-fine4 fine-tune (training/runs/RULE-2026-12-22.txt, rule of 2026-12-25T09:30Z)
# from its checkpoint, in the background at nice 19, with the flags it was started with. Stop it
# with SIGTERM: it finishes the step, validates and writes ckpt.pt. Run from the repository root.
set -euo pipefail
VENV=$(.ci/venv.sh)
exec nice -n 19 "$VENV/bin/python" training/train.py --config fast --name fast-fine4 --resume --minutes "${MINUTES:-900}" \
  --lr 1.2e-4 --warmup 1 --anneal-start 35975 --anneal-steps 3000 --max-steps 38975 \
  --render-scale-frac 0.9 --max-render-scale 4 --large-disp-frac 0.15 --workers 1 --threads 1 --no-progress
