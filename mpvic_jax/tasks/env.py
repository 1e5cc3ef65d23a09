"""A task as a brax ``Env`` over one VIC-controlled Panda (see ``mpvic_jax.tasks``)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# The simulation before brax: sim.physics imports MJX without its missing-Warp messages.
from mpvic_jax.sim.env import EnvState, ImpedanceEnv
from mpvic_jax.planning import mpc
from mpvic_jax.tasks.config import (DROP_HEIGHTS, DROP_SPOTS, DROPPED_BODIES, DRAWER_JOINT, GOALS,
                                    OBSERVATION_SIZE, PUSHED_BODY, TaskConfig)
from brax.envs.base import Env, State  # pylint: disable=wrong-import-order

class TaskEnv(Env):
  """A task of ``TASKS`` as a brax ``Env`` over one VIC-controlled Panda (see the module doc)."""

  def __init__(self, config: TaskConfig = TaskConfig()):
    self.config = config
    self.robot = ImpedanceEnv(config.robot_config())
    ec = self.robot.config
    model = self.robot.mj_model
    if config.task in DROPPED_BODIES:
      bodies = [model.body(name) for name in DROPPED_BODIES[config.task]]
      self._drop_qpos = jnp.asarray([model.jnt_qposadr[b.jntadr[0]] for b in bodies])
      self._drop_dof = jnp.asarray([model.jnt_dofadr[b.jntadr[0]] for b in bodies])
    home = self.robot.home_qpos
    if config.task == "c":
      adr = int(model.jnt_qposadr[model.body(PUSHED_BODY).jntadr[0]])
      self._object_qpos = adr
      self.object_target = home[adr:adr + 2] + jnp.asarray(GOALS["c"][:2], jnp.float32)
    if config.task == "e":
      self._drawer_qpos = int(model.jnt_qposadr[model.joint(DRAWER_JOINT).id])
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
    task = self.config.task
    lo, hi = self.config.drop_height or DROP_HEIGHTS.get(task, (0.5, 1.0))
    spots = jnp.asarray(DROP_SPOTS.get(task, DROP_SPOTS["b"]), jnp.float32)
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
    if task == "c":  # a separate stream, so tasks a, b, d draw what they drew before c existed
      lo, hi = self.config.object_mass
      robot_state = robot_state.replace(body_mass=jax.random.uniform(
          jax.random.fold_in(rng, 5), (1,), minval=lo, maxval=hi))
    zero = jnp.zeros((), jnp.float32)
    obs = self._obs(robot_state)
    return State(pipeline_state=robot_state, obs=obs, reward=zero, done=zero,
                 metrics=self._metrics(obs, jnp.zeros(3), robot_state), info=info)

  def step(self, state: State, action: jax.Array) -> State:
    """One 10 Hz step with stiffness ``action_to_stiffness(action)``."""
    return self.step_stiffness(state, self.action_to_stiffness(action))

  # --- the same step in physical units --------------------------------------------------------------
  def step_stiffness(self, state: State, stiffness: jax.Array) -> State:
    """One 10 Hz step with stiffness (3,) N/m (clipped to the bounds; the task's fixed axes
    held at their value)."""
    before: EnvState = state.pipeline_state
    stiffness = jnp.where(self._fixed_mask, self._fixed_value, stiffness)
    after, transition = self.robot.step(before, stiffness)
    info = {**state.info, "t": state.info["t"] + 1}
    after = after.replace(force=self.force(info), target=self.target(info))
    if self.config.task in DROPPED_BODIES:
      after = self._drop(after, info)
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

  def _drop(self, robot_state: EnvState, info: dict) -> EnvState:
    """Tasks b, d: at t = k drop_interval (k = 1..4) object k - 1 appears at rest above the TCP."""
    c, dt = self.config, self.robot.config.env_dt
    drops = info["t"] * dt / c.drop_interval
    k = jnp.round(drops).astype(jnp.int32) - 1
    count = len(DROPPED_BODIES[c.task])
    due = (jnp.abs(drops - jnp.round(drops)) < 1e-6) & (k >= 0) & (k < count)
    k = jnp.clip(k, 0, count - 1)
    physics = self.robot.physics
    qpos, qvel = physics.qpos(robot_state.physics), physics.qvel(robot_state.physics)
    pose = jnp.concatenate([robot_state.arm.tcp_pos + info["drop_offset"][k],
                            jnp.array([1.0, 0.0, 0.0, 0.0])])
    qpos = jax.lax.dynamic_update_slice(qpos, pose, (self._drop_qpos[k],))
    qvel = jax.lax.dynamic_update_slice(qvel, jnp.zeros(6), (self._drop_dof[k],))
    dropped = physics.init(qpos, qvel)
    # A fresh state has no constraint torques yet: keep the last reading for this step's sensor.
    arm = physics.sense(dropped, robot_state.body_mass)._replace(
        tau_constraint=robot_state.arm.tau_constraint)
    dropped_state = robot_state.replace(physics=dropped, arm=arm)
    return jax.tree.map(lambda a, b: jnp.where(due, a, b), dropped_state, robot_state)

  def force(self, info: dict) -> jax.Array:
    """(3,) N, the applied external force during step ``info['t']``: task a's schedule (zero
    before ``rest_s``), none in tasks b and d (their forces come from contacts)."""
    c = self.config
    if c.task != "a":
      return jnp.zeros(3)
    t = info["t"] * self.robot.config.env_dt
    noise = jax.random.uniform(jax.random.fold_in(info["noise_key"], info["t"]), (3,),
                               minval=-c.force_noise, maxval=c.force_noise)
    wave = c.force_amplitude * jnp.sin(2 * math.pi * c.force_frequency * (t - c.rest_s)
                                       + info["phase"])
    return jnp.where(t >= c.rest_s - 1e-6, wave + noise, 0.0)

  def target(self, info: dict) -> jax.Array:
    """(3,) m relative to home, the VIC target during step ``info['t']``: zero, or in tasks c
    and e the minimum-jerk path 10τ³ - 15τ⁴ + 6τ⁵ from home to ``GOALS``, τ = (t - rest_s) /
    target_ramp_s clipped to [0, 1] (a step at rest_s when the ramp is 0)."""
    c = self.config
    if c.task not in GOALS:
      return jnp.zeros(3)
    t = info["t"] * self.robot.config.env_dt - c.rest_s
    if c.target_ramp_s > 0:
      tau = jnp.clip(t / c.target_ramp_s, 0.0, 1.0)
      progress = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    else:
      progress = (t >= -1e-6).astype(jnp.float32)
    return progress * jnp.asarray(GOALS[c.task], jnp.float32)

  def action_to_stiffness(self, action: jax.Array) -> jax.Array:
    """[-1, 1]^3 -> [K_min, K_max]^3 N/m (clipped)."""
    unit = (jnp.clip(action, -1.0, 1.0) + 1.0) / 2.0
    return self._k_lo + unit * (self._k_hi - self._k_lo)

  def stiffness_to_action(self, stiffness: jax.Array) -> jax.Array:
    """Inverse of ``action_to_stiffness`` on the bounds."""
    return 2.0 * (stiffness - self._k_lo) / (self._k_hi - self._k_lo) - 1.0

  # --- helpers --------------------------------------------------------------------------------------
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
    target, K, the force observed, and the task's success measure (c: ``object_error``, m, the
    cube's xy distance to its target; e: ``drawer_opening``, m)."""
    metrics = {f"dpos_{a}": obs[i] - obs[9 + i] for i, a in enumerate("xyz")}
    metrics.update({f"stiffness_{a}": stiffness[i] for i, a in enumerate("xyz")})
    metrics.update({f"force_{a}": obs[6 + i] for i, a in enumerate("xyz")})
    metrics["diverged"] = jnp.zeros((), jnp.float32)
    qpos = self.robot.physics.qpos(robot_state.physics)
    if self.config.task == "c":
      cube = qpos[self._object_qpos:self._object_qpos + 2]
      metrics["object_error"] = jnp.linalg.norm(cube - self.object_target)
    if self.config.task == "e":
      metrics["drawer_opening"] = qpos[self._drawer_qpos]
    return metrics
