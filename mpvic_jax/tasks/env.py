"""The shared Panda task: a brax ``Env`` over one VIC-controlled Panda (see ``mpvic_jax.tasks``).

``make(config)`` builds the class registered for ``config.task`` (``register``, ``CLASSES``):
each task is a subclass with its ``TaskSpec`` and the hooks where it differs from the base:
``draw`` (its random draws at reset), ``force`` (an applied force schedule), ``target`` (a
moving target), ``after_step`` (objects that appear) and ``success`` (its success measures).
The hooks see the episode's ``TaskInfo`` (``State.info["task"]``; the rest of ``State.info``
is brax's, whose training wrappers add their own entries).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import flax.struct
import jax
import jax.numpy as jnp
from brax.envs.base import Env, State  # pylint: disable=wrong-import-order

from mpvic_jax.planning import mpc

# The simulation before brax: sim.physics imports MJX without its missing-Warp messages.
from mpvic_jax.sim.env import EnvState, ImpedanceEnv
from mpvic_jax.tasks.config import OBSERVATION_SIZE, SPECS, TaskConfig, TaskSpec

# task name -> its TaskEnv subclass (``register``)
CLASSES: dict[str, type] = {}


@flax.struct.dataclass
class TaskInfo:
  """What a task carries through an episode (``State.info["task"]``; add leading axes for a
  batch).

  Attributes:
    t: () int32, steps taken.
    cost_params: the reward's ``mpc.TrackingCostParams`` (the config's at reset;
      ``rollout.with_cost_params`` swaps them, e.g. task a's α_R, without a new env or compile).
    phase: (3,) rad, the applied force's phase per axis (random with ``random_phase``).
    noise_key: the key of the applied force's per-step noise.
    draws: the task's own random draws at reset (``TaskEnv.draw``; None where it has none).
  """
  t: jax.Array
  cost_params: mpc.TrackingCostParams
  phase: jax.Array
  noise_key: jax.Array
  draws: Any = None


def make(config: TaskConfig | None = None) -> "TaskEnv":
  """The task ``config.task`` (default: task a), an instance of its registered class."""
  config = TaskConfig() if config is None else config
  if config.task not in CLASSES:
    raise ValueError(f"task={config.task!r} is not registered; registered: {tuple(CLASSES)}")
  return CLASSES[config.task](config)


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
  """A task as a brax ``Env`` over one VIC-controlled Panda (see the module doc); a subclass
  per task, built by ``make(config)`` or as ``Subclass(config)``."""
  spec: ClassVar[TaskSpec | None] = None

  @classmethod
  def default_config(cls, **overrides) -> TaskConfig:
    """The task's ``TaskConfig`` with its defaults (and ``overrides``)."""
    return TaskConfig(task=cls.spec.name, **overrides)

  def __init__(self, config: TaskConfig | None = None):
    if self.spec is None:
      raise TypeError("TaskEnv is the tasks' base class: build a task with tasks.make(config) "
                      "or its own class")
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
    k_robot, k_phase, k_noise, k_draw = jax.random.split(rng, 4)
    robot_state = self.robot.reset(k_robot)
    spec = self.spec
    info = TaskInfo(t=jnp.zeros((), jnp.int32),
                    cost_params=jax.tree.map(lambda v: jnp.asarray(v, jnp.float32),
                                             self.config.cost_params()),
                    phase=(jax.random.uniform(k_phase, (3,), maxval=2 * math.pi)
                           if self.config.random_phase else jnp.zeros(3)),
                    noise_key=k_noise, draws=self.draw(k_draw))
    robot_state = robot_state.replace(force=self.force(info), target=self.target(info))
    if spec.mass_bodies:  # a stream of its own: the other tasks draw what they drew before
      lo, hi = self.config.object_mass
      robot_state = robot_state.replace(body_mass=jax.random.uniform(
          jax.random.fold_in(rng, 5), (len(spec.mass_bodies),), minval=lo, maxval=hi))
    zero = jnp.zeros((), jnp.float32)
    obs = self._obs(robot_state)
    return State(pipeline_state=robot_state, obs=obs, reward=zero, done=zero,
                 metrics=self._metrics(obs, jnp.zeros(3), robot_state), info={"task": info})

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
    info = state.info["task"].replace(t=state.info["task"].t + 1)
    after = self.after_step(after.replace(force=self.force(info), target=self.target(info)),
                            info)
    step = mpc.StepInfo(transition.obs, transition.next_obs, transition.stiffness,
                        transition.force, transition.target, None, jnp.zeros((), jnp.int32))
    reward = -mpc.tracking_cost(info.cost_params, step)
    done = (info.t >= self.config.steps).astype(jnp.float32)
    obs = self._obs(after, contact=transition.force - before.force)
    # Keep every metric already there (brax's wrappers add their own to the reset state).
    metrics = {**state.metrics, **self._metrics(obs, transition.stiffness, after),
               "diverged": (~transition.valid).astype(jnp.float32)}
    return State(pipeline_state=after, obs=obs, reward=reward, done=done,
                 metrics=metrics, info={**state.info, "task": info})

  # --- where the tasks differ: the hooks ---------------------------------------------------------
  def draw(self, key: jax.Array) -> Any:
    """The task's own random draws for an episode (``TaskInfo.draws``), from ``key`` (a
    pytree of arrays; None: the task draws nothing)."""
    return None

  def force(self, info: TaskInfo) -> jax.Array:
    """(3,) N, the applied external force during step ``info.t`` (none here: the contact
    tasks' forces come from their contacts)."""
    return jnp.zeros(3)

  def target(self, info: TaskInfo) -> jax.Array:
    """(3,) m relative to home, the VIC target during step ``info.t``
    (``TaskConfig.target_at``)."""
    return self.config.target_at(info.t * self.robot.config.env_dt)

  def after_step(self, robot_state: EnvState, info: TaskInfo) -> EnvState:
    """The robot state after step ``info.t``'s physics, changed by the task's schedule."""
    return robot_state

  def success(self, qpos: jax.Array) -> dict[str, jax.Array]:
    """The task's success measures from the scene's qpos (nq,): name -> () array, reported per
    step in ``State.metrics`` (``jobs.report`` summarises the last step's)."""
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
    target, K, the force observed, and the task's success measures (``success``)."""
    metrics = {f"dpos_{a}": obs[i] - obs[9 + i] for i, a in enumerate("xyz")}
    metrics.update({f"stiffness_{a}": stiffness[i] for i, a in enumerate("xyz")})
    metrics.update({f"force_{a}": obs[6 + i] for i, a in enumerate("xyz")})
    metrics["diverged"] = jnp.zeros((), jnp.float32)
    metrics.update(self.success(self.robot.physics.qpos(robot_state.physics)))
    return metrics
