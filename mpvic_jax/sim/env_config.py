"""The impedance environment's configuration (``EnvConfig``), validated on construction."""

from __future__ import annotations

import dataclasses

from mpvic_jax import platform as platform_lib
from mpvic_jax._checks import as_config, require_float, require_positive_int
from mpvic_jax.sim import franky_law, robot
from mpvic_jax.sim import physics as physics_lib

# A state counts as diverged beyond these margins (joint limits are soft constraints in MuJoCo).
JOINT_LIMIT_MARGIN = 0.1  # rad
VELOCITY_LIMIT_FACTOR = 3.0  # x the arm's qd_max
# m/s: a scene object (a free body's or a slide joint's linear speed) faster than this has been
# launched by a contact blow-up; 3 s of free fall, 30x what the hand pushes or drops objects at.
OBJECT_SPEED_LIMIT = 30.0
CONTROLLERS = ("vic", "franky")
TICK = 0.001  # s, franky's control period (and franky-sim's physics step)
# The model's period on the paper's robot (5 Hz), and the robot loop's plan time at it (deploy
# run's median latency with the real-robot preset, docs/journal/robot.md).
ROBOT_ENV_DT = 0.2
ROBOT_PLAN_LATENCY = 0.006
PUSH_POINTS = ("tcp", "hand")


@dataclasses.dataclass(frozen=True)
class Excitation:
  """The model-learning excitation (validated on construction).

  Attributes:
    enabled: resample force and target after every step (model learning); off, the force and
      target stay what the caller sets (the tasks).
    force_range: N, the force bound (force ~ U[-r, r]^3).
    target_range: m, the target bound around home.
    rest_start, rest_stay: quiet phases: after an excited step the next one is quiet (no force,
      target at home) with probability ``rest_start``; after a quiet step it stays quiet with
      probability ``rest_stay`` (phases of 1 / (1 - rest_stay) steps on average). The paper's
      excitation has none (0, 0): its data then hold almost no robot at rest, where the tasks
      start.
  """
  enabled: bool = True
  force_range: float = 20.0
  target_range: float = 0.1
  rest_start: float = 0.0
  rest_stay: float = 0.0

  def __post_init__(self):
    if not isinstance(self.enabled, bool):
      raise ValueError(f"excitation.enabled={self.enabled!r} must be a bool")
    for name in ("force_range", "target_range"):
      require_float(f"excitation.{name}", getattr(self, name), 0.0)
    require_float("excitation.rest_start", self.rest_start, 0.0, 1.0)
    require_float("excitation.rest_stay", self.rest_stay, 0.0, 0.99)

  def __bool__(self):
    raise TypeError("an Excitation is no bool: read its .enabled")


@dataclasses.dataclass(frozen=True)
class FrankyTracker:
  """franky's tracker settings as the robot side sets them (``controller='franky'`` only;
  validated on construction, the latency against the env's periods by ``EnvConfig``).

  Attributes:
    stiffness_latency: s into each step at which the new stiffness and target reach the tracker
      (the robot loop's plan time; a multiple of control_dt).
    stiffness_rate: N/m per s, the fastest the set stiffness may change on an axis, as the robot
      side limits it (``franka.arm_config.ArmConfig.stiffness_rate``; None: no limit).
    rotational_stiffness, gains_time_constant, joint_limit_margin: ``ArmConfig``'s fields of
      those names.
  """
  stiffness_latency: float = 0.0
  stiffness_rate: float | None = None
  rotational_stiffness: float = franky_law.ROTATIONAL_STIFFNESS
  gains_time_constant: float = franky_law.GAINS_TIME_CONSTANT
  joint_limit_margin: float = franky_law.JOINT_LIMIT_MARGIN

  def __post_init__(self):
    require_float("tracker.stiffness_latency", self.stiffness_latency, 0.0, unit=" (s)")
    if self.stiffness_rate is not None:
      require_float("tracker.stiffness_rate", self.stiffness_rate, 0.0, low_open=True,
                    unit=" (N/m per s)")
    require_float("tracker.rotational_stiffness", self.rotational_stiffness, 0.0, 300.0,
                  low_open=True, unit=" (N m/rad)")
    require_float("tracker.gains_time_constant", self.gains_time_constant, 0.0, 1.0,
                  low_open=True, unit=" (s)")
    require_float("tracker.joint_limit_margin", self.joint_limit_margin, 0.0, 0.5,
                  unit=" (rad)")


