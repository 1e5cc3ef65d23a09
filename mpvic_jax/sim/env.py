"""Batched impedance environment of a Franka arm: one step = one model transition (10 Hz).

One ``step`` applies a stiffness K (3,) for ``env_dt`` seconds: ``env_dt / control_dt`` controller
updates (the paper's VIC at 100 Hz, or franky's tracker at 1 kHz: ``EnvConfig.controller``), each
holding its torque for ``control_dt / physics.dt`` physics steps. The state the model
sees is ``obs = [x, y, z, xd, yd, zd]`` of the TCP relative to its home position (m, m/s); the
model's extra inputs are the external force on the TCP ``force`` (3,) N and the target ``target``
(3,) m relative to home. In the model-learning scenario (``EnvConfig.excitation``, the paper's) a
new uniform force in [-force_range, force_range] N and target in [-target_range, target_range] m
per axis are drawn after every step, for the next one.

All functions act on one robot; batch them with ``jax.vmap`` (``reset_batch``/``step_batch`` do) and
loop over time with ``rollout`` (a ``lax.scan``). A robot whose state becomes non-finite or leaves
its joint limits, or whose scene launches an object past ``OBJECT_SPEED_LIMIT`` (a contact blow-up),
is reset, flagged in the transition and counted in ``EnvState.diverged``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import mujoco

from mpvic_jax import platform as platform_lib
from mpvic_jax._checks import require_positive_int
from mpvic_jax.sim import franky_law, robot
from mpvic_jax.sim import physics as physics_lib
from mpvic_jax.sim.controller import ArmState, VICParams, external_force_estimate, vic_torque
from mpvic_jax.sim.env_config import (  # noqa: F401
  CONTROLLERS,
  JOINT_LIMIT_MARGIN,
  OBJECT_SPEED_LIMIT,
  PUSH_POINTS,
  VELOCITY_LIMIT_FACTOR,
  Arm,
  DomainRandomisation,
  EnvConfig,
  Excitation,
  FrankyTracker,
  Physics,
)


@flax.struct.dataclass
class EnvState:
  """State of one robot (leading axes added by vmap for a batch).

  Attributes:
    physics: backend state (``mjx.Data`` or ``physics.CState``).
    arm: ``ArmState`` sensed at the current physics state.
    obs: (6,) TCP position (m) relative to home and TCP linear velocity (m/s).
    force: (3,) external force applied to the TCP during the next step, N (environment on robot).
    target: (3,) VIC target during the next step, m relative to home.
    key: PRNG key for the excitation and resets.
    steps: number of steps since the last reset.
    diverged: number of resets caused by divergence since ``reset``.
    nonfinite_stiffness: number of steps whose stiffness was not finite (replaced by K_min).
    body_mass: (k,) kg, this robot's mass of each of ``EnvConfig.mass_bodies`` (kept through
      divergence resets).
    dynamics: this robot's drawn arm (``Dynamics``; kept through divergence resets).
    torque: (7,) N m, the last VIC torque (it acts through the next update's actuation delay).
    law: the controller's own state between steps (``franky_law.FrankyState`` for 'franky';
      None for the VIC, which keeps none).
  """
  physics: Any
  arm: ArmState
  obs: jax.Array
  force: jax.Array
  target: jax.Array
  key: jax.Array
  steps: jax.Array
  diverged: jax.Array
  nonfinite_stiffness: jax.Array
  body_mass: jax.Array
  dynamics: "Dynamics"
  torque: jax.Array
  law: Any = None


class Dynamics(NamedTuple):
  """One robot's arm where domain randomisation draws it (``EnvConfig.randomisation``; the
  model's own values otherwise).

  Attributes:
    link_mass: (L,) kg of ``robot.LINK_BODIES`` (with ``link_mass``) and then of the hand
      (with ``payload``), the bodies the physics draws; L = 0 without either.
    damping: (7,) joint damping, N m s/rad.
    friction: (7,) dry joint friction, N m.
    delay: () int32, physics steps each VIC torque waits.
    force_bias: (3,) N on every recorded force (with ``force_bias``; else None).
  """
  link_mass: jax.Array
  damping: jax.Array
  friction: jax.Array
  delay: jax.Array
  force_bias: jax.Array | None = None


class Transition(NamedTuple):
  """One model transition (s, K, f, s_r) -> s' of one robot.

  ``valid`` is False when the robot diverged during the step (``next_obs`` is then the reset
  state's and must not be learnt from). ``saturation`` is the largest |tau_raw| / tau_max seen.
  ``prev_stiffness`` (3,) N/m: the stiffness the controller was given before the step
  (``ImpedanceEnv.previous_stiffness``), a model input of gain-filtering controllers.
  """
  obs: jax.Array
  stiffness: jax.Array
  force: jax.Array
  target: jax.Array
  next_obs: jax.Array
  valid: jax.Array
  saturation: jax.Array
  prev_stiffness: jax.Array


def linear_dofs(mj_model) -> list[int]:
  """The velocity indices of the scene's linear motion beyond the arm's joints: each free body's
  three translational DOFs and each slide joint's (the hand's fingers, a drawer)."""
  dofs = []
  for j in range(mj_model.njnt):
    adr, kind = int(mj_model.jnt_dofadr[j]), int(mj_model.jnt_type[j])
    if adr < robot.N_JOINTS:
      continue
    if kind == mujoco.mjtJoint.mjJNT_FREE:
      dofs += [adr, adr + 1, adr + 2]
    elif kind == mujoco.mjtJoint.mjJNT_SLIDE:
      dofs.append(adr)
  return dofs


class ImpedanceEnv:
  """The impedance-controlled arm as pure functions. Construct once per config (compiles
  nothing)."""

  def __init__(self, config: EnvConfig = EnvConfig(), vic_params: VICParams | None = None):
    self.config = config
    sim = config.physics
    self.backend = physics_lib.resolve_backend(sim.backend, sim.platform)
    self.mj_model = robot.load_model(config.scene, physics_dt=sim.dt,
                                     solver_iterations=sim.solver_iterations,
                                     ls_iterations=sim.ls_iterations, arm=config.arm.name,
                                     home=config.arm.home)
    arm_spec = robot.ARMS[config.arm.name]
    mass_bodies = []
    for name in config.mass_bodies:
      try:
        mass_bodies.append(self.mj_model.body(name).id)
      except KeyError:
        raise ValueError(f"mass_bodies: no body {name!r} in scene {config.scene!r}") from None
    # Randomised link masses are the physics' mass bodies after the task's objects.
    links = ([self.mj_model.body(name).id for name in robot.LINK_BODIES]
             if config.randomisation.link_mass else [])
    # The payload sits on the end effector's root body (the hand, cup, tray or pusher): every
    # scene has one, so the held-out sets of another scene draw it too. push_at='hand' pushes
    # there too: the hand's centre of mass, or the cup's, tray's or pusher's in their scenes.
    ee_root = next(i for i in range(self.mj_model.nbody)
                   if self.mj_model.body(i).name.startswith("ee/"))
    links += [ee_root] if config.randomisation.payload else []
    self.physics = physics_lib.make_physics(self.mj_model, self.backend, config.substeps,
                                            sense_constraints=config.sense_contact_force,
                                            mass_bodies=tuple(mass_bodies + links),
                                            joint_params=config.randomizes_joints,
                                            push_body=(ee_root if config.push_at == "hand"
                                                       else None))
    self.default_body_mass = jnp.asarray(self.mj_model.body_mass[mass_bodies], jnp.float32)
    n = robot.N_JOINTS
    self.nominal_dynamics = Dynamics(
        link_mass=jnp.asarray(self.mj_model.body_mass[links], jnp.float32),
        damping=jnp.asarray(self.mj_model.dof_damping[:n], jnp.float32),
        friction=jnp.asarray(self.mj_model.dof_frictionloss[:n], jnp.float32),
        delay=jnp.zeros((), jnp.int32))
    # XLA's CPU code for a vmapped MJX step is several times slower per robot than its code for
    # one robot (docs/journal/speed.md, "CPU speed"), so on the CPU ``step_batch`` runs MJX robots
    # one
    # after another (lax.map).
    self.batch_by_map = self.backend == "mjx" and platform_lib.is_cpu(config.physics.platform)
    qpos0 = robot.home_qpos(self.mj_model)
    # The posture the null space holds is the scene's home (flange up for the cup and tray).
    self.vic_params = vic_params or VICParams.default().replace(
        nullspace_target=jnp.asarray(qpos0[:robot.N_JOINTS], jnp.float32))
    home_pos, home_rot = robot.tcp_pose(self.mj_model, qpos0)
    self.home_qpos = jnp.asarray(qpos0, jnp.float32)
    self.home_tcp_pos = jnp.asarray(home_pos, jnp.float32)
    self.home_tcp_rot = jnp.asarray(home_rot, jnp.float32)
    self._q_lo = jnp.asarray(arm_spec.q_min - JOINT_LIMIT_MARGIN, jnp.float32)
    self._q_hi = jnp.asarray(arm_spec.q_max + JOINT_LIMIT_MARGIN, jnp.float32)
    self._qd_max = jnp.asarray(arm_spec.qd_max * VELOCITY_LIMIT_FACTOR, jnp.float32)
    self._linear_dofs = jnp.asarray(linear_dofs(self.mj_model), jnp.int32)
    self.franky_params = franky_law.FrankyParams.default(
        *arm_spec.repulsion_limits, arm_spec.tau_max, config.tracker.rotational_stiffness,
        config.tracker.gains_time_constant, config.tracker.joint_limit_margin)
    # The rest state at home is the same for every reset: simulate and sense it once (jitted:
    # run eagerly, MJX's forward pass compiles hundreds of one-op programs on a GPU).
    self._home_physics, self._home_arm = jax.jit(self._rest_at)(
        self.home_qpos, jnp.zeros(self.mj_model.nv, jnp.float32))
    self._reset_many = jax.jit(jax.vmap(self.reset))  # one program, not one per eager op

  def _rest_at(self, qpos: jax.Array, qvel: jax.Array):
    physics = self.physics.init(qpos, qvel)
    return physics, self.physics.sense(physics)

  def state_at(self, qpos: jax.Array, qvel: jax.Array, force: jax.Array, target: jax.Array,
               law: Any = None, key: jax.Array | None = None) -> EnvState:
    """One robot at joint positions ``qpos`` (nq,) rad and velocities ``qvel`` (nv,) rad/s, with
    ``force`` (3,) N and ``target`` (3,) m (relative to home) for its next step and the
    controller state ``law`` (None: a reset's); the rest as ``reset(key)`` leaves it."""
    state = self.reset(jax.random.PRNGKey(0) if key is None else key)
    phys = self.physics.init(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
    arm = self.sense(phys, state.body_mass)
    return state.replace(physics=phys, arm=arm, obs=self._observe(arm),
                         force=jnp.asarray(force, jnp.float32),
                         target=jnp.asarray(target, jnp.float32), torque=arm.bias,
                         law=state.law if law is None else law)

  def sense(self, physics: Any, body_mass: jax.Array) -> ArmState:
    """The arm as the VIC senses it: with the task objects' ``body_mass`` (k,) kg and the
    nominal link masses (a randomised robot's controller does not know its own)."""
    return self.physics.sense(physics, jnp.concatenate([body_mass,
                                                        self.nominal_dynamics.link_mass]))

  def draw_dynamics(self, key: jax.Array) -> Dynamics:
    """One robot's arm drawn by the config's ``randomisation`` (the nominal one where unset)."""
    cfg, nominal = self.config.randomisation, self.nominal_dynamics
    k_mass, k_damp, k_fric, k_delay = jax.random.split(key, 4)
    n = robot.N_JOINTS

    def uniform(k, bounds, fallback):
      if bounds is None:
        return fallback
      return jax.random.uniform(k, (n,), minval=bounds[0], maxval=bounds[1])

    r = cfg.link_mass
    max_delay = round(cfg.delay / self.config.physics.dt + 1e-9)
    link_mass = nominal.link_mass
    if cfg.link_mass:
      links = len(robot.LINK_BODIES)
      link_mass = link_mass.at[:links].multiply(jax.random.uniform(
          k_mass, (links,), minval=1.0 - r, maxval=1.0 + r))
    if cfg.payload:  # the hand is the last drawn body
      link_mass = link_mass.at[-1].add(jax.random.uniform(jax.random.fold_in(k_mass, 1), (),
                                                          maxval=cfg.payload))
    damping = uniform(k_damp, cfg.damping, nominal.damping)
    friction = uniform(k_fric, cfg.friction, nominal.friction)
    if cfg.joint_scale is not None:
      damping = nominal.damping * uniform(jax.random.fold_in(k_damp, 1), cfg.joint_scale, 1.0)
      friction = nominal.friction * uniform(jax.random.fold_in(k_fric, 1), cfg.joint_scale,
                                            1.0)
    bias = None
    if cfg.force_bias:
      bias = jax.random.uniform(jax.random.fold_in(key, 5), (3,), minval=-cfg.force_bias,
                                maxval=cfg.force_bias)
    return Dynamics(link_mass=link_mass, damping=damping, friction=friction,
                    delay=jax.random.randint(k_delay, (), 0, max_delay + 1), force_bias=bias)

  # ----------------------------------------------------------------------------------------------
  def clip_stiffness(self, stiffness: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Clips K to the bounds; non-finite entries become K_min. Returns (K, any_nonfinite)."""
    cfg = self.config
    finite = jnp.isfinite(stiffness)
    clean = jnp.where(finite, stiffness, cfg.stiffness_min)
    return jnp.clip(clean, cfg.stiffness_min, cfg.stiffness_max), ~jnp.all(finite)

  def _sample_command(self, key: jax.Array, quiet_now: jax.Array | bool = False
                      ) -> tuple[jax.Array, jax.Array]:
    """The next step's (force, target): uniform, or zeros in a quiet phase (``rest_start``,
    ``rest_stay``; ``quiet_now``: this step was quiet)."""
    cfg = self.config.excitation
    k_force, k_target = jax.random.split(key)
    force = jax.random.uniform(k_force, (3,), minval=-cfg.force_range, maxval=cfg.force_range)
    target = jax.random.uniform(k_target, (3,), minval=-cfg.target_range,
                                maxval=cfg.target_range)
    if cfg.rest_start == 0.0 and cfg.rest_stay == 0.0:
      return force, target  # the paper's excitation (and its random stream) unchanged
    stay_or_start = jnp.where(quiet_now, cfg.rest_stay, cfg.rest_start)
    quiet = jax.random.uniform(jax.random.fold_in(key, 7)) < stay_or_start
    return jnp.where(quiet, 0.0, force), jnp.where(quiet, 0.0, target)

  def sensed_force(self, arm: ArmState, applied: jax.Array) -> jax.Array:
    """(3,) N: the applied force, plus the contact estimate with ``sense_contact_force``."""
    if not self.config.sense_contact_force:
      return applied
    return applied + external_force_estimate(arm)

  def _observe(self, arm: ArmState) -> jax.Array:
    lin_vel = jnp.matmul(arm.jacobian[:3], arm.qd, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([arm.tcp_pos - self.home_tcp_pos, lin_vel])

  def reset(self, key: jax.Array) -> EnvState:
    """A robot at rest at the home pose, with a fresh force/target (zeros without excitation)."""
    key, k_cmd = jax.random.split(key)
    phys, arm = self._home_physics, self._home_arm
    if self.config.excitation.enabled:
      force, target = self._sample_command(k_cmd)
    else:
      force, target = jnp.zeros(3), jnp.zeros(3)
    zero = jnp.zeros((), jnp.int32)
    # The reset key's own stream: without randomisation the other draws are what they were.
    dynamics = (self.draw_dynamics(jax.random.fold_in(k_cmd, 13)) if self.config.randomized
                else self.nominal_dynamics)
    law = None
    if self.config.controller == "franky":  # held at home at the middle of the bounds
      law = franky_law.settled(jnp.full(3, self.mid_stiffness), self.home_tcp_pos,
                               self.franky_params)
    return EnvState(physics=phys, arm=arm, obs=self._observe(arm), force=force, target=target,
                    key=key, steps=zero, diverged=zero, nonfinite_stiffness=zero,
                    body_mass=self.default_body_mass, dynamics=dynamics,
                    torque=arm.bias, law=law)  # at rest the VIC's torque is gravity's

  @property
  def mid_stiffness(self) -> float:
    """N/m, the middle of the stiffness bounds (what a reset tracker holds)."""
    return 0.5 * (self.config.stiffness_min + self.config.stiffness_max)

  def step(self, state: EnvState, stiffness: jax.Array) -> tuple[EnvState, Transition]:
    """Applies stiffness (3,) N/m for env_dt with the state's force and target."""
    stiffness, nonfinite = self.clip_stiffness(jnp.asarray(stiffness, jnp.float32))
    target_world = self.home_tcp_pos + state.target
    force, mass, dyn = state.force, state.body_mass, state.dynamics
    true_mass = jnp.concatenate([mass, dyn.link_mass])  # what the physics simulates
    nv = self.mj_model.nv

    franky = self.config.controller == "franky"
    if franky:  # what the robot side sends the tracker, rate-limited, after the latency
      law = state.law
      if self.config.tracker.stiffness_rate is not None:
        reach = self.config.tracker.stiffness_rate * self.config.env_dt
        stiffness = jnp.clip(stiffness, law.set_stiffness - reach, law.set_stiffness + reach)
      latency = round(self.config.tracker.stiffness_latency / self.config.control_dt)

    def control_update(carry, i):
      phys, arm, last_tau, law = carry
      sensed = self.sensed_force(arm, force)
      if franky:
        late = i < latency
        tau, law, saturation = franky_law.tick(
            arm, law, jnp.where(late, law.set_stiffness, stiffness),
            jnp.where(late, law.set_target, target_world), self.home_tcp_rot,
            self.franky_params, self.config.control_dt)
      else:
        tau, info = vic_torque(arm, stiffness, target_world, self.home_tcp_rot, force,
                               self.vic_params)
        saturation = info["saturation"]
      push = arm.jacobian[:3] if arm.push_jacobian is None else arm.push_jacobian
      qfrc = jnp.zeros(nv).at[:robot.N_JOINTS].set(
          jnp.matmul(push.T, force, precision=jax.lax.Precision.HIGHEST))
      joints = (physics_lib.Joints(dyn.damping, dyn.friction, dyn.delay, last_tau)
                if self.config.randomizes_joints else None)
      phys = self.physics.advance(phys, tau, qfrc, true_mass, joints)
      return (phys, self.sense(phys, mass), tau, law), (saturation, sensed)

    (phys, arm, torque, law), (saturation, sensed) = jax.lax.scan(
        control_update, (state.physics, state.arm, state.torque, state.law),
        jnp.arange(self.config.control_steps))
    if self.config.sense_contact_force:
      force = jnp.mean(sensed, axis=0)
    if dyn.force_bias is not None:
      force = force + dyn.force_bias
    if self.config.randomisation.force_noise:
      force = force + self.config.randomisation.force_noise * jax.random.normal(
          jax.random.fold_in(state.key, 11), (3,))

    qpos, qvel = self.physics.qpos(phys), self.physics.qvel(phys)
    q = qpos[:robot.N_JOINTS]
    healthy = (jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
               & jnp.all((q >= self._q_lo) & (q <= self._q_hi))
               & jnp.all(jnp.abs(qvel[:robot.N_JOINTS]) <= self._qd_max)
               & jnp.all(jnp.abs(qvel[self._linear_dofs]) <= OBJECT_SPEED_LIMIT))

    key, k_cmd, k_reset = jax.random.split(state.key, 3)
    stepped = state.replace(physics=phys, arm=arm, obs=self._observe(arm), key=key,
                            steps=state.steps + 1, torque=torque, law=law)
    if self.config.excitation.enabled:
      quiet_now = jnp.all(state.force == 0.0) & jnp.all(state.target == 0.0)
      force_next, target_next = self._sample_command(k_cmd, quiet_now)
      stepped = stepped.replace(force=force_next, target=target_next)
    fresh = self.reset(k_reset)
    fresh = fresh.replace(key=key, diverged=state.diverged + 1, body_mass=mass, dynamics=dyn)
    new_state = jax.tree.map(lambda a, b: jnp.where(healthy, a, b), stepped, fresh)
    new_state = new_state.replace(
        nonfinite_stiffness=state.nonfinite_stiffness + nonfinite.astype(jnp.int32))
    transition = Transition(obs=state.obs, stiffness=stiffness, force=force,
                            target=state.target, next_obs=new_state.obs, valid=healthy,
                            saturation=jnp.max(saturation),
                            prev_stiffness=self.previous_stiffness(state, stiffness))
    return new_state, transition

  def previous_stiffness(self, state: EnvState, stiffness: jax.Array) -> jax.Array:
    """(3,) N/m, the stiffness ``state``'s controller was last given: franky's tracker's setting
    (its gains filter moves K toward it, so the step's K depends on it); the VIC filters
    nothing, so ``stiffness`` (the step's own) stands for it."""
    return state.law.set_stiffness if self.config.controller == "franky" else stiffness

  # --- batched helpers --------------------------------------------------------------------------
  def reset_batch(self, key: jax.Array, num_envs: int | None = None) -> EnvState:
    """``num_envs`` (default config.num_envs) independent robots."""
    num = self.config.num_envs if num_envs is None else num_envs
    require_positive_int("num_envs", num)
    return self._reset_many(jax.random.split(key, num))

  def step_batch(self, state: EnvState, stiffness: jax.Array) -> tuple[EnvState, Transition]:
    """``step`` over a leading env axis: stiffness (N, 3) (vmapped; MJX on the CPU: mapped, see
    ``batch_by_map``)."""
    if self.batch_by_map:
      return jax.lax.map(lambda args: self.step(*args), (state, stiffness))
    return jax.vmap(self.step)(state, stiffness)

  def rollout(self, state: EnvState, stiffness: jax.Array) -> tuple[EnvState, Transition]:
    """Batched open-loop rollout: stiffness (T, N, 3) -> transitions with leading (T, N)."""
    if stiffness.ndim != 3 or stiffness.shape[0] < 1 or stiffness.shape[2] != 3:
      raise ValueError(f"stiffness shape {stiffness.shape} must be (T >= 1, N, 3)")
    return jax.lax.scan(self.step_batch, state, stiffness)
