"""K at rest under the CEM's two samplers (``CEMConfig.bound_handling``): 'truncate' (``CEMConfig``'s
and, since 2026-12-18, the task planner's default) vs 'cap' (PETS's), on task a with 3 s of rest
before the force, for the models given, with TS-inf rollouts (the task planner's until 2026-12-18;
the table in docs/tasks.md, "Why K stays up at rest").

For each model directory: K over the last second of rest (t in [2, 3) s), K under force, corr(K,
|f|), mean deviation and return (4 trials x 6 s, simulation preset, CPU-default particles), and
first the ideal-impedance model at exact rest (no force, no deviation, so only the α_R term
costs: what is left is the sampler's own floor).

  python experiments/bound_handling_at_rest.py runs/explore [more run directories]
"""

from __future__ import annotations

import dataclasses
import sys

import mpvic_jax  # noqa: F401  (XLA flags first)

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import tasks
from mpvic_jax.jobs import evaluate
from mpvic_jax.model import analytic
from mpvic_jax.planning import cem, mpc
from mpvic_jax.data import rundir
from mpvic_jax.jobs import report

HANDLINGS = ("truncate", "cap")


def ideal_model_floor(handling: str, steps: int = 30) -> float:
  """Mean K (N/m) over the last 10 of ``steps`` plans at exact rest with the ideal model."""
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(), mpc.tracking_cost, mpc.PlannerConfig(
      cem=cem.CEMConfig.simulation(bound_handling=handling), particles=1, propagation="mean"))
  zeros = jnp.zeros((steps, 3))
  out = jax.jit(lambda k: planner.closed_loop(None, analytic.ideal_impedance_step, jnp.zeros(6),
                                              zeros, zeros, mpc.TrackingCostParams(), k))(
      jax.random.PRNGKey(0))
  return float(np.asarray(out["stiffness"])[-10:].mean())


def task_a_at_rest(model_dir: str, handling: str) -> dict:
  ensemble, model_state, meta = rundir.load_model(model_dir)
  env_config = dataclasses.replace(meta["env_config"], num_envs=1, backend="auto")
  task_config = tasks.TaskConfig(task="a", duration=6.0, rest_s=3.0, env=env_config)
  config = evaluate.EvaluateConfig(trials=4, duration=6.0, bound_handling=handling,
                                   propagation="ts_inf")
  task_env = tasks.TaskEnv(task_config)
  planner = evaluate.make_planner(ensemble, task_env, config)
  out = jax.device_get(jax.jit(lambda m, k: tasks.run_mpvic(
      task_env, planner, m, task_config.cost_params(), config.trials, k))(
          model_state, jax.random.PRNGKey(0)))
  summary = report.summarise(out, task_config)
  stiffness = report.series(out, "stiffness")
  t = np.arange(len(stiffness)) * task_config.env.env_dt
  return {"k_last_rest_second": float(stiffness[(t >= 2.0) & (t < 3.0)].mean()),
          "k_under_force": summary["stiffness_under_force_mean"],
          "corr_k_abs_force": summary["corr_stiffness_abs_force"],
          "deviation_mean_cm": 100 * summary["deviation_mean_m"],
          "return_mean": summary["return_mean"]}


def main(model_dirs: list[str]) -> None:
  for handling in HANDLINGS:
    print(f"ideal model at exact rest, {handling:8s}: K {ideal_model_floor(handling):.0f} N/m",
          flush=True)
  for model_dir in model_dirs:
    for handling in HANDLINGS:
      row = task_a_at_rest(model_dir, handling)
      print(f"{model_dir} {handling:8s}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items()),
            flush=True)


if __name__ == "__main__":
  main(sys.argv[1:])
