#!/usr/bin/env bash
# Resumes the fast-long fine-tune (training/runs/RULE-2026-12-22.txt, rule of 2026-12-25T16:00Z)
# from its checkpoint, in the background at nice 19, with the flags it was started with. Stop it
# with SIGTERM: it finishes the step, validates and writes ckpt.pt. Run from the repository root.
set -euo pipefail
VENV=$(.ci/venv.sh)
exec nice -n 19 "$VENV/bin/python" training/train.py --config fast --name fast-long --resume --minutes "${MINUTES:-900}" \
  --lr 1.2e-4 --warmup 1 --anneal-start 32975 --anneal-steps 3000 --max-steps 35975 \
  --render-scale-frac 0.9 --max-render-scale 2 --large-disp-frac 0.15 --long-iters-frac 0.5 --long-iters 12 \
  --workers 1 --threads 1 --no-progress