@dataclasses.dataclass(frozen=True)
class DomainRandomisation:
  """Domain randomisation of the arm, drawn per robot at ``reset`` (``EnvState.dynamics``, kept
  through divergence resets) from the reset key's own stream (validated on construction; the
  env checks ``delay`` against its ``control_dt``).

  Attributes:
    link_mass: each link's mass x U[1 - r, 1 + r], r in [0, 0.9].
    damping, friction: joint damping U[lo, hi] N m s/rad and dry friction U[lo, hi] N m per joint
      ((lo, hi) pairs; None: the model's own).
    delay: s, an actuation delay of whole physics steps in [0, delay] (at most control_dt): each
      new torque waits, the last one acting meanwhile.
    force_noise: N, the standard deviation of Gaussian noise, drawn per step and axis, on the
      force reading a transition records (the controller still compensates the applied force).
    joint_scale: relative to the arm's own model (a robot prior, whose arm has per-joint
      friction): each joint's damping and friction x U[lo, hi] (drawn apart; not with
      ``damping`` / ``friction``).
    payload: kg, U[0, payload] at the hand that the controller does not know.
    force_bias: N, a constant bias U[-b, b] per axis on the force each transition records.
  The controller keeps the nominal model (it senses the mass matrix and gravity with the model's
  masses) while the physics uses the drawn one, as a real robot's controller does.
  """
  link_mass: float = 0.0
  damping: tuple[float, float] | None = None
  friction: tuple[float, float] | None = None
  delay: float = 0.0
  force_noise: float = 0.0
  joint_scale: tuple[float, float] | None = None
  payload: float = 0.0
  force_bias: float = 0.0

  def __post_init__(self):
    require_float("randomisation.link_mass", self.link_mass, 0.0, 0.9,
                  unit=" (a fraction of each mass)")
    for name, unit in (("damping", " N m s/rad"), ("friction", " N m"),
                       ("joint_scale", " (a factor)")):
      value = getattr(self, name)
      if isinstance(value, list):  # as read back from a run's config.json
        object.__setattr__(self, name, value := tuple(value))
      if value is not None:
        _range(f"randomisation.{name}", value, unit)
    if self.joint_scale is not None and (self.damping is not None or self.friction is not None):
      raise ValueError("randomisation.joint_scale scales the model's own joints: give it without "
                       "damping and friction")
    require_float("randomisation.payload", self.payload, 0.0, 3.0, unit=" (kg)")
    require_float("randomisation.force_bias", self.force_bias, 0.0, 20.0, unit=" (N)")
    require_float("randomisation.delay", self.delay, 0.0, unit=" (s)")
    require_float("randomisation.force_noise", self.force_noise, 0.0, unit=" N")

  @property
  def draws(self) -> bool:
    """Whether ``reset`` draws each robot's arm (any setting on)."""
    return bool(self.link_mass or self.payload or self.force_bias or self.randomizes_joints)

  @property
  def randomizes_joints(self) -> bool:
    """Whether each robot has its own joint damping, friction or actuation delay."""
    return (self.damping is not None or self.friction is not None
            or self.joint_scale is not None or self.delay > 0.0)


@dataclasses.dataclass(frozen=True)
class Physics:
  """MuJoCo's settings and the engine that steps it (validated on construction).

  Attributes:
    dt: MuJoCo's timestep, s (<= 0.002 as the design asks).
    backend: 'auto' (the C engine on a CPU platform, MJX elsewhere), 'mjx' or 'c'.
    solver_iterations, ls_iterations: MuJoCo's constraint-solver / line-search iterations. Free
      space has only joint limits, for which 1 / 4 suffices (and is faster in MJX than 4 / 8);
      raise them for contact-rich scenes.
    platform: whose program structure to build (``platform.PLATFORMS``; None: JAX's default
      backend): 'auto' physics is the C engine on 'cpu' and MJX elsewhere, and on 'cpu' MJX
      robots step one after another (``ImpedanceEnv.batch_by_map``).
  """
  dt: float = 0.002
  backend: str = "auto"
  solver_iterations: int = 1
  ls_iterations: int = 4
  platform: str | None = None

  def __post_init__(self):
    require_float("physics.dt", self.dt, 0.0, 0.002, low_open=True, unit=" (seconds)")
    physics_lib.check_backend(self.backend, "physics.backend")  # resolved by the env
    platform_lib.check_platform(self.platform, "physics.platform")
    require_positive_int("physics.solver_iterations", self.solver_iterations)
    require_positive_int("physics.ls_iterations", self.ls_iterations)


