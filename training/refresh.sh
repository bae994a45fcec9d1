#!/usr/bin/env bash
# Re-export models/<name>.safetensors from the best checkpoint of training/runs/<name>,
# regenerate the golden fixtures from it, run the training test suite, and commit
# models + fixtures + run log + checkpoint together (only those paths) if the tests pass.
#   training/refresh.sh [name] [--no-commit]
# WHICH=last exports the latest weights instead of the best-validation ones (the end of a
# cosine lr decay, --anneal-start/--anneal-steps of train.py).
set -euo pipefail
name="${1:-fast}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
VENV="$(.ci/venv.sh)"
run="training/runs/$name"
# Snapshot the checkpoint first: the background run rewrites ckpt.pt atomically every few minutes.
cp "$run/ckpt.pt" "$run/ckpt.snapshot.tmp"
# The model's serving input scale (the engine's `--input-scale model`), chosen by eval.py's rule,
# is kept beside its run: training/runs/<name>/input_scale (absent: 1).
scale_args=()
[ -f "$run/input_scale" ] && scale_args=(--input-scale "$(head -n1 "$run/input_scale")")
(cd training && "$VENV/bin/python" -m scv.export --ckpt "runs/$name/ckpt.snapshot.tmp" \
    --out "../models/$name.safetensors" --which "${WHICH:-best}" --name "$name" "${scale_args[@]}")
rm -f "$run/ckpt.snapshot.tmp"
if [ "$name" = "fast" ]; then
  "$VENV/bin/python" tests/fixtures/make_fixtures.py
fi
(cd training && "$VENV/bin/python" -m pytest -q tests)
if [ "${2:-}" != "--no-commit" ]; then
  steps="$("$VENV/bin/python" -c "import json,sys; from safetensors import safe_open; f=safe_open('models/$name.safetensors','pt'); m=f.metadata(); print(m.get('trained_steps','?'), m.get('trained_hours','?'))")"
  paths=("models/$name.safetensors" "$run/log.jsonl" "$run/ckpt.pt")
  [ -f "$run/input_scale" ] && paths+=("$run/input_scale")
  [ "$name" = "fast" ] && paths+=("tests/fixtures/golden.safetensors" "tests/fixtures/README.md")
  for i in 1 2 3 4 5; do [ -e .git/index.lock ] && sleep 1; done
  git add "${paths[@]}"
  git commit -q -m "models/$name: re-export best checkpoint (steps, hours: $steps), regenerate fixtures" -- "${paths[@]}"
  git log --oneline -1
fi
