"""Batched Panda impedance environment: one step = one 10 Hz model transition.

One ``step`` applies a stiffness K (3,) for ``env_dt`` seconds: ``env_dt / control_dt`` VIC updates
(100 Hz), each holding its torque for ``control_dt / physics_dt`` physics steps. The state the model
sees is ``obs = [x, y, z, xd, yd, zd]`` of the TCP relative to its home position (m, m/s); the
model's extra inputs are the external force on the TCP ``force`` (3,) N and the target ``target``
(3,) m relative to home. In the model-learning scenario (``excitation=True``, the paper's) a new
uniform force in [-force_range, force_range] N and target in [-target_range, target_range] m per
axis are drawn after every step, for the next one.

All functions act on one robot; batch them with ``jax.vmap`` (``reset_batch``/``step_batch`` do) and
loop over time with ``rollout`` (a ``lax.scan``). A robot whose state becomes non-finite or leaves
its joint limits is reset, flagged in the transition and counted in ``EnvState.diverged``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mpvic_jax.sim import physics as physics_lib
from mpvic_jax.sim import robot
from mpvic_jax import platform as platform_lib
from mpvic_jax._checks import require_float, require_positive_int
from mpvic_jax.sim.controller import ArmState, VICParams, external_force_estimate, vic_torque

# A state counts as diverged beyond these margins (joint limits are soft constraints in MuJoCo).
JOINT_LIMIT_MARGIN = 0.1  # rad
VELOCITY_LIMIT_FACTOR = 3.0  # x the Panda's qd_max


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Static configuration of the impedance environment (validated on construction).

  Attributes:
    scene: a key of ``robot.SCENES``.
    num_envs: number of parallel robots for ``reset_batch``.
    physics_dt: MuJoCo timestep, s (<= 0.002 as the design asks).
    control_dt: VIC update period, s (100 Hz); a multiple of physics_dt.
    env_dt: model transition period, s (10 Hz); a multiple of control_dt.
    stiffness_min, stiffness_max: per-axis translational stiffness bounds, N/m.
    force_range: excitation force bound, N (force ~ U[-r, r]^3).
    target_range: excitation target bound around home, m.
    excitation: resample force and target after every step (model learning).
    rest_start, rest_stay: quiet phases of the excitation: after an excited step the next one is
      quiet (no force, target at home) with probability ``rest_start``; after a quiet step it
      stays quiet with probability ``rest_stay`` (phases of 1 / (1 - rest_stay) steps on
      average). The paper's excitation has none (0, 0): its data then hold almost no robot at
      rest, where the tasks start.
    backend: 'auto' (C engine on CPU, MJX elsewhere), 'mjx' or 'c'.
    sense_contact_force: report, in ``Transition.force`` (mean over the step's VIC updates), the
      applied force plus the force that contacts and equality constraints exert on the TCP,
      estimated from the arm's constraint torques (``controller.external_force_estimate``, as the
      Panda estimates its wrist force from joint torques). For the contact tasks. The VIC still
      compensates only the applied force: fed back into the inertia-shaping law, the estimate
      (one VIC update old) makes a rigid contact unstable whenever the arm's task inertia exceeds
      twice the apparent mass (loop gain Λ/M - 1 > 1).
    solver_iterations, ls_iterations: MuJoCo constraint-solver / line-search iterations. Free
      space has only joint limits, for which 1 / 4 suffices (and is faster in MJX than 4 / 8);
      raise them for contact-rich scenes.
    mass_bodies: names of bodies (e.g. ``"scene/cube"``) whose mass each robot carries in
      ``EnvState.body_mass`` (a task's object masses; the model's masses at ``reset``).
    dr_link_mass, dr_damping, dr_friction, dr_delay, dr_force_noise: domain randomisation of the
      arm, drawn per robot at ``reset`` (``EnvState.dynamics``, kept through divergence resets)
      from the reset key's own stream: each link's mass x U[1 - r, 1 + r] (r = dr_link_mass in
      [0, 0.9]); joint damping U[lo, hi] N m s/rad and dry friction U[lo, hi] N m per joint
      ((lo, hi) pairs; None: the model's own); an actuation delay of whole physics steps in
      [0, dr_delay] s (at most control_dt): each new VIC torque waits, the last one acting
      meanwhile. The VIC keeps the nominal model (it senses the mass matrix and gravity with the
      model's masses) while the physics uses the drawn one, as a real robot's controller does.
      ``dr_force_noise``: N, the standard deviation of Gaussian noise, drawn per step and axis,
      on the force reading a transition records (the VIC still compensates the applied force).
    platform: whose program structure to build (``platform.PLATFORMS``; None: JAX's default
      backend): 'auto' physics is the C engine on 'cpu' and MJX elsewhere, and on 'cpu' MJX
      robots step one after another (``ImpedanceEnv.batch_by_map``).
  """
  scene: str = "free_space"
  num_envs: int = 1
  physics_dt: float = 0.002
  control_dt: float = 0.01
  env_dt: float = 0.1
  stiffness_min: float = 0.0
  stiffness_max: float = 3000.0
  force_range: float = 20.0
  target_range: float = 0.1
  excitation: bool = True
  rest_start: float = 0.0
  rest_stay: float = 0.0
  backend: str = "auto"
  sense_contact_force: bool = False
  solver_iterations: int = 1
  ls_iterations: int = 4
  mass_bodies: tuple[str, ...] = ()
  dr_link_mass: float = 0.0
  dr_damping: tuple[float, float] | None = None
  dr_friction: tuple[float, float] | None = None
  dr_delay: float = 0.0
  dr_force_noise: float = 0.0
  platform: str | None = None

  def __post_init__(self):
    robot.check_scene_name(self.scene)
    require_positive_int("num_envs", self.num_envs)
    for name in ("physics_dt", "control_dt", "env_dt"):
      require_float(name, getattr(self, name), 0.0, low_open=True, unit=" (seconds)")
    if self.physics_dt > 0.002 + 1e-12:
      raise ValueError(f"physics_dt={self.physics_dt} must be <= 0.002 s")
    _ratio("control_dt", self.control_dt, "physics_dt", self.physics_dt)
    _ratio("env_dt", self.env_dt, "control_dt", self.control_dt)
    for name in ("stiffness_min", "stiffness_max", "force_range", "target_range"):
      require_float(name, getattr(self, name), 0.0)
    require_float("rest_start", self.rest_start, 0.0, 1.0)
    require_float("rest_stay", self.rest_stay, 0.0, 0.99)
    if self.stiffness_min > self.stiffness_max:
      raise ValueError(f"stiffness_min={self.stiffness_min} must be <= "
                       f"stiffness_max={self.stiffness_max}")
    if self.stiffness_max <= 0:
      raise ValueError(f"stiffness_max={self.stiffness_max} must be > 0 N/m")
    physics_lib.check_backend(self.backend)  # resolved when the env is built (JAX may not be up)
    platform_lib.check_platform(self.platform)
    require_positive_int("solver_iterations", self.solver_iterations)
    require_positive_int("ls_iterations", self.ls_iterations)
    if isinstance(self.mass_bodies, list):  # as read back from a run's config.json
      object.__setattr__(self, "mass_bodies", tuple(self.mass_bodies))
    if not isinstance(self.mass_bodies, tuple) or not all(
        isinstance(b, str) for b in self.mass_bodies):
      raise ValueError(f"mass_bodies={self.mass_bodies!r} must be a tuple of body names")
    require_float("dr_link_mass", self.dr_link_mass, 0.0, 0.9, unit=" (a fraction of each mass)")
    for name in ("dr_damping", "dr_friction"):
      value = getattr(self, name)
      if isinstance(value, list):  # as read back from a run's config.json
        object.__setattr__(self, name, value := tuple(value))
      if value is not None:
        _range(name, value, " N m s/rad" if name == "dr_damping" else " N m")
    require_float("dr_delay", self.dr_delay, 0.0, self.control_dt,
                  unit=f" s (at most control_dt={self.control_dt})")
    require_float("dr_force_noise", self.dr_force_noise, 0.0, unit=" N")

  @property
  def randomized(self) -> bool:
    """Whether ``reset`` draws each robot's arm (any of ``dr_*``)."""
    return bool(self.dr_link_mass or self.randomizes_joints)

  @property
  def randomizes_joints(self) -> bool:
    """Whether each robot has its own joint damping, friction or actuation delay."""
    return (self.dr_damping is not None or self.dr_friction is not None
            or self.dr_delay > 0.0)

  @property
  def substeps(self) -> int:
    """Physics steps per VIC update."""
    return round(self.control_dt / self.physics_dt)

  @property
  def control_steps(self) -> int:
    """VIC updates per env step."""
    return round(self.env_dt / self.control_dt)


