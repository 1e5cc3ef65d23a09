"""PETS (Chua et al. 2018) as the paper compares it: the same PE model and CEM planner as deep
MPVIC, but the model learns from episodes of the task itself with the task's cost: a first round
under uniformly random stiffness, then rounds of (fit -> deep-MPVIC episodes with the current
model), every transition kept.

``train_pets(..., checkpoint_dir=D)`` saves the model, its optimiser state and every transition
after each round (``data.checkpoint.Checkpointer``) and, called again with the same ``D`` and
settings, continues after the last complete round: the result equals an uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from typing import Callable

import jax
import jax.numpy as jnp

from mpvic_jax import tasks
from mpvic_jax._checks import as_config, require_nonnegative_int, require_positive_int
from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.data import rundir
from mpvic_jax.data.checkpoint import Checkpointer
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.planning.presets import PlannerSettings, tracking_planner
from mpvic_jax.sim.env import Transition

# PETS's planner: the paper's TS-inf at P = 20 (deep MPVIC's tasks plan with the ensemble's mean).
PETS_PLANNER = PlannerSettings(particles=20, propagation="ts_inf")


@dataclasses.dataclass(frozen=True)
class PETSConfig:
  """PETS settings (validated on construction).

  Attributes:
    iterations: rounds; round 0 runs uniformly random stiffness, each later one deep MPVIC with
      the model fitted on everything so far.
    trials: episodes per round (run at once, vmapped).
    ensemble: the PE model (the paper: the same as deep MPVIC's).
    planner: the task planner with TS-inf (PETS's propagation, which it must keep) at the
      paper's P = 20 (``PETS_PLANNER``); the rest as deep MPVIC's.
    seed: the one seed.
  """
  iterations: int = 10
  trials: int = 10
  ensemble: EnsembleConfig = EnsembleConfig()
  planner: PlannerSettings = PETS_PLANNER
  seed: int = 0

  def __post_init__(self):
    for name in ("iterations", "trials"):
      require_positive_int(name, getattr(self, name))
    object.__setattr__(self, "planner", as_config("planner", self.planner, PlannerSettings))
    if self.planner.propagation != "ts_inf":
      raise ValueError(f"planner.propagation={self.planner.propagation!r}: PETS plans with "
                       f"'ts_inf'")
    object.__setattr__(self, "ensemble", as_config("ensemble", self.ensemble, EnsembleConfig))
    require_nonnegative_int("seed", self.seed)


def episode_transitions(task_env: tasks.TaskEnv, out: dict, key: jax.Array,
                        trials: int) -> Transition:
  """The model transitions (steps, trials) of episodes run by ``tasks.run_policy`` /
  ``tasks.run_mpvic`` with ``key`` (``tasks.transitions`` from the same trials' resets)."""
  starts = jax.vmap(task_env.reset)(jax.random.split(jax.random.split(key)[0], trials)).obs
  return tasks.transitions(starts, out)


def train_pets(task_config: tasks.TaskConfig, config: PETSConfig = PETSConfig(),
               progress_fn: Callable[[dict], None] = lambda row: None,
               checkpoint_dir: str | os.PathLike | None = None):
  """PETS on one task. Returns (ensemble, model state, planner, history rows): each row holds the
  round, its mean episode return, the transitions kept so far, the fit's epochs and the round's
  wall time (s). With ``checkpoint_dir`` every round is checkpointed and a later call with the
  same directory and settings continues after the last complete one (``progress_fn`` is called
  only for the rounds it runs); other settings raise ``ValueError``."""
  first = config.trials * task_config.steps
  training = first - config.ensemble.holdout_size(first)
  if training < config.ensemble.batch_size:
    raise ValueError(f"trials={config.trials} x {task_config.steps} steps give the first fit "
                     f"{training} training transitions, fewer than the ensemble's batch_size="
                     f"{config.ensemble.batch_size}: raise trials")
  task_env = tasks.make(task_config)
  ensemble = ProbabilisticEnsemble(config.ensemble)
  planner = tracking_planner(ensemble, task_env.robot.config, config.planner,
                             task_config.fixed_stiffness)
  cost_params = task_config.cost_params()
  trials = config.trials
  random_policy = lambda obs, key: jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0)
  run_random = jax.jit(lambda k: tasks.run_policy(task_env, random_policy, trials, k))
  run_planned = jax.jit(lambda m, k: tasks.run_mpvic(task_env, planner, m, cost_params, trials, k,
                                                    config.planner.start_stiffness))
  buf = buffer_lib.create(config.iterations * trials * task_config.steps)
  append = jax.jit(lambda b, out, k: buffer_lib.append(
      b, episode_transitions(task_env, out, k, trials)))
  root = jax.random.PRNGKey(config.seed)
  model_state = ensemble.init(jax.random.fold_in(root, 0))
  history, ckpt = [], None
  settings = {"pets": dataclasses.asdict(config), "task": dataclasses.asdict(task_config)}
  if checkpoint_dir is not None:
    # Checked before any array is read: shapes may differ.
    rundir.check_out(checkpoint_dir, "pets", settings, True, rundir.SETTINGS_FILE,
                     "checkpoint_dir")
    ckpt = Checkpointer(checkpoint_dir, max_to_keep=2)
    rundir.write_settings(pathlib.Path(checkpoint_dir) / rundir.SETTINGS_FILE, settings)
    if ckpt.latest_step() is not None:
      (model_state, buf), saved = ckpt.restore((model_state, buf))
      history = saved["history"]
  for it in range(len(history), config.iterations):
    start = time.perf_counter()
    key = jax.random.fold_in(root, it + 1)
    out = run_random(key) if it == 0 else run_planned(model_state, key)
    buf = append(buf, out, key)
    model_state, fit = ensemble.fit(model_state, buffer_lib.to_dataset(buf),
                                    jax.random.fold_in(key, 7), capacity=buf.obs.shape[0])
    row = {"iteration": it, "return_mean": float(jnp.mean(jnp.sum(out["reward"], axis=0))),
           "transitions": int(buf.size), "rejected": int(buf.rejected), "epochs": fit["epochs"],
           "wall_s": time.perf_counter() - start}
    history.append(row)
    if ckpt is not None:
      ckpt.save(it, (model_state, buf), {"history": history})
    progress_fn(row)
  if ckpt is not None:
    ckpt.close()
  return ensemble, model_state, planner, history