@dataclasses.dataclass(frozen=True)
class Arm:
  """Which arm the simulation models, and where it starts (validated on construction).

  Attributes:
    name: ``robot.ARMS``: 'panda' (the paper's) or 'fr3' (the stand-in's arm).
    home: (7,) rad, the arm's home joints (None: the scene's home for the Panda, the arm's own
      home otherwise); a robot prior's home is also where the robot side starts.
  """
  name: str = "panda"
  home: tuple[float, ...] | None = None

  def __post_init__(self):
    robot.check_arm_name(self.name, "arm.name")
    if isinstance(self.home, list):  # as read back from a run's config.json
      object.__setattr__(self, "home", tuple(self.home))
    robot.check_home(self.name, self.home, "arm.home")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Static configuration of the impedance environment (validated on construction).

  Attributes:
    scene: a key of ``robot.SCENES``.
    num_envs: number of parallel robots for ``reset_batch``.
    physics: MuJoCo's timestep, solver and engine (``Physics``).
    arm: the arm and its home (``Arm``).
    control_dt: the controller's update period, s (the VIC's 100 Hz); a multiple of physics.dt.
    env_dt: model transition period, s (10 Hz); a multiple of control_dt.
    stiffness_min, stiffness_max: per-axis translational stiffness bounds, N/m.
    excitation: the model-learning excitation (``Excitation``; off for the tasks).
    sense_contact_force: report, in ``Transition.force`` (mean over the step's VIC updates), the
      applied force plus the force that contacts and equality constraints exert on the TCP,
      estimated from the arm's constraint torques (``controller.external_force_estimate``, as the
      Panda estimates its wrist force from joint torques). For the contact tasks. The VIC still
      compensates only the applied force: fed back into the inertia-shaping law, the estimate
      (one VIC update old) makes a rigid contact unstable whenever the arm's task inertia exceeds
      twice the apparent mass (loop gain Λ/M - 1 > 1).
    mass_bodies: names of bodies (e.g. ``"scene/cube"``) whose mass each robot carries in
      ``EnvState.body_mass`` (a task's object masses; the model's masses at ``reset``).
    randomisation: the arm's domain randomisation (``DomainRandomisation``; none by default).
    controller: 'vic' (the paper's VIC, ``controller.vic_torque``) or 'franky' (franky's
      Cartesian impedance tracker, ``franky_law``, as the robot runs it: needs
      control_dt = physics.dt = 0.001, franky's 1 kHz).
    push_at: where the applied force acts: 'tcp' (the paper's) or 'hand' (the hand body's
      centre of mass, where the stand-in pushes; the end effector's root body in a scene with
      a cup, tray or pusher).
    tracker: franky's tracker settings as the robot side sets them (``FrankyTracker``;
      'franky' only).
  """
  scene: str = "free_space"
  num_envs: int = 1
  physics: Physics = Physics()
  arm: Arm = Arm()
  control_dt: float = 0.01
  env_dt: float = 0.1
  stiffness_min: float = 0.0
  stiffness_max: float = 3000.0
  excitation: Excitation = Excitation()
  sense_contact_force: bool = False
  mass_bodies: tuple[str, ...] = ()
  randomisation: DomainRandomisation = DomainRandomisation()
  controller: str = "vic"
  push_at: str = "tcp"
  tracker: FrankyTracker = FrankyTracker()

  def __post_init__(self):
    robot.check_scene_name(self.scene)
    for name, cls in (("physics", Physics), ("arm", Arm), ("excitation", Excitation),
                      ("randomisation", DomainRandomisation), ("tracker", FrankyTracker)):
      object.__setattr__(self, name, as_config(name, getattr(self, name), cls))
    for name, allowed in (("controller", CONTROLLERS), ("push_at", PUSH_POINTS)):
      if getattr(self, name) not in allowed:
        raise ValueError(f"{name}={getattr(self, name)!r} is unknown; allowed: {list(allowed)}")
    require_positive_int("num_envs", self.num_envs)
    for name in ("control_dt", "env_dt"):
      require_float(name, getattr(self, name), 0.0, low_open=True, unit=" (seconds)")
    _ratio("control_dt", self.control_dt, "physics.dt", self.physics.dt)
    _ratio("env_dt", self.env_dt, "control_dt", self.control_dt)
    for name in ("stiffness_min", "stiffness_max"):
      require_float(name, getattr(self, name), 0.0)
    if self.stiffness_min > self.stiffness_max:
      raise ValueError(f"stiffness_min={self.stiffness_min} must be <= "
                       f"stiffness_max={self.stiffness_max}")
    if self.stiffness_max <= 0:
      raise ValueError(f"stiffness_max={self.stiffness_max} must be > 0 N/m")
    if isinstance(self.mass_bodies, list):  # as read back from a run's config.json
      object.__setattr__(self, "mass_bodies", tuple(self.mass_bodies))
    if not isinstance(self.mass_bodies, tuple) or not all(
        isinstance(b, str) for b in self.mass_bodies):
      raise ValueError(f"mass_bodies={self.mass_bodies!r} must be a tuple of body names")
    require_float("randomisation.delay", self.randomisation.delay, 0.0, self.control_dt,
                  unit=f" s (at most control_dt={self.control_dt})")
    self._check_franky()

  def _check_franky(self) -> None:
    franky, tracker = self.controller == "franky", self.tracker
    if franky and (abs(self.control_dt - 0.001) > 1e-12 or abs(self.physics.dt - 0.001) > 1e-12):
      raise ValueError(f"controller='franky' runs at franky's 1 kHz: control_dt="
                       f"{self.control_dt} and physics.dt={self.physics.dt} must both be 0.001 s")
    require_float("tracker.stiffness_latency", tracker.stiffness_latency, 0.0,
                  self.env_dt - self.control_dt, unit=" s (less than env_dt)")
    if not franky and (tracker.stiffness_latency or tracker.stiffness_rate is not None):
      raise ValueError("tracker.stiffness_latency and tracker.stiffness_rate model franky's "
                       "tracker: they need controller='franky'")
    if franky and tracker.stiffness_latency:
      _ratio("tracker.stiffness_latency", tracker.stiffness_latency, "control_dt",
             self.control_dt)

  def with_backend(self, backend: str, **changes) -> EnvConfig:
    """This config stepped by ``backend`` ('auto', 'mjx' or 'c'), with ``changes`` to its other
    fields (e.g. ``num_envs=1`` for one robot's planning)."""
    return dataclasses.replace(self, physics=dataclasses.replace(self.physics, backend=backend),
                               **changes)

  @property
  def randomized(self) -> bool:
    """Whether ``reset`` draws each robot's arm (any of ``randomisation``'s)."""
    return self.randomisation.draws

  @property
  def randomizes_joints(self) -> bool:
    """Whether each robot has its own joint damping, friction or actuation delay."""
    return self.randomisation.randomizes_joints

  @property
  def substeps(self) -> int:
    """Physics steps per VIC update."""
    return round(self.control_dt / self.physics.dt)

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


ROBOT_PRIORS = ("fr3",)


def robot_prior(name: str) -> dict:
  """The ``EnvConfig`` fields of a prior for a robot driven by ``mpvic_jax.franka``: ``'fr3'``,
  the FR3 under franky's tracker at 1 kHz as the robot side runs it (5 Hz steps, the push at the
  hand, the new stiffness after the plan's latency and rate-limited as ``ArmConfig`` limits it,
  the excitation's targets at home as the fine-tuning's)."""
  if name not in ROBOT_PRIORS:
    raise ValueError(f"robot_prior={name!r} is unknown; allowed: {list(ROBOT_PRIORS)}")
  return dict(arm=Arm("fr3"), controller="franky", physics=Physics(dt=TICK), control_dt=TICK,
              env_dt=ROBOT_ENV_DT, push_at="hand", excitation=Excitation(target_range=0.0),
              tracker=FrankyTracker(stiffness_latency=ROBOT_PLAN_LATENCY,
                                    stiffness_rate=franky_law.STIFFNESS_RATE))

