"""The shared Panda task: a brax ``Env`` over one VIC-controlled Panda (see ``mpvic_jax.tasks``).

``TaskEnv(config)`` builds the class registered for ``config.task`` (``register``, ``CLASSES``):
each task is a subclass with its ``TaskSpec`` and the hooks where it differs from the base,
``force`` (an applied force schedule), ``target`` (a moving target), ``_after_step`` (objects
that appear) and ``_success`` (its success measures).
"""

from __future__ import annotations

import math
from typing import ClassVar

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State  # pylint: disable=wrong-import-order

from mpvic_jax.planning import mpc

# The simulation before brax: sim.physics imports MJX without its missing-Warp messages.
from mpvic_jax.sim.env import EnvState, ImpedanceEnv
from mpvic_jax.tasks.config import OBSERVATION_SIZE, SPECS, TaskConfig, TaskSpec

# task name -> its TaskEnv subclass (``register``)
CLASSES: dict[str, type] = {}


def register(cls: type) -> type:
  """Adds a ``TaskEnv`` subclass (its ``spec`` names it) to ``CLASSES`` and its spec to
  ``config.SPECS``, so ``TaskConfig(task=name)``, ``TaskEnv`` and the CLIs' ``--task`` know it;
  usable as a class decorator."""
  if not (isinstance(cls, type) and issubclass(cls, TaskEnv) and isinstance(cls.spec, TaskSpec)):
    raise ValueError(f"{cls!r} must be a TaskEnv subclass with a TaskSpec as its spec")
  SPECS[cls.spec.name] = cls.spec
  CLASSES[cls.spec.name] = cls
  return cls


