#!/usr/bin/env bash
# Sample efficiency of curiosity-driven vs random exploration (issue 5): both on the same budget
# and seed, for several seeds; each seed's OUT/seedS/comparison.{png,json} holds the curves, and
# the script prints the final held-out errors per seed and their mean, and the transitions
# curiosity needed to reach random exploration's final position error on each held-out set
# (free space, task a, task c; linear interpolation between curiosity's fits) as a fraction of
# random's (the issue asks <= 1/3).
#   bash experiments/curiosity_vs_random.sh [OUT] [SEEDS...]    (default: runs/sample_efficiency 0 1 2)
#   EXPLORE_FLAGS="--num-envs 128 --initial-steps 25 --round-steps 25 --rounds 7 --chunk-steps 5" \
#     bash experiments/curiosity_vs_random.sh runs/sample_efficiency_25k    # a 4x larger budget
set -euo pipefail
out=${1:-runs/sample_efficiency}
shift || true
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(0 1 2)
for seed in "${seeds[@]}"; do
  # shellcheck disable=SC2086  # EXPLORE_FLAGS is a list of flags
  python -m mpvic_jax.explore --exploration both --seed "$seed" --out "$out/seed$seed" ${EXPLORE_FLAGS:-}
done
python - "$out" "${seeds[@]}" <<'PY'
import csv, json, pathlib, sys
import numpy as np
out, seeds = pathlib.Path(sys.argv[1]), sys.argv[2:]
keys = ("free_space_mse_pos", "free_space_mse_vel", "free_space_nll", "task_a_mse_pos",
        "task_c_mse_pos")
rows = {s: json.loads((out / f"seed{s}" / "comparison.json").read_text()) for s in seeds}


def curve(seed, name, key):
  with open(out / f"seed{seed}" / name / "metrics.csv") as f:
    fits = [r for r in csv.DictReader(f) if r.get("transitions") and r.get(key)]
  return [(float(r["transitions"]), float(r[key])) for r in fits]


def transitions_to_reach(points, goal):
  """First crossing of goal by the piecewise-linear curve, or None."""
  for (t0, e0), (t1, e1) in zip(points, points[1:]):
    if e1 <= goal:
      return t0 if e0 <= goal else t0 + (t1 - t0) * (e0 - goal) / (e0 - e1)
  return points[0][0] if points and points[0][1] <= goal else None


print("seed  exploration  transitions  " + "  ".join(keys))
for s, runs in rows.items():
  for name, summary in runs.items():
    print(f"{s:>4}  {name:>11}  {summary['transitions']:>11}  "
          + "  ".join(f"{summary[k]:.3e}" for k in keys))
for name in ("curiosity", "random"):
  print(f"mean  {name:>11}  " + " " * 11 + "  "
        + "  ".join(f"{np.mean([rows[s][name][k] for s in seeds]):.3e}" for k in keys))
fractions, means = {}, {}
for key in ("free_space_mse_pos", "task_a_mse_pos", "task_c_mse_pos"):
  fractions[key] = []
  for s in seeds:
    random_curve = curve(s, "random", key)
    goal, budget = random_curve[-1][1], random_curve[-1][0]
    reached = transitions_to_reach(curve(s, "curiosity", key), goal)
    fractions[key].append(None if reached is None else reached / budget)
    print(f"seed {s}: curiosity reaches random's final {key} {goal:.3e} ({budget:.0f} "
          f"transitions) " + ("never" if reached is None else
                              f"after {reached:.0f} transitions = {reached / budget:.2f} of random's"))
  done = [f for f in fractions[key] if f is not None]
  means[key] = float(np.mean(done)) if len(done) == len(seeds) else None
print(json.dumps({"fractions": fractions, "mean_fraction": means}))
PY
