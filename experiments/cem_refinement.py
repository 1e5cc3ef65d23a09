"""Which of the CEM's numbers make a model's task plans compliant in every rest and K follow |f|:
the real-robot and simulation presets and the steps between them (population, elites, momentum
alpha, iterations; horizon 5), each on task a and ``rest_windows``' press-and-release episode, in
the model's own simulation ('truncate', from 300 N/m, the middle fill, the ensemble's mean).

  python experiments/cem_refinement.py --model RUN [--trials 4] [--only NAME ...]

Prints a table (K over the first second, over every step with no force and under force, N/m;
corr(K, |f|); the return) per CEM setting and episode, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import mpvic_jax  # noqa: E402,F401  (XLA flags first)

# isort: split

import jax  # noqa: E402
import numpy as np  # noqa: E402
import rest_windows  # noqa: E402,F401  (registers the press_release episode)

from mpvic_jax import tasks  # noqa: E402
from mpvic_jax.data import rundir  # noqa: E402
from mpvic_jax.jobs import report  # noqa: E402
from mpvic_jax.jobs.benchmarking import device_info, print_table  # noqa: E402
from mpvic_jax.planning import cem, mpc  # noqa: E402

# name -> (population, elites, alpha, iterations): the two presets and the steps between them
CONFIGS = {"real_robot": (64, 32, 0.5, 5), "simulation": (200, 40, 0.1, 10),
           "64/32/0.1/5": (64, 32, 0.1, 5), "64/13/0.5/5": (64, 13, 0.5, 5),
           "64/13/0.1/5": (64, 13, 0.1, 5), "64/13/0.1/10": (64, 13, 0.1, 10),
           "100/20/0.1/5": (100, 20, 0.1, 5), "200/40/0.5/5": (200, 40, 0.5, 5)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--model", required=True, help="a `python -m mpvic_jax.explore` run")
  p.add_argument("--trials", type=int, default=4)
  p.add_argument("--only", nargs="+", choices=list(CONFIGS), default=list(CONFIGS))
  args = p.parse_args(argv)
  ensemble, model, meta = rundir.load_model(args.model)
  env = meta["env_config"]
  episodes = {"a": tasks.TaskConfig(task="a", alpha_r=0.1, env=env),
              "press_release": tasks.TaskConfig(task="press_release", duration=10.0,
                                                alpha_r=0.1, env=env)}
  rows = []
  for name in args.only:
    population, elites, alpha, iterations = CONFIGS[name]
    for episode, config in episodes.items():
      task = tasks.make(config)
      search = cem.CEMConfig(population=population, elites=elites, alpha=alpha,
                             iterations=iterations, horizon=5,
                             lower=(env.stiffness_min,) * 3, upper=(env.stiffness_max,) * 3,
                             fixed=config.fixed_stiffness, bound_handling="truncate",
                             unroll=False)
      planner = mpc.MPVICPlanner(ensemble, mpc.tracking_cost,
                                 mpc.PlannerConfig(cem=search, propagation="mean"))
      run = jax.jit(lambda key, planner=planner, task=task: tasks.mpvic_steps(
          task, planner, model, task.config.cost_params(),
          tasks.mpvic_start(task, planner, args.trials, key, 300.0), task.config.steps)[1])
      out = jax.device_get(run(jax.random.PRNGKey(0)))
      s = report.summarise({k: np.asarray(v) for k, v in out.items()}, config)
      rows.append({"cem": name, "episode": episode, "first_s": s["stiffness_at_rest_mean"],
                   "all_rest": s["stiffness_at_rest_all_mean"],
                   "under_force": s["stiffness_under_force_mean"],
                   "corr": s["corr_stiffness_abs_force"], "return": s["return_mean"]})
      print(rows[-1], flush=True)
  print_table(rows, [("cem", "CEM (pop/elites/alpha/iters)", "s"), ("episode", "episode", "s"),
                     ("first_s", "K first 1 s", ".0f"), ("all_rest", "K every rest", ".0f"),
                     ("under_force", "K under force", ".0f"), ("corr", "corr(K, |f|)", ".2f"),
                     ("return", "return", ".3f")])
  print(json.dumps({"experiment": "cem_refinement", "model": args.model, "trials": args.trials,
                    "rows": rows, **device_info()}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