def _range(name: str, value, unit: str) -> None:
  ok = isinstance(value, tuple) and len(value) == 2
  if ok:
    for bound in value:
      require_float(name, bound, 0.0, unit=unit)
  if not ok or value[0] > value[1]:
    raise ValueError(f"{name}={value!r} must be a pair (lo, hi) with 0 <= lo <= hi{unit}")


def _ratio(name: str, value: float, base_name: str, base: float) -> None:
  ratio = value / base
  if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
    raise ValueError(f"{name}={value} must be a whole multiple (>= 1) of {base_name}={base}")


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


class Dynamics(NamedTuple):
  """One robot's arm where domain randomisation draws it (``EnvConfig.dr_*``; the model's own
  values otherwise).

  Attributes:
    link_mass: (L,) kg of ``robot.LINK_BODIES`` (L = 7 with ``dr_link_mass``, else 0).
    damping: (7,) joint damping, N m s/rad.
    friction: (7,) dry joint friction, N m.
    delay: () int32, physics steps each VIC torque waits.
  """
  link_mass: jax.Array
  damping: jax.Array
  friction: jax.Array
  delay: jax.Array


class Transition(NamedTuple):
  """One model transition (s, K, f, s_r) -> s' of one robot.

  ``valid`` is False when the robot diverged during the step (``next_obs`` is then the reset
  state's and must not be learnt from). ``saturation`` is the largest |tau_raw| / tau_max seen.
  """
  obs: jax.Array
  stiffness: jax.Array
  force: jax.Array
  target: jax.Array
  next_obs: jax.Array
  valid: jax.Array
  saturation: jax.Array


