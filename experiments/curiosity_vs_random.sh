#!/usr/bin/env bash
# Sample efficiency of curiosity-driven vs random exploration (issue 5): both on the same budget
# and seed, for several seeds; each seed's OUT/seedS/comparison.{png,json} holds the curves, and
# the script prints the final held-out errors per seed and their mean.
#   bash experiments/curiosity_vs_random.sh [OUT] [SEEDS...]    (default: runs/sample_efficiency 0 1 2)
set -euo pipefail
out=${1:-runs/sample_efficiency}
shift || true
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(0 1 2)
for seed in "${seeds[@]}"; do
  python -m mpvic_jax.explore --exploration both --seed "$seed" --out "$out/seed$seed"
done
python - "$out" "${seeds[@]}" <<'PY'
import json, pathlib, sys
import numpy as np
out, seeds = pathlib.Path(sys.argv[1]), sys.argv[2:]
keys = ("free_space_mse_pos", "free_space_mse_vel", "free_space_nll", "task_a_mse_pos")
rows = {s: json.loads((out / f"seed{s}" / "comparison.json").read_text()) for s in seeds}
print("seed  exploration  transitions  " + "  ".join(keys))
for s, runs in rows.items():
  for name, summary in runs.items():
    print(f"{s:>4}  {name:>11}  {summary['transitions']:>11}  "
          + "  ".join(f"{summary[k]:.3e}" for k in keys))
for name in ("curiosity", "random"):
  print(f"mean  {name:>11}  " + " " * 11 + "  "
        + "  ".join(f"{np.mean([rows[s][name][k] for s in seeds]):.3e}" for k in keys))
PY