class TaskEnv(Env):
  """A task as a brax ``Env`` over one VIC-controlled Panda (see the module doc);
  ``TaskEnv(config)`` is the instance of ``CLASSES[config.task]``."""
  spec: ClassVar[TaskSpec | None] = None

  def __new__(cls, config: TaskConfig | None = None):
    if cls is TaskEnv:
      cls = CLASSES[(config or TaskConfig()).task]
    return super().__new__(cls)

  @classmethod
  def default_config(cls, **overrides) -> TaskConfig:
    """The task's ``TaskConfig`` with its defaults (and ``overrides``)."""
    return TaskConfig(task=cls.spec.name, **overrides)

  def __init__(self, config: TaskConfig | None = None):
    config = self.default_config() if config is None else config
    if config.task != self.spec.name:
      raise ValueError(f"{type(self).__name__} is task {self.spec.name!r}, not "
                       f"task={config.task!r}")
    self.config = config
    self.robot = ImpedanceEnv(config.robot_config())
    ec = self.robot.config
    self._k_lo = jnp.full(3, ec.stiffness_min, jnp.float32)
    self._k_hi = jnp.full(3, ec.stiffness_max, jnp.float32)
    fixed = config.fixed_stiffness or (None,) * 3
    self._fixed_mask = jnp.asarray([v is not None for v in fixed])
    self._fixed_value = jnp.asarray([0.0 if v is None else v for v in fixed], jnp.float32)

  # --- brax Env API -------------------------------------------------------------------------------
  @property
  def observation_size(self) -> int:
    return OBSERVATION_SIZE

  @property
  def action_size(self) -> int:
    return 3

  @property
  def backend(self) -> str:
    return self.robot.backend

  def reset(self, rng: jax.Array) -> State:
    """A robot at rest at home; the trial's random schedule parameters drawn from ``rng``."""
    k_robot, k_phase, k_noise, k_drop = jax.random.split(rng, 4)
    robot_state = self.robot.reset(k_robot)
    spec = self.spec
    lo, hi = self.config.drop_range
    spots = jnp.asarray(spec.drop_spots or ((0.0, 0.0),) * 4, jnp.float32)
    n = len(spots)
    info = {"t": jnp.zeros((), jnp.int32),
            "cost_params": jax.tree.map(lambda v: jnp.asarray(v, jnp.float32),
                                        self.config.cost_params()),  # see with_cost_params
            "phase": (jax.random.uniform(k_phase, (3,), maxval=2 * math.pi)
                      if self.config.random_phase else jnp.zeros(3)),
            "noise_key": k_noise,
            "drop_offset": jnp.concatenate([
                spots + jax.random.uniform(k_drop, (n, 2), minval=-0.01, maxval=0.01),
                jax.random.uniform(jax.random.fold_in(k_drop, 1), (n, 1), minval=lo,
                                   maxval=hi)], axis=1)}
    robot_state = robot_state.replace(force=self.force(info), target=self.target(info))
    if spec.mass_bodies:  # a stream of its own: the other tasks draw what they drew before
      lo, hi = self.config.object_mass
      robot_state = robot_state.replace(body_mass=jax.random.uniform(
          jax.random.fold_in(rng, 5), (len(spec.mass_bodies),), minval=lo, maxval=hi))
    zero = jnp.zeros((), jnp.float32)
    obs = self._obs(robot_state)
    return State(pipeline_state=robot_state, obs=obs, reward=zero, done=zero,
                 metrics=self._metrics(obs, jnp.zeros(3), robot_state), info=info)

  def step(self, state: State, action: jax.Array) -> State:
    """One 10 Hz step with stiffness ``action_to_stiffness(action)``."""
    return self.step_stiffness(state, self.action_to_stiffness(action))

  # --- the same step in physical units ------------------------------------------------------
  def step_stiffness(self, state: State, stiffness: jax.Array) -> State:
    """One 10 Hz step with stiffness (3,) N/m (clipped to the bounds; the task's fixed axes
    held at their value)."""
    before: EnvState = state.pipeline_state
    stiffness = jnp.where(self._fixed_mask, self._fixed_value, stiffness)
    after, transition = self.robot.step(before, stiffness)
    info = {**state.info, "t": state.info["t"] + 1}
    after = self._after_step(after.replace(force=self.force(info), target=self.target(info)),
                             info)
    step = mpc.StepInfo(transition.obs, transition.next_obs, transition.stiffness,
                        transition.force, transition.target, None, jnp.zeros((), jnp.int32))
    reward = -mpc.tracking_cost(state.info["cost_params"], step)
    done = (info["t"] >= self.config.steps).astype(jnp.float32)
    obs = self._obs(after, contact=transition.force - before.force)
    # Keep every metric already there (brax's wrappers add their own to the reset state).
    metrics = {**state.metrics, **self._metrics(obs, transition.stiffness, after),
               "diverged": (~transition.valid).astype(jnp.float32)}
    return State(pipeline_state=after, obs=obs, reward=reward, done=done,
                 metrics=metrics, info=info)

  # --- where the tasks differ ---------------------------------------------------------------------
  def force(self, info: dict) -> jax.Array:
    """(3,) N, the applied external force during step ``info['t']`` (none here: the contact
    tasks' forces come from their contacts)."""
    return jnp.zeros(3)

  def target(self, info: dict) -> jax.Array:
    """(3,) m relative to home, the VIC target during step ``info['t']``
    (``TaskConfig.target_at``)."""
    return self.config.target_at(info["t"] * self.robot.config.env_dt)

  def _after_step(self, robot_state: EnvState, info: dict) -> EnvState:
    """The robot state after step ``info['t']``'s physics, changed by the task's schedule."""
    return robot_state

  def _success(self, qpos: jax.Array) -> dict[str, jax.Array]:
    """The task's success measures from the scene's qpos (nq,)."""
    return {}

  def action_to_stiffness(self, action: jax.Array) -> jax.Array:
    """[-1, 1]^3 -> [K_min, K_max]^3 N/m (clipped)."""
    unit = (jnp.clip(action, -1.0, 1.0) + 1.0) / 2.0
    return self._k_lo + unit * (self._k_hi - self._k_lo)

  def stiffness_to_action(self, stiffness: jax.Array) -> jax.Array:
    """Inverse of ``action_to_stiffness`` on the bounds."""
    return 2.0 * (stiffness - self._k_lo) / (self._k_hi - self._k_lo) - 1.0

  # --- helpers -------------------------------------------------------------------------------
  def _obs(self, robot_state: EnvState, contact: jax.Array | None = None) -> jax.Array:
    """[s, f, s_r]: f is the applied force of the next step plus, where the task senses
    contacts, ``contact`` (3,) N (the last step's mean estimate; zero without sensing) or, if
    None, the wrist force estimated now."""
    if contact is None:
      sensed = self.robot.sensed_force(robot_state.arm, robot_state.force)
    else:
      sensed = robot_state.force + contact
    return jnp.concatenate([robot_state.obs, sensed, robot_state.target])

  def _metrics(self, obs: jax.Array, stiffness: jax.Array,
               robot_state: EnvState) -> dict[str, jax.Array]:
    """Per-step quantities (physical units) from an observation ``_obs``: deviation from the
    target, K, the force observed, and the task's success measures (``_success``)."""
    metrics = {f"dpos_{a}": obs[i] - obs[9 + i] for i, a in enumerate("xyz")}
    metrics.update({f"stiffness_{a}": stiffness[i] for i, a in enumerate("xyz")})
    metrics.update({f"force_{a}": obs[6 + i] for i, a in enumerate("xyz")})
    metrics["diverged"] = jnp.zeros((), jnp.float32)
    metrics.update(self._success(self.robot.physics.qpos(robot_state.physics)))
    return metrics