class ImpedanceEnv:
  """The VIC-controlled Panda as pure functions. Construct once per config (compiles nothing)."""

  def __init__(self, config: EnvConfig = EnvConfig(), vic_params: VICParams | None = None):
    self.config = config
    self.backend = physics_lib.resolve_backend(config.backend, config.platform)
    self.mj_model = robot.load_model(config.scene, physics_dt=config.physics_dt,
                                     solver_iterations=config.solver_iterations,
                                     ls_iterations=config.ls_iterations)
    mass_bodies = []
    for name in config.mass_bodies:
      try:
        mass_bodies.append(self.mj_model.body(name).id)
      except KeyError:
        raise ValueError(f"mass_bodies: no body {name!r} in scene {config.scene!r}") from None
    # Randomised link masses are the physics' mass bodies after the task's objects.
    links = ([self.mj_model.body(name).id for name in robot.LINK_BODIES]
             if config.dr_link_mass else [])
    self.physics = physics_lib.make_physics(self.mj_model, self.backend, config.substeps,
                                            sense_constraints=config.sense_contact_force,
                                            mass_bodies=tuple(mass_bodies + links),
                                            joint_params=config.randomizes_joints)
    self.default_body_mass = jnp.asarray(self.mj_model.body_mass[mass_bodies], jnp.float32)
    n = robot.N_JOINTS
    self.nominal_dynamics = Dynamics(
        link_mass=jnp.asarray(self.mj_model.body_mass[links], jnp.float32),
        damping=jnp.asarray(self.mj_model.dof_damping[:n], jnp.float32),
        friction=jnp.asarray(self.mj_model.dof_frictionloss[:n], jnp.float32),
        delay=jnp.zeros((), jnp.int32))
    # XLA's CPU code for a vmapped MJX step is several times slower per robot than its code for
    # one robot (docs/speed.md, "CPU speed"), so on the CPU ``step_batch`` runs MJX robots one
    # after another (lax.map).
    self.batch_by_map = self.backend == "mjx" and platform_lib.is_cpu(config.platform)
    qpos0 = robot.home_qpos(self.mj_model)
    # The posture the null space holds is the scene's home (flange up for the cup and tray).
    self.vic_params = vic_params or VICParams.default().replace(
        nullspace_target=jnp.asarray(qpos0[:robot.N_JOINTS], jnp.float32))
    home_pos, home_rot = robot.tcp_pose(self.mj_model, qpos0)
    self.home_qpos = jnp.asarray(qpos0, jnp.float32)
    self.home_tcp_pos = jnp.asarray(home_pos, jnp.float32)
    self.home_tcp_rot = jnp.asarray(home_rot, jnp.float32)
    self._q_lo = jnp.asarray(robot.Q_MIN - JOINT_LIMIT_MARGIN, jnp.float32)
    self._q_hi = jnp.asarray(robot.Q_MAX + JOINT_LIMIT_MARGIN, jnp.float32)
    self._qd_max = jnp.asarray(robot.QD_MAX * VELOCITY_LIMIT_FACTOR, jnp.float32)
    # The rest state at home is the same for every reset: simulate and sense it once (jitted:
    # run eagerly, MJX's forward pass compiles hundreds of one-op programs on a GPU).
    self._home_physics, self._home_arm = jax.jit(self._rest_at)(
        self.home_qpos, jnp.zeros(self.mj_model.nv, jnp.float32))
    self._reset_many = jax.jit(jax.vmap(self.reset))  # one program, not one per eager op

  def _rest_at(self, qpos: jax.Array, qvel: jax.Array):
    physics = self.physics.init(qpos, qvel)
    return physics, self.physics.sense(physics)

  def sense(self, physics: Any, body_mass: jax.Array) -> ArmState:
    """The arm as the VIC senses it: with the task objects' ``body_mass`` (k,) kg and the
    nominal link masses (a randomised robot's controller does not know its own)."""
    return self.physics.sense(physics, jnp.concatenate([body_mass,
                                                        self.nominal_dynamics.link_mass]))

  def draw_dynamics(self, key: jax.Array) -> Dynamics:
    """One robot's arm drawn by the config's ``dr_*`` ranges (the nominal one where unset)."""
    cfg, nominal = self.config, self.nominal_dynamics
    k_mass, k_damp, k_fric, k_delay = jax.random.split(key, 4)
    n = robot.N_JOINTS

    def uniform(k, bounds, fallback):
      if bounds is None:
        return fallback
      return jax.random.uniform(k, (n,), minval=bounds[0], maxval=bounds[1])

    r = cfg.dr_link_mass
    max_delay = round(cfg.dr_delay / cfg.physics_dt + 1e-9)
    return Dynamics(
        link_mass=nominal.link_mass * jax.random.uniform(k_mass, nominal.link_mass.shape,
                                                         minval=1.0 - r, maxval=1.0 + r),
        damping=uniform(k_damp, cfg.dr_damping, nominal.damping),
        friction=uniform(k_fric, cfg.dr_friction, nominal.friction),
        delay=jax.random.randint(k_delay, (), 0, max_delay + 1))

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
    cfg = self.config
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
    if self.config.excitation:
      force, target = self._sample_command(k_cmd)
    else:
      force, target = jnp.zeros(3), jnp.zeros(3)
    zero = jnp.zeros((), jnp.int32)
    # The reset key's own stream: without randomisation the other draws are what they were.
    dynamics = (self.draw_dynamics(jax.random.fold_in(k_cmd, 13)) if self.config.randomized
                else self.nominal_dynamics)
    return EnvState(physics=phys, arm=arm, obs=self._observe(arm), force=force, target=target,
                    key=key, steps=zero, diverged=zero, nonfinite_stiffness=zero,
                    body_mass=self.default_body_mass, dynamics=dynamics,
                    torque=arm.bias)  # at rest the VIC's torque is gravity's

  def step(self, state: EnvState, stiffness: jax.Array) -> tuple[EnvState, Transition]:
    """Applies stiffness (3,) N/m for env_dt with the state's force and target."""
    stiffness, nonfinite = self.clip_stiffness(jnp.asarray(stiffness, jnp.float32))
    target_world = self.home_tcp_pos + state.target
    force, mass, dyn = state.force, state.body_mass, state.dynamics
    true_mass = jnp.concatenate([mass, dyn.link_mass])  # what the physics simulates
    nv = self.mj_model.nv

    def control_update(carry, _):
      phys, arm, last_tau = carry
      sensed = self.sensed_force(arm, force)
      tau, info = vic_torque(arm, stiffness, target_world, self.home_tcp_rot, force,
                             self.vic_params)
      qfrc = jnp.zeros(nv).at[:robot.N_JOINTS].set(
          jnp.matmul(arm.jacobian[:3].T, force, precision=jax.lax.Precision.HIGHEST))
      joints = (physics_lib.Joints(dyn.damping, dyn.friction, dyn.delay, last_tau)
                if self.config.randomizes_joints else None)
      phys = self.physics.advance(phys, tau, qfrc, true_mass, joints)
      return (phys, self.sense(phys, mass), tau), (info["saturation"], sensed)

    (phys, arm, torque), (saturation, sensed) = jax.lax.scan(
        control_update, (state.physics, state.arm, state.torque), None,
        length=self.config.control_steps)
    if self.config.sense_contact_force:
      force = jnp.mean(sensed, axis=0)
    if self.config.dr_force_noise:
      force = force + self.config.dr_force_noise * jax.random.normal(
          jax.random.fold_in(state.key, 11), (3,))

    qpos, qvel = self.physics.qpos(phys), self.physics.qvel(phys)
    q = qpos[:robot.N_JOINTS]
    healthy = (jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
               & jnp.all((q >= self._q_lo) & (q <= self._q_hi))
               & jnp.all(jnp.abs(qvel[:robot.N_JOINTS]) <= self._qd_max))

    key, k_cmd, k_reset = jax.random.split(state.key, 3)
    stepped = state.replace(physics=phys, arm=arm, obs=self._observe(arm), key=key,
                            steps=state.steps + 1, torque=torque)
    if self.config.excitation:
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
                            saturation=jnp.max(saturation))
    return new_state, transition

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
