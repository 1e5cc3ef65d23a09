"""brax's own SAC (model-free RL) on a task env.

``train_sac(task_config, sac_config)`` trains ``brax.training.agents.sac`` on a ``tasks.TaskEnv``
(action = stiffness in [-1, 1]^3, mapped onto the same bounds MPVIC uses; reward = minus the task's
eq. (7) cost) and returns an inference function; ``tasks.run_policy`` then runs it on the
identical trials ``tasks.run_mpvic`` runs (same reset keys).

Checkpoints: ``train_sac(..., checkpoint_dir=D)`` has brax save the policy (and observation
normaliser) in ``D/<step>`` at every evaluation (brax's own orbax checkpoints);
``load_sac_policy(D)`` reads the latest back. brax's checkpoints hold no Q networks, optimiser
states or replay buffer, so an interrupted SAC run cannot continue where it stopped: callers restart
it (same seed, same result).

brax 0.14.2 (the newest) still calls ``jax.device_put_replicated``, which JAX removed;
``_install_jax_compat`` puts back an equivalent (replicate along a new leading device axis) before
brax is used.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp

from mpvic_jax import tasks
from mpvic_jax._checks import require_float, require_nonnegative_int, require_positive_int
from mpvic_jax.data.checkpoint import CheckpointError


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
  env = tasks.make(task_config)
  make_policy, params, metrics = sac_train.train(
      environment=env, num_timesteps=config.num_timesteps, episode_length=task_config.steps,
      num_envs=config.num_envs, num_eval_envs=config.num_eval_envs,
      batch_size=config.batch_size, min_replay_size=config.min_replay_size,
      max_replay_size=config.max_replay_size, learning_rate=config.learning_rate,
      discounting=config.discounting, reward_scaling=config.reward_scaling,
      grad_updates_per_step=config.grad_updates_per_step, num_evals=config.num_evals,
      seed=config.seed, deterministic_eval=True, progress_fn=progress_fn,
      checkpoint_logdir=(None if checkpoint_dir is None
                         else str(pathlib.Path(checkpoint_dir).absolute())))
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
