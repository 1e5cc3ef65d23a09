"""Baselines on the same task envs as deep MPVIC: brax's own SAC (model-free RL) and PETS.

``train_sac(task_config, sac_config)`` trains ``brax.training.agents.sac`` on a ``tasks.TaskEnv``
(action = stiffness in [-1, 1]^3, mapped onto the same bounds MPVIC uses; reward = minus the task's
eq. (7) cost) and returns an inference function; ``run_policy`` then runs it on the identical
trials ``tasks.run_mpvic`` runs (same reset keys), returning the same per-step arrays, so
``evaluate.summarise`` and its figures serve both.

``train_pets(task_config, pets_config)`` is PETS (Chua et al. 2018) as the paper compares it: the
same PE model and CEM planner as deep MPVIC, but the model learns from episodes of the task
itself with the task's cost: a first round under uniformly random stiffness, then rounds of
(fit -> deep-MPVIC episodes with the current model), every transition kept.

Checkpoints: ``train_sac(..., checkpoint_dir=D)`` has brax save the policy (and observation
normaliser) in ``D/<step>`` at every evaluation (brax's own orbax checkpoints); ``load_sac_policy(D)``
reads the latest back. brax's checkpoints hold no Q networks, optimiser states or replay buffer,
so an interrupted SAC run cannot continue where it stopped: callers restart it (same seed, same
result). ``train_pets(..., checkpoint_dir=D)`` saves the model, its optimiser state and every
transition after each round (``checkpoint.Checkpointer``) and, called again with the same ``D``
and settings, continues after the last complete round: the result equals an uninterrupted run's.

brax 0.14.2 (the newest) still calls ``jax.device_put_replicated``, which JAX removed;
``_install_jax_compat`` puts back an equivalent (replicate along a new leading device axis) before
brax is used.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Callable

import jax
import jax.numpy as jnp

from mpvic_jax import buffer as buffer_lib
from mpvic_jax import cem, evaluate, tasks
from mpvic_jax._checks import (changed_saved_settings, require_float, require_nonnegative_int,
                               require_positive_int)
from mpvic_jax.checkpoint import Checkpointer, CheckpointError
from mpvic_jax.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.env import Transition
from mpvic_jax.explore import check_cem_preset


def _install_jax_compat() -> None:
  try:
    jax.device_put_replicated  # noqa: B018  (probe only)
  except AttributeError:
    def device_put_replicated(x, devices):
      # A leading axis of one copy per device: brax feeds these to pmap, which splits it.
      return jax.tree.map(lambda a: jnp.broadcast_to(a, (len(devices),) + jnp.shape(a)), x)
    jax.device_put_replicated = device_put_replicated


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """brax SAC settings (validated on construction); names as ``brax...sac.train``'s arguments.

  Attributes:
    num_timesteps: env steps of training (the paper: 500 000 per task).
    num_envs: parallel training envs.
    batch_size: SGD minibatch.
    min_replay_size, max_replay_size: replay buffer fill before learning, and capacity.
    learning_rate: Adam step size.
    discounting: γ.
    reward_scaling: multiplies the reward.
    grad_updates_per_step: SGD steps per env step of all envs.
    num_evals: evaluations during training (progress points).
    num_eval_envs: envs per evaluation.
    seed: the one seed.
  """
  num_timesteps: int = 500_000
  num_envs: int = 64
  batch_size: int = 256
  min_replay_size: int = 1_000
  max_replay_size: int = 1_000_000
  learning_rate: float = 3e-4
  discounting: float = 0.97
  reward_scaling: float = 1.0
  grad_updates_per_step: int = 1
  num_evals: int = 10
  num_eval_envs: int = 16
  seed: int = 0

  def __post_init__(self):
    for name in ("num_timesteps", "num_envs", "batch_size", "min_replay_size", "max_replay_size",
                 "grad_updates_per_step", "num_evals", "num_eval_envs"):
      require_positive_int(name, getattr(self, name))
    if self.min_replay_size > self.max_replay_size:
      raise ValueError(f"min_replay_size={self.min_replay_size} must be <= "
                       f"max_replay_size={self.max_replay_size}")
    require_float("learning_rate", self.learning_rate, 0.0, low_open=True)
    require_float("discounting", self.discounting, 0.0, 1.0)
    require_float("reward_scaling", self.reward_scaling, 0.0, low_open=True)
    require_nonnegative_int("seed", self.seed)


def train_sac(task_config: tasks.TaskConfig, config: SACConfig = SACConfig(),
              progress_fn: Callable[[int, dict], None] = lambda step, metrics: None,
              checkpoint_dir: str | os.PathLike | None = None):
  """Trains brax's SAC on the task. Returns (policy, params, metrics): ``policy(obs (..., 12),
  key) -> action (..., 3)`` in [-1, 1] (deterministic: the tanh of the mean), brax's params and
  its last metrics. ``progress_fn(step, metrics)`` is called at each evaluation; with
  ``checkpoint_dir`` brax saves the policy there at each evaluation (``load_sac_policy``)."""
  _install_jax_compat()
  from brax.training.agents.sac import train as sac_train  # pylint: disable=import-outside-toplevel
  env = tasks.TaskEnv(task_config)
  make_policy, params, metrics = sac_train.train(
      environment=env, num_timesteps=config.num_timesteps, episode_length=task_config.steps,
      num_envs=config.num_envs, num_eval_envs=config.num_eval_envs,
      batch_size=config.batch_size, min_replay_size=config.min_replay_size,
      max_replay_size=config.max_replay_size, learning_rate=config.learning_rate,
      discounting=config.discounting, reward_scaling=config.reward_scaling,
      grad_updates_per_step=config.grad_updates_per_step, num_evals=config.num_evals,
      seed=config.seed, deterministic_eval=True, progress_fn=progress_fn,
      checkpoint_logdir=None if checkpoint_dir is None else str(pathlib.Path(checkpoint_dir).absolute()))
  inference = make_policy(params, deterministic=True)
  return (lambda obs, key: inference(obs, key)[0]), params, metrics


def load_sac_policy(checkpoint_dir: str | os.PathLike):
  """The deterministic policy ``policy(obs, key) -> action`` of the latest SAC checkpoint that
  ``train_sac(..., checkpoint_dir)`` wrote (brax's ``load_policy``). Raises ``CheckpointError``
  when there is none or it cannot be read."""
  _install_jax_compat()
  from brax.training.agents.sac import checkpoint as sac_checkpoint  # pylint: disable=import-outside-toplevel
  directory = pathlib.Path(checkpoint_dir)
  steps = sorted(p for p in directory.iterdir() if p.name.isdigit()) if directory.is_dir() else []
  if not steps:
    raise CheckpointError(f"no SAC checkpoint in {directory}")
  try:
    inference = sac_checkpoint.load_policy(steps[-1].absolute(), deterministic=True)
  except Exception as err:  # orbax/tensorstore raise many types for damaged files
    raise CheckpointError(f"SAC checkpoint {steps[-1]} is unreadable "
                          f"({type(err).__name__}: {str(err)[:300]})") from err
  return lambda obs, key: inference(obs, key)[0]


def run_policy(task_env: tasks.TaskEnv, policy, trials: int, key: jax.Array) -> dict[str, jax.Array]:
  """A policy ``policy(obs, key) -> action`` on ``trials`` episodes, the same trials as
  ``tasks.run_mpvic(..., trials, key)`` (same reset keys). Returns its dict of (steps, trials,
  ...) arrays (``nonfinite_costs`` is 0: no plan)."""
  require_positive_int("trials", trials)
  k_reset, k_act = jax.random.split(key)

  def episode(reset_key, act_key):
    def step(state, _):
      action = policy(state.obs, jax.random.fold_in(act_key, state.info["t"]))
      state = task_env.step(state, action)
      return state, tasks.step_record(task_env, state, jnp.zeros((), jnp.int32))
    return jax.lax.scan(step, task_env.reset(reset_key), None, length=task_env.config.steps)[1]

  out = jax.vmap(episode)(jax.random.split(k_reset, trials), jax.random.split(k_act, trials))
  return jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), out)


@dataclasses.dataclass(frozen=True)
class PETSConfig:
  """PETS settings (validated on construction).

  Attributes:
    iterations: rounds; round 0 runs uniformly random stiffness, each later one deep MPVIC with
      the model fitted on everything so far.
    trials: episodes per round (run at once, vmapped).
    ensemble: the PE model (the paper: the same as deep MPVIC's).
    cem_preset: 'simulation' or 'real_robot'.
    particles: TS-inf particles.
    bound_handling: the CEM sampler at the stiffness bounds (``cem.BOUND_HANDLING``; default the
      task planner's, ``evaluate.TASK_BOUND_HANDLING``). PETS always plans with TS-inf.
    seed: the one seed.
  """
  iterations: int = 10
  trials: int = 10
  ensemble: EnsembleConfig = EnsembleConfig()
  cem_preset: str = "simulation"
  particles: int = 20
  bound_handling: str = evaluate.TASK_BOUND_HANDLING
  seed: int = 0

  def __post_init__(self):
    for name in ("iterations", "trials", "particles"):
      require_positive_int(name, getattr(self, name))
    check_cem_preset(self.cem_preset)
    cem.check_bound_handling(self.bound_handling)
    if not isinstance(self.ensemble, EnsembleConfig):
      raise ValueError(f"ensemble={self.ensemble!r} must be an EnsembleConfig")
    require_nonnegative_int("seed", self.seed)


def episode_transitions(task_env: tasks.TaskEnv, out: dict, key: jax.Array,
                        trials: int) -> Transition:
  """The model transitions (steps, trials) of episodes run by ``run_policy`` / ``run_mpvic``
  with ``key``: (s, K, f, s_r) before each step, s after it; a diverged step is invalid."""
  starts = jax.vmap(task_env.reset)(jax.random.split(jax.random.split(key)[0], trials)).obs
  after = out["obs"]
  before = jnp.concatenate([starts[None], after[:-1]], axis=0)
  stiffness = jnp.stack([out[f"stiffness_{a}"] for a in "xyz"], axis=-1)
  return Transition(obs=before[..., :6], stiffness=stiffness, force=before[..., 6:9],
                    target=before[..., 9:12], next_obs=after[..., :6],
                    valid=out["diverged"] == 0, saturation=jnp.zeros(out["diverged"].shape))


def train_pets(task_config: tasks.TaskConfig, config: PETSConfig = PETSConfig(),
               progress_fn: Callable[[dict], None] = lambda row: None,
               checkpoint_dir: str | os.PathLike | None = None):
  """PETS on one task. Returns (ensemble, model state, planner, history rows): each row holds the
  round, its mean episode return, the transitions kept so far, the fit's epochs and the round's
  wall time (s). With ``checkpoint_dir`` every round is checkpointed and a later call with the
  same directory and settings continues after the last complete one (``progress_fn`` is called
  only for the rounds it runs); other settings raise ``ValueError``."""
  first = config.trials * task_config.steps
  training = first - math.ceil(config.ensemble.holdout_fraction * first)
  if training < config.ensemble.batch_size:
    raise ValueError(f"trials={config.trials} x {task_config.steps} steps give the first fit "
                     f"{training} training transitions, fewer than the ensemble's batch_size="
                     f"{config.ensemble.batch_size}: raise trials")
  task_env = tasks.TaskEnv(task_config)
  ensemble = ProbabilisticEnsemble(config.ensemble)
  planner = evaluate.tracking_planner(ensemble, task_env.robot.config, config.cem_preset,
                                      config.particles, task_config.fixed_stiffness,
                                      config.bound_handling, propagation="ts_inf")
  cost_params = task_config.cost_params()
  trials = config.trials
  random_policy = lambda obs, key: jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0)
  run_random = jax.jit(lambda k: run_policy(task_env, random_policy, trials, k))
  run_planned = jax.jit(lambda m, k: tasks.run_mpvic(task_env, planner, m, cost_params, trials, k))
  buf = buffer_lib.create(config.iterations * trials * task_config.steps)
  append = jax.jit(lambda b, out, k: buffer_lib.append(
      b, episode_transitions(task_env, out, k, trials)))
  root = jax.random.PRNGKey(config.seed)
  model_state = ensemble.init(jax.random.fold_in(root, 0))
  history, ckpt = [], None
  settings = {"pets": dataclasses.asdict(config), "task": dataclasses.asdict(task_config)}
  if checkpoint_dir is not None:
    settings_path = pathlib.Path(checkpoint_dir) / "settings.json"
    if settings_path.exists():  # checked before any array is read: shapes may differ
      # PETS runs saved before the sampler was a setting ran with 'truncate'.
      diff = changed_saved_settings(settings_path, settings, {"pets.bound_handling": "truncate"})
      if diff:
        raise ValueError(f"{checkpoint_dir} holds a PETS run with other settings {diff}; "
                         f"use another directory")
    ckpt = Checkpointer(checkpoint_dir, max_to_keep=2)
    settings_path.write_text(json.dumps(settings, indent=2, default=str))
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
