#!/usr/bin/env bash
# The paper's Fig. 6 (a) and (b), Cartesian compliance with alpha_R = 0.1 and 0.01, from a clean
# clone (after `pip install -e .`): learn the model with the main job, then run deep MPVIC on
# task a with that model, untouched. Backend defaults apply (CPU: 32 robots, 6 400 transitions,
# 5 particles; GPU: 4 096 robots, 102 400 transitions, 20 particles).
#   bash experiments/fig6_task_a.sh [OUT]      -> OUT/model (the run), OUT/eval (a_high.*, a_low.*)
set -euo pipefail
out=${1:-runs/fig6}
python -m mpvic_jax.explore --out "$out/model"
python -m mpvic_jax.evaluate --model "$out/model" --task a --out "$out/eval"
