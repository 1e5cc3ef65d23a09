"""Task c (pushing) under other cost weights: K at rest, K along the push, the cube's error.

For one model directory, runs task c (10 trials, the evaluation defaults: simulation CEM preset,
the task planner's propagation and sampler, or those of ``--propagation`` / ``--bound-handling``)
for each setting ALPHA_R,Q_LINEAR,RAMP_S[,WORK_SCALE] (compliance weight α_R, the Q growth
q_linear in 1/m, the target path's duration in s, and the compliance weight's fade with the work
against the contact in N m, inf: none; default the task's); the cost weights are traced, so
settings with the same path share one compiled program. Prints one JSON line per setting (the
tables under task c in docs/journal/tasks.md; those before 2026-12-18 ran ``--propagation ts_inf
--bound-handling cap`` without a fade, the task planner's then).

  python experiments/task_c_weights.py runs/explore 0.1,0,1,inf 0.1,0,1,1e-4 0.1,0,1,3e-5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import numpy as np

from mpvic_jax import flags, platform, tasks
from mpvic_jax.data import rundir
from mpvic_jax.jobs import evaluate, report

KEYS = ("return_mean", "stiffness_at_rest_mean", "stiffness_push_peak_mean",
        "stiffness_path_peak_mean", "stiffness_push_final_mean", "object_error_mean_m",
        "object_error_max_m", "diverged")


def setting(text: str) -> tuple[float, float, float, float | None]:
  values = text.split(",")
  try:
    if len(values) not in (3, 4):
      raise ValueError
    alpha_r, q_linear, ramp = (float(v) for v in values[:3])
    work_scale = float(values[3]) if len(values) == 4 else None
  except ValueError as err:
    raise argparse.ArgumentTypeError(
        f"{text!r} is not ALPHA_R,Q_LINEAR,RAMP_S[,WORK_SCALE]") from err
  try:  # validates
    tasks.TaskConfig(task="c", alpha_r=alpha_r, q_linear=q_linear, target_ramp_s=ramp,
                     work_scale=work_scale)
  except ValueError as err:
    raise argparse.ArgumentTypeError(str(err)) from err
  return alpha_r, q_linear, ramp, work_scale


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("model", type=pathlib.Path, help="run directory of mpvic_jax.explore")
  parser.add_argument("settings", nargs="+", type=setting,
                      help="ALPHA_R,Q_LINEAR,RAMP_S[,WORK_SCALE]")
  parser.add_argument("--trials", type=int, default=10)
  defaults = evaluate.EvaluateConfig.default_for(platform.backend())
  flags.add_planner(parser, defaults.planner, "the task planner's",
                    ("propagation", "bound_handling"))
  args = parser.parse_args()
  ensemble, model_state, meta = rundir.load_model(args.model)
  env_config = meta["env_config"].with_backend("auto", num_envs=1)
  config = dataclasses.replace(defaults, trials=args.trials,
                               planner=flags.planner_settings(args, defaults.planner))
  envs, programs = {}, {}
  for alpha_r, q_linear, ramp, work_scale in args.settings:
    if ramp not in envs:
      envs[ramp] = tasks.make(tasks.TaskConfig(task="c", env=env_config, target_ramp_s=ramp))
    task_config = dataclasses.replace(envs[ramp].config, alpha_r=alpha_r, q_linear=q_linear,
                                      work_scale=work_scale)
    out, timing = evaluate.run_variant(ensemble, model_state, envs[ramp], config,
                                       jax.random.PRNGKey(config.seed), "c", progress=False,
                                       cost_params=task_config.cost_params(), programs=programs)
    summary = report.summarise(out, task_config)
    # the summary's peak is over the path's first half (its window, doubled): the whole path
    dt = task_config.env.env_dt
    k_push = report.series(out, "stiffness")[..., list(tasks.SPECS["c"].push_axes)]
    t = np.arange(len(k_push)) * dt  # row i applies its K from t = i dt
    on_path = (t >= task_config.rest_s - 1e-6) & (t < task_config.rest_s + max(ramp, dt))
    summary["stiffness_path_peak_mean"] = float(k_push[on_path].max(axis=(0, 2)).mean())
    print(json.dumps({"alpha_r": alpha_r, "q_linear": q_linear, "ramp_s": ramp,
                      "work_scale": task_config.cost_work_scale,
                      **{k: summary[k] for k in KEYS}, "run_s": timing["run_s"]}), flush=True)


if __name__ == "__main__":
  main()
