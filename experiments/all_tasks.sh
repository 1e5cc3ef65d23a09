#!/usr/bin/env bash
# Tasks a-e (the paper's Fig. 6 a-d and its two real-robot tasks, simulated) from a clean clone
# (after `pip install -e .`): learn the model once with the main job, then run deep MPVIC on every
# task with that model, untouched, with the paper's trial counts (a: 20, b-e: 10).
#   bash experiments/all_tasks.sh [OUT]   -> OUT/model (the run), OUT/eval/<task>/ (PNG, CSV, MP4,
#                                            summary.json per task)
set -euo pipefail
out=${1:-runs/all_tasks}
python -m mpvic_jax.explore --out "$out/model"
python -m mpvic_jax.evaluate --model "$out/model" --task a --trials 20 --out "$out/eval/a"
for task in b c d e; do
  python -m mpvic_jax.evaluate --model "$out/model" --task "$task" --trials 10 --out "$out/eval/$task"
done
