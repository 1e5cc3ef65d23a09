"""Task c (pushing) under other cost weights: K at rest, K along the push, the cube's error.

For one model directory, runs task c (10 trials, the evaluation defaults: simulation CEM preset,
the CPU's or GPU's particles, the 'cap' sampler) for each setting ALPHA_R,Q_LINEAR,RAMP_S
(compliance weight α_R, the Q growth q_linear in 1/m, and the target path's duration in s); the
cost weights are traced, so settings with the same path share one compiled program. Prints one
JSON line per setting (the table under task c in docs/tasks.md).

  python experiments/task_c_weights.py runs/sample_efficiency_100k/seed0/curiosity \\
      0.1,0,1 0.01,0,1 0.01,100,1 0.001,0,1 0.01,0,0.5 0.001,0,0.5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import mpvic_jax  # noqa: F401  (XLA flags first)

import jax

from mpvic_jax import evaluate, explore, tasks

KEYS = ("return_mean", "stiffness_at_rest_mean", "stiffness_push_peak_mean",
        "stiffness_push_final_mean", "object_error_mean_m", "object_error_max_m", "diverged")


def setting(text: str) -> tuple[float, float, float]:
  try:
    alpha_r, q_linear, ramp = (float(v) for v in text.split(","))
  except ValueError as err:
    raise argparse.ArgumentTypeError(f"{text!r} is not ALPHA_R,Q_LINEAR,RAMP_S") from err
  tasks.TaskConfig(task="c", alpha_r=alpha_r, q_linear=q_linear, target_ramp_s=ramp)  # validates
  return alpha_r, q_linear, ramp


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("model", type=pathlib.Path, help="run directory of mpvic_jax.explore")
  parser.add_argument("settings", nargs="+", type=setting, help="ALPHA_R,Q_LINEAR,RAMP_S")
  parser.add_argument("--trials", type=int, default=10)
  args = parser.parse_args()
  ensemble, model_state, meta = explore.load_model(args.model)
  env_config = dataclasses.replace(meta["env_config"], num_envs=1, backend="auto")
  config = dataclasses.replace(evaluate.EvaluateConfig.default_for(jax.default_backend()),
                               trials=args.trials)
  envs, programs = {}, {}
  for alpha_r, q_linear, ramp in args.settings:
    if ramp not in envs:
      envs[ramp] = tasks.TaskEnv(tasks.TaskConfig(task="c", env=env_config, target_ramp_s=ramp))
    task_config = dataclasses.replace(envs[ramp].config, alpha_r=alpha_r, q_linear=q_linear)
    out, timing = evaluate.run_variant(ensemble, model_state, envs[ramp], config,
                                       jax.random.PRNGKey(config.seed), "c", progress=False,
                                       cost_params=task_config.cost_params(), programs=programs)
    summary = evaluate.summarise(out, task_config)
    print(json.dumps({"alpha_r": alpha_r, "q_linear": q_linear, "ramp_s": ramp,
                      **{k: summary[k] for k in KEYS}, "run_s": timing["run_s"]}), flush=True)


if __name__ == "__main__":
  main()
