"""K at rest under the CEM's two samplers (``CEMConfig.bound_handling``): 'truncate'
(``CEMConfig``'s and, since 2026-12-18, the task planner's default) vs 'cap' (PETS's).

1. The ideal-impedance model (``model.analytic``) as model and plant at exact rest (no force, no
   deviation, so only the α_R term costs and the optimum is K_min = 0: what is left is the
   sampler's own floor), simulation preset.
2. The same with the paper's real-robot preset (64 / 32 / 0.5 / 5 / 5, the ensemble mean) on task
   a's schedule at 5 Hz: the first second at rest, then a constant 10 N along x; per sampler, first
   plan's start (the middle of the bounds, or the stiffness the arm starts with, ``--start``:
   ``MPVICPlanner.init(stiffness)``) and α_R: the first plan's K, the mean K over the first second,
   K_x over the force's first 0.4 s and from its first second on, the deviation at the end.
3. For each model directory given: task a with 3 s of rest before the force (4 trials x 6 s,
   simulation preset, TS-inf rollouts: the task planner's until 2026-12-18; the table in
   docs/journal/tasks.md, "Why K stays up at rest"): K over the last second of rest, K under force,
   corr(K, |f|), mean deviation and return.

  python experiments/bound_handling_at_rest.py [RUN ...] [--start 300]

Prints lines and a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import tasks
from mpvic_jax.data import rundir
from mpvic_jax.jobs import evaluate, report
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.model import analytic
from mpvic_jax.planning import cem, mpc, presets

REST_STEPS = 5  # task a's rest_s = 1 s at 5 Hz


def ideal_closed_loop(cem_config: cem.CEMConfig, forces: np.ndarray, alpha_r: float = 0.1,
                      start: float | None = None) -> tuple[np.ndarray, np.ndarray]:
  """((T, 3) N/m, the stiffness deep MPVIC plans at each of T steps of the ideal plant under
  ``forces`` (T, 3) N, target home, its first plan from ``start`` N/m (None: the middle);
  (6,) the plant's state after the last step)."""
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem_config, propagation="mean"))
  plan = jax.jit(planner.plan)
  state = planner.init(None if start is None else jnp.full(3, start))
  obs, params, ks = jnp.zeros(6), mpc.TrackingCostParams(alpha_r=alpha_r), []
  for k, force in enumerate(jnp.asarray(forces, jnp.float32)):
    stiffness, state, _ = plan(None, state, obs, force, jnp.zeros(3), params,
                               jax.random.PRNGKey(k))
    obs = analytic.ideal_impedance_step(obs, stiffness, force, jnp.zeros(3))
    ks.append(np.asarray(stiffness))
  return np.stack(ks), np.asarray(obs)


def ideal_model_floor(handling: str, steps: int = 30) -> float:
  """Mean K (N/m) over the last 10 of ``steps`` plans at exact rest with the ideal model."""
  ks, _ = ideal_closed_loop(cem.CEMConfig.simulation(bound_handling=handling),
                            np.zeros((steps, 3)))
  return float(ks[-10:].mean())


def robot_preset_row(handling: str, start: float | None, alpha_r: float,
                     steps: int = 25) -> dict:
  forces = np.zeros((steps, 3))
  forces[REST_STEPS:, 0] = 10.0
  ks, obs = ideal_closed_loop(cem.CEMConfig.real_robot(bound_handling=handling), forces,
                              alpha_r, start)
  return {"bound_handling": handling, "start": "middle" if start is None else f"{start:g} N/m",
          "alpha_r": alpha_r, "k_first": float(ks[0].mean()),
          "k_rest": float(ks[:REST_STEPS].mean()),
          "k_x_onset": float(ks[REST_STEPS:REST_STEPS + 2, 0].mean()),
          "k_x_force": float(ks[2 * REST_STEPS:, 0].mean()),
          "deviation_mm": float(1e3 * abs(obs[0]))}

def task_a_at_rest(model_dir: str, handling: str) -> dict:
  ensemble, model_state, meta = rundir.load_model(model_dir)
  env_config = meta["env_config"].with_backend("auto", num_envs=1)
  task_config = tasks.TaskConfig(task="a", duration=6.0, rest_s=3.0, env=env_config)
  config = evaluate.EvaluateConfig(trials=4, duration=6.0, planner=presets.PlannerSettings(
      bound_handling=handling, propagation="ts_inf"))
  task_env = tasks.make(task_config)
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


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("runs", nargs="*", help="model run directories for part 3")
  p.add_argument("--start", type=float, default=300.0,
                 help="N/m, the arm's starting stiffness in part 2")
  args = p.parse_args()
  floors = {h: ideal_model_floor(h) for h in cem.BOUND_HANDLING}
  for handling, k in floors.items():
    print(f"ideal model at exact rest, simulation preset, {handling:8s}: K {k:.0f} N/m", flush=True)
  rows = [robot_preset_row(h, s, a) for h in cem.BOUND_HANDLING for s in (None, args.start)
          for a in (0.1, 0.01)]
  print("ideal model, real-robot preset, task a's schedule at 5 Hz:")
  print_table(rows, [("bound_handling", "sampler", "s"), ("start", "first plan from", "s"),
                     ("alpha_r", "α_R", "g"), ("k_first", "K first plan", ".0f"),
                     ("k_rest", "K first second", ".0f"),
                     ("k_x_onset", "K_x first 0.4 s of 10 N", ".0f"),
                     ("k_x_force", "K_x from 1 s of 10 N on", ".0f"),
                     ("deviation_mm", "deviation mm", ".2f")])
  models = []
  for model_dir in args.runs:
    for handling in cem.BOUND_HANDLING:
      row = task_a_at_rest(model_dir, handling)
      models.append({"run": model_dir, "bound_handling": handling, **row})
      print(f"{model_dir} {handling:8s}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items()),
            flush=True)
  print(json.dumps({"experiment": "bound_handling_at_rest", **device_info(),
                    "ideal_floor_simulation_preset": floors, "ideal_real_robot_preset": rows,
                    "models": models}))


if __name__ == "__main__":
  main()
