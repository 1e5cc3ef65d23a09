"""The held-out sets of the main job and the model's error on them.

Held-out sets (never trained on, seeded apart from exploration; ``HELDOUT_SETS``): ``free_space``
(the excitation under random K), ``task_a`` (home target, sinusoidal force of amplitude 10 N plus
U[-5, 5] N noise, random K) and ``task_c`` (task c's push of a cube of random mass, random K_x,
K_y, K_z held at 1000; the force is the wrist estimate the planner sees there).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import tasks
from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.model.dataset import dataset_from_fields, leading_rows_mean
from mpvic_jax.model.ensemble import total_variance
from mpvic_jax.sim.env import EnvConfig, ImpedanceEnv

if TYPE_CHECKING:
  from mpvic_jax.jobs.explore import ExploreConfig

HELDOUT_SETS = ("free_space", "task_a", "task_c")


def set_names(env_config: EnvConfig) -> tuple[str, ...]:
  """The held-out sets of a run: task c's scene is laid out around the Panda's home, so a prior
  of another arm (a robot prior) has the free-space and task-a sets only."""
  return HELDOUT_SETS if env_config.arm.name == "panda" else HELDOUT_SETS[:2]


def heldout_sets(config: ExploreConfig) -> dict[str, dict[str, np.ndarray]]:
  """The held-out transitions (valid only), seeded apart from exploration, under uniformly random
  stiffness: ``free_space`` (the excitation of model learning), ``task_a`` (task a's schedule,
  ``tasks.make``, with a random phase per robot and axis and force from the first step) and
  ``task_c`` (task c pushing from the first step, its 1 s path shortened to fit the set). Each:
  dict of (n, dim) arrays of FIELDS and ``prev_stiffness``.

  Always simulated by MuJoCo's C engine (``backend='c'``), whatever the run's backend: the
  reference physics in float64, so a seed gives the same held-out sets on every machine, and on
  a GPU this avoids compiling three more MJX programs for a few thousand steps."""
  n, steps = config.heldout_envs, config.heldout_steps
  key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1_000_003)
  k_free, k_task, k_kfree, k_ktask = jax.random.split(key, 4)
  ec = config.env.with_backend("c")
  stiffness = lambda k: jax.random.uniform(k, (steps, n, 3), minval=ec.stiffness_min,
                                           maxval=ec.stiffness_max)
  free_env = ImpedanceEnv(dataclasses.replace(ec, num_envs=n))
  _, free = jax.jit(free_env.rollout)(free_env.reset_batch(k_free), stiffness(k_kfree))
  out = {"free_space": {f: np.asarray(getattr(free, f))
                        for f in (*buffer_lib.ALL_FIELDS, "valid")}}
  duration, robot = steps * ec.env_dt, dataclasses.replace(ec, num_envs=1)
  out["task_a"] = task_transitions(
      tasks.TaskConfig(task="a", duration=duration, rest_s=0.0, random_phase=True, env=robot),
      k_task, stiffness(k_ktask))
  if "task_c" in set_names(config.env):
    k_push, k_kpush = jax.random.split(jax.random.fold_in(key, 3))
    out["task_c"] = task_transitions(
        tasks.TaskConfig(task="c", duration=duration, rest_s=0.0,
                         target_ramp_s=min(1.0, duration), env=robot),
        k_push, stiffness(k_kpush))
  result = {}
  for name, arrays in out.items():
    valid = np.asarray(arrays["valid"]).reshape(-1)
    result[name] = {f: np.asarray(arrays[f]).reshape(valid.size, -1)[valid]
                    for f in buffer_lib.ALL_FIELDS}
  return result


def task_transitions(task_config: tasks.TaskConfig, key: jax.Array,
                     stiffness: jax.Array) -> dict[str, jax.Array]:
  """(steps, n, ...) transitions of n task episodes under ``stiffness`` (steps, n, 3) N/m (the
  stiffness recorded is the one applied: the task may hold an axis)."""
  task = tasks.make(task_config)
  run = jax.jit(lambda ks, keys: tasks.transitions(*tasks.run_stiffness(task, ks, keys)))
  return run(stiffness, jax.random.split(key, stiffness.shape[1]))._asdict()


def score(predict, model_state, data: dict[str, np.ndarray], rows: int | None = None) -> dict:
  """Held-out error of ``predict`` (a jitted ``ProbabilisticEnsemble.predict``) in physical
  units: MSE of the ensemble-mean Δs (position m², velocity
  (m/s)²) and the mean Gaussian NLL (nats per transition) of the moment-matched mixture. The
  n transitions are padded to ``rows`` (default n; the padding is not scored), so sets of
  different sizes can share one compiled program. A model of 18 inputs
  (``EnsembleState.takes_prev_stiffness``) reads K_prev from ``data``'s prev_stiffness."""
  ds = dataset_from_fields(data, model_state.takes_prev_stiffness, xp=np)
  n = len(ds.inputs)
  rows = n if rows is None else rows
  if rows < n:
    raise ValueError(f"rows={rows} is smaller than the {n} transitions given")
  pad = lambda a: np.pad(a, ((0, rows - n), (0, 0)))
  scores = _masked_scores(predict, model_state, pad(ds.inputs), pad(ds.targets), n)
  return {name: float(value) for name, value in jax.device_get(scores).items()}


@functools.partial(jax.jit, static_argnums=0)
def _masked_scores(predict, model_state, inputs, targets, n):
  """``score``'s statistics over the first n rows (one jit)."""
  mean, var = predict(model_state, inputs)
  mu, total = jnp.mean(mean, axis=0), total_variance(mean, var)
  err = (mu - targets) ** 2
  nll = jnp.sum(0.5 * (err / total + jnp.log(2 * jnp.pi * total)), axis=-1)
  return {"mse_pos": leading_rows_mean(err[:, :3], n, None),
          "mse_vel": leading_rows_mean(err[:, 3:], n, None),
          "nll": leading_rows_mean(nll, n, None)}


def score_sets(predict, model_state, heldout: dict[str, dict[str, np.ndarray]]) -> dict:
  """``score`` on every held-out set: {"<set>_<metric>": value} (e.g. ``free_space_mse_pos``);
  all sets padded to the largest, one compiled program."""
  rows = max(len(data["obs"]) for data in heldout.values())
  return {f"{name}_{metric}": value for name, data in heldout.items()
          for metric, value in score(predict, model_state, data, rows).items()}
