"""The built-in tasks a-e (the module doc of ``mpvic_jax.tasks``), one ``TaskEnv`` subclass each,
registered by name."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mpvic_jax.sim.env import EnvState
from mpvic_jax.tasks.config import SPECS, TaskConfig
from mpvic_jax.tasks.env import TaskEnv, TaskInfo, register


@register
class ComplianceTask(TaskEnv):
  """a: hold the home pose in free space while a sinusoidal force with uniform noise acts on
  the TCP from ``rest_s`` on."""
  spec = SPECS["a"]

  def force(self, info: TaskInfo) -> jax.Array:
    """(3,) N during step ``info.t``: zero before ``rest_s``, then per axis
    A sin(2π ν (t - rest_s) + φ) + U(-n, n), the noise drawn anew every step."""
    c = self.config
    t = info.t * self.robot.config.env_dt
    noise = jax.random.uniform(jax.random.fold_in(info.noise_key, info.t), (3,),
                               minval=-c.force_noise, maxval=c.force_noise)
    wave = c.force_amplitude * jnp.sin(2 * math.pi * c.force_frequency * (t - c.rest_s)
                                       + info.phase)
    return jnp.where(t >= c.rest_s - 1e-6, wave + noise, 0.0)


class DropTask(TaskEnv):
  """Objects (the spec's ``dropped_bodies``) appear at rest above the TCP, one every
  ``drop_interval`` s, and fall onto the end effector."""

  def __init__(self, config: TaskConfig | None = None):
    super().__init__(config)
    model = self.robot.mj_model
    bodies = [model.body(name) for name in self.spec.dropped_bodies]
    self._drop_qpos = jnp.asarray([model.jnt_qposadr[b.jntadr[0]] for b in bodies])
    self._drop_dof = jnp.asarray([model.jnt_dofadr[b.jntadr[0]] for b in bodies])

  def draw(self, key: jax.Array) -> jax.Array:
    """(count, 3) m: where each object appears relative to the TCP, its spec's drop spot
    (x, y) +- 1 cm and a height in ``TaskConfig.drop_range``."""
    lo, hi = self.config.drop_range
    spots = jnp.asarray(self.spec.drop_spots or ((0.0, 0.0),) * 4, jnp.float32)
    n = len(spots)
    return jnp.concatenate([
        spots + jax.random.uniform(key, (n, 2), minval=-0.01, maxval=0.01),
        jax.random.uniform(jax.random.fold_in(key, 1), (n, 1), minval=lo, maxval=hi)], axis=1)

  def after_step(self, robot_state: EnvState, info: TaskInfo) -> EnvState:
    """At t = k drop_interval (k = 1..count) object k - 1 appears at rest above the TCP."""
    c, dt = self.config, self.robot.config.env_dt
    drops = info.t * dt / c.drop_interval
    k = jnp.round(drops).astype(jnp.int32) - 1
    count = len(self.spec.dropped_bodies)
    due = (jnp.abs(drops - jnp.round(drops)) < 1e-6) & (k >= 0) & (k < count)
    k = jnp.clip(k, 0, count - 1)
    physics = self.robot.physics
    qpos, qvel = physics.qpos(robot_state.physics), physics.qvel(robot_state.physics)
    pose = jnp.concatenate([robot_state.arm.tcp_pos + info.draws[k],
                            jnp.array([1.0, 0.0, 0.0, 0.0])])
    qpos = jax.lax.dynamic_update_slice(qpos, pose, (self._drop_qpos[k],))
    qvel = jax.lax.dynamic_update_slice(qvel, jnp.zeros(6), (self._drop_dof[k],))
    dropped = physics.init(qpos, qvel)
    # A fresh state has no constraint torques yet: keep the last reading for this step's sensor.
    arm = self.robot.sense(dropped, robot_state.body_mass)._replace(
        tau_constraint=robot_state.arm.tau_constraint)
    dropped_state = robot_state.replace(physics=dropped, arm=arm)
    return jax.tree.map(lambda a, b: jnp.where(due, a, b), dropped_state, robot_state)


@register
class CupTask(DropTask):
  """b: balls of 0.1, 0.25, 0.5 and 1.0 kg fall 0.5-1.0 m into the cup end effector."""
  spec = SPECS["b"]


@register
class PushTask(TaskEnv):
  """c: the pusher moves a cube of random mass 10 cm in x and y; K_z is held."""
  spec = SPECS["c"]

  def __init__(self, config: TaskConfig | None = None):
    super().__init__(config)
    model = self.robot.mj_model
    adr = int(model.jnt_qposadr[model.body(self.spec.mass_bodies[0]).jntadr[0]])
    self._object_qpos = adr
    self.object_target = (self.robot.home_qpos[adr:adr + 2]
                          + jnp.asarray(self.spec.goal[:2], jnp.float32))

  def success(self, qpos: jax.Array) -> dict[str, jax.Array]:
    """``object_error``: m, the cube's xy distance to its own target (its start + the goal)."""
    cube = qpos[self._object_qpos:self._object_qpos + 2]
    return {"object_error": jnp.linalg.norm(cube - self.object_target)}


@register
class TrayTask(DropTask):
  """d: boxes of 0.2, 0.4, 0.6 and 0.8 kg are set onto the tray, one per quadrant."""
  spec = SPECS["d"]


DRAWER_JOINT = "scene/drawer_slide"


@register
class DrawerTask(TaskEnv):
  """e: the closed fingers pull the drawer's handle 15 cm toward the robot."""
  spec = SPECS["e"]

  def __init__(self, config: TaskConfig | None = None):
    super().__init__(config)
    model = self.robot.mj_model
    self._drawer_qpos = int(model.jnt_qposadr[model.joint(DRAWER_JOINT).id])

  def success(self, qpos: jax.Array) -> dict[str, jax.Array]:
    """``drawer_opening``: m, the drawer slide's position."""
    return {"drawer_opening": qpos[self._drawer_qpos]}
