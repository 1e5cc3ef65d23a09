"""Compliant in every rest, not only the first: deep MPVIC's stiffness in each rest window of an
episode (before, between and after pushes), with the task planner's warm start filled with the
middle of the bounds (PETS's ``cem.shift``, the task planner's ``presets.TASK_SHIFT_FILL``) and
with its own last step (``CEMConfig.shift_fill='last'``).

The episode (a task ``press_release`` registered here, as the README's "Writing a task"
shows): 10 s at home, 10 N pushes of 1 s along +z (from 1 s), +x (from 4 s) and -y (from 7 s),
rest between and after. Task a's own first second is in the same table.

  python experiments/rest_windows.py --model RUN [--trials 4] [--cem-preset simulation]
      [--start-stiffness 300] [--bound-handling cap] [--initial-std 300]

Prints a table (K over the first second, over every step with no force, and under force, N/m),
then one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import flags, tasks
from mpvic_jax.data import rundir
from mpvic_jax.jobs import report
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.planning import cem
from mpvic_jax.planning.presets import PlannerSettings, tracking_planner

PUSHES = ((1.0, (0.0, 0.0, 10.0)), (4.0, (10.0, 0.0, 0.0)), (7.0, (0.0, -10.0, 0.0)))  # s, N


@tasks.register
class PressTask(tasks.TaskEnv):
  """Hold home; 1 s pushes of ``PUSHES`` with rests between."""
  spec = tasks.TaskSpec("press_release", "free_space", sense_contacts=False)

  def force(self, info):
    t = info.t * self.robot.config.env_dt
    total = jnp.zeros(3)
    for start, push in PUSHES:
      on = (t >= start - 1e-6) & (t < start + 1.0 - 1e-6)
      total = total + jnp.where(on, jnp.asarray(push), 0.0)
    return total


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--model", required=True, help="a `python -m mpvic_jax.explore` run")
  p.add_argument("--trials", type=int, default=4)
  p.add_argument("--alpha-r", type=float, default=0.1, help="the tracking cost's alpha_R")
  flags.add_planner(p, PlannerSettings(), "the task planner's",
                    ("cem_preset", "start_stiffness", "bound_handling", "initial_std"))
  p.add_argument("--seed", type=int, default=0)
  args = p.parse_args(argv)
  settings = flags.planner_settings(args, PlannerSettings())
  ensemble, model, meta = rundir.load_model(args.model)
  env = meta["env_config"]
  rows = []
  for name, config in (("a", tasks.TaskConfig(task="a", alpha_r=args.alpha_r, env=env)),
                       ("press_release", tasks.TaskConfig(task="press_release", duration=10.0,
                                                          alpha_r=args.alpha_r, env=env))):
    task = tasks.make(config)
    for fill in cem.SHIFT_FILLS:
      planner = tracking_planner(ensemble, config.env,
                                 dataclasses.replace(settings, shift_fill=fill),
                                 config.fixed_stiffness)
      run = jax.jit(lambda key, planner=planner, task=task: tasks.mpvic_steps(
          task, planner, model, task.config.cost_params(),
          tasks.mpvic_start(task, planner, args.trials, key, settings.start_stiffness),
          task.config.steps)[1])
      out = jax.device_get(run(jax.random.PRNGKey(args.seed)))
      summary = report.summarise({k: np.asarray(v) for k, v in out.items()}, config)
      rows.append({"task": name, "shift_fill": fill,
                   "first_s": summary["stiffness_at_rest_mean"],
                   "all_rest": summary["stiffness_at_rest_all_mean"],
                   "under_force": summary["stiffness_under_force_mean"],
                   "corr": summary["corr_stiffness_abs_force"],
                   "return": summary["return_mean"],
                   "deviation_mm": 1e3 * summary["deviation_mean_m"]})
      print(rows[-1], flush=True)
  print_table(rows, [("task", "task", "s"), ("shift_fill", "warm start fill", "s"),
                     ("first_s", "K first 1 s", ".0f"), ("all_rest", "K every rest", ".0f"),
                     ("under_force", "K under force", ".0f"), ("corr", "corr(K, |f|)", ".2f"),
                     ("return", "return", ".3f"),
                     ("deviation_mm", "deviation mm", ".2f")])
  print(json.dumps({"experiment": "rest_windows", "model": args.model, "trials": args.trials,
                    "planner": dataclasses.asdict(settings),
                    "alpha_r": args.alpha_r, "rows": rows, **device_info()}))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
