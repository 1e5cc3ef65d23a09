"""What the evaluation tasks are: ``TaskSpec`` (a task's scene, goal, fixed axes, objects) and its
registry ``SPECS``, and ``TaskConfig`` (one task's schedule and cost weights). The tasks
themselves are described in ``mpvic_jax.tasks``."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from mpvic_jax._checks import as_config, require_float
from mpvic_jax.planning import mpc
from mpvic_jax.sim.env import EnvConfig

OBSERVATION_SIZE = 12


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  """What a task is, apart from its schedule's tunable numbers (``TaskConfig``).

  Attributes:
    name: the task's name (``TaskConfig.task``, ``--task``).
    scene: its ``sim.robot.SCENES`` scene.
    goal: m relative to home: the target moves there from ``rest_s`` on (a minimum-jerk path);
      None: the target stays at home.
    fixed_stiffness: per-axis stiffness the task holds (N/m; None = chosen by the controller),
      or None when all axes are free.
    work_scale: N m; the cost's compliance weight fades with the work held against the sensed
      force (``mpc.TrackingCostParams.work_scale``); inf: the paper's constant R.
    sense_contacts: the observed force adds the wrist force estimated from the arm's constraint
      torques (and contacts are solved with at least 4 / 8 iterations).
    dropped_bodies: free bodies that appear above the TCP, one every ``drop_interval`` s.
    drop_spots: m, (x, y) of each dropped body relative to the TCP.
    drop_heights: m, (low, high) of the dropped bodies above the TCP (``TaskConfig.drop_height``
      overrides it).
    mass_bodies: bodies whose mass is drawn per trial from ``TaskConfig.object_mass``.
    push_axes: the axes along which the task moves an object (its report's stiffness along the
      push).
    variants: (name, α_R) of each evaluation run of the task (``jobs.evaluate``).
  """
  name: str
  scene: str
  goal: tuple[float, float, float] | None = None
  fixed_stiffness: tuple[float | None, ...] | None = None
  work_scale: float = math.inf
  sense_contacts: bool = True
  dropped_bodies: tuple[str, ...] = ()
  drop_spots: tuple[tuple[float, float], ...] = ()
  drop_heights: tuple[float, float] = (0.5, 1.0)
  mass_bodies: tuple[str, ...] = ()
  push_axes: tuple[int, ...] = ()
  variants: tuple[tuple[str, float], ...] = ()

  def __post_init__(self):
    if not self.variants:
      object.__setattr__(self, "variants", ((self.name, 0.1),))
    if len(self.drop_spots) != len(self.dropped_bodies):
      raise ValueError(f"task {self.name!r}: drop_spots must give one (x, y) per dropped body")


# N m: the fade of the push and the pull (docs/journal/tasks.md, "Compliance that fades with the
# work
# against the contact").
CONTACT_WORK_SCALE = 3e-5
# The built-in tasks (the module doc of ``mpvic_jax.tasks``); ``tasks.register`` adds more.
SPECS: dict[str, TaskSpec] = {spec.name: spec for spec in (
    TaskSpec("a", "free_space", sense_contacts=False,
             variants=(("a_high", 0.1), ("a_low", 0.01))),
    TaskSpec("b", "cup_drop",
             dropped_bodies=("scene/ball0", "scene/ball1", "scene/ball2", "scene/ball3"),
             drop_spots=((0.0, 0.0),) * 4, drop_heights=(0.5, 1.0)),
    TaskSpec("c", "push", goal=(0.1, 0.1, 0.0), fixed_stiffness=(None, None, 1000.0),
             work_scale=CONTACT_WORK_SCALE, mass_bodies=("scene/cube",), push_axes=(0, 1)),
    TaskSpec("d", "tray", dropped_bodies=("scene/box0", "scene/box1", "scene/box2", "scene/box3"),
             drop_spots=((0.07, 0.07), (-0.07, 0.07), (-0.07, -0.07), (0.07, -0.07)),
             drop_heights=(0.05, 0.1)),
    TaskSpec("e", "drawer", goal=(-0.15, 0.0, 0.0), work_scale=CONTACT_WORK_SCALE,
             push_axes=(0,)),
)}
TASKS = tuple(SPECS)  # the built-in tasks' names


@dataclasses.dataclass(frozen=True)
class TaskConfig:
  """One task and its schedule (validated on construction).

  Attributes:
    task: a name in ``SPECS`` (the built-in ``TASKS`` and any ``tasks.register`` added).
    duration: episode length, s (a whole number of 10 Hz env steps).
    alpha_r: compliance weight α_R of the cost (eq. (7)).
    q_linear: 1/m; the state weight grows as 1 + q_linear ‖δp‖ (the paper's Q "linear in ‖δs‖"
      for reference-tracking tasks; ``mpc.TrackingCostParams``); 0: constant Q.
    work_scale: N m, > 0; R_i fades as 1 / (1 + (|f_i δp_i| / work_scale)²)
      (``mpc.TrackingCostParams.work_scale``); inf: constant R; None: the task's
      (``TaskSpec.work_scale``: c and e 3e-5, else inf).
    force_amplitude: A, N.
    force_noise: n, N (uniform noise in [-n, n] per step and axis).
    force_frequency: ν, Hz.
    rest_s: time without external force at the start, s.
    random_phase: draw the wave's phase per trial and axis (else 0).
    drop_interval: task b, s between drops (the first at drop_interval).
    drop_height: tasks b and d, (low, high) m: each object starts at rest this far above the
      TCP (uniform per trial and drop), within ±1 cm of its spot; None: b 0.5–1.0, d 0.05–0.1.
    target_ramp_s: tasks c and e, s the target takes from home to their goal (minimum jerk,
      starting at ``rest_s``); 0: a step at ``rest_s``.
    object_mass: task c, (low, high) kg of the cube's mass, uniform per trial.
    env: the ``EnvConfig`` of the robot (its scene is the task's; ``excitation`` is turned off;
      tasks b-e sense contact forces and solve contacts with at least 4 / 8 iterations).
  """
  task: str = "a"
  duration: float = 10.0
  alpha_r: float = 0.1
  q_linear: float = 0.0
  work_scale: float | None = None
  force_amplitude: float = 10.0
  force_noise: float = 5.0
  force_frequency: float = 0.2
  rest_s: float = 1.0
  random_phase: bool = False
  drop_interval: float = 2.0
  drop_height: tuple[float, float] | None = None
  target_ramp_s: float = 1.0
  object_mass: tuple[float, float] = (0.5, 3.0)
  env: EnvConfig = EnvConfig()

  def __post_init__(self):
    if self.task not in SPECS:
      raise ValueError(f"task={self.task!r} is unknown; allowed: {tuple(SPECS)}")
    require_float("duration", self.duration, 0.0, low_open=True, unit=" (seconds)")
    require_float("alpha_r", self.alpha_r, 0.0)
    require_float("q_linear", self.q_linear, 0.0, unit=" (1/m)")
    if self.work_scale is not None:
      require_float("work_scale", self.work_scale, 0.0, low_open=True, allow_inf=True,
                    unit=" (N m), inf (constant R) or None (the task's)")
    require_float("force_amplitude", self.force_amplitude, 0.0, unit=" (N)")
    require_float("force_noise", self.force_noise, 0.0, unit=" (N)")
    require_float("force_frequency", self.force_frequency, 0.0, unit=" (Hz)")
    require_float("rest_s", self.rest_s, 0.0, self.duration, unit=" (seconds)")
    require_float("drop_interval", self.drop_interval, 0.0, low_open=True, unit=" (seconds)")
    if self.drop_height is not None and not (
        len(self.drop_height) == 2 and all(math.isfinite(h) for h in self.drop_height)
        and 0.04 <= self.drop_height[0] <= self.drop_height[1]):
      raise ValueError(f"drop_height={self.drop_height} must be (low, high) with "
                       f"0.04 <= low <= high, m")
    require_float("target_ramp_s", self.target_ramp_s, 0.0,
                  self.duration - self.rest_s if self.spec.goal is not None else math.inf,
                  unit=" (seconds; the path must end within the episode)")
    if not (len(self.object_mass) == 2 and all(math.isfinite(m) for m in self.object_mass)
            and 0.0 < self.object_mass[0] <= self.object_mass[1]):
      raise ValueError(f"object_mass={self.object_mass} must be (low, high) with "
                       f"0 < low <= high, kg")
    object.__setattr__(self, "env", as_config("env", self.env, EnvConfig))
    steps = self.duration / self.env.env_dt
    if abs(steps - round(steps)) > 1e-6:
      raise ValueError(f"duration={self.duration} must be a whole number of env_dt="
                       f"{self.env.env_dt} s steps")

  @property
  def steps(self) -> int:
    """Env steps per episode."""
    return round(self.duration / self.env.env_dt)

  @property
  def spec(self) -> TaskSpec:
    """The task's ``TaskSpec`` (``SPECS``)."""
    return SPECS[self.task]

  @property
  def scene(self) -> str:
    return self.spec.scene

  @property
  def quiet_s(self) -> float:
    """Time before the first disturbance (force, drop or command), s."""
    return self.drop_interval if self.spec.dropped_bodies else self.rest_s

  @property
  def fixed_stiffness(self) -> tuple[float | None, ...] | None:
    """Per-axis stiffness the task holds (N/m; None = free), or None when all are free."""
    return self.spec.fixed_stiffness

  @property
  def drop_range(self) -> tuple[float, float]:
    """m, (low, high) of the dropped bodies above the TCP: the config's, else the task's."""
    return self.drop_height or self.spec.drop_heights

  def robot_config(self) -> EnvConfig:
    """The robot's ``EnvConfig`` for this task."""
    env = dataclasses.replace(self.env, scene=self.scene, num_envs=1,
                              excitation=dataclasses.replace(self.env.excitation, enabled=False))
    if self.spec.sense_contacts:
      sim = env.physics
      env = dataclasses.replace(env, sense_contact_force=True, physics=dataclasses.replace(
          sim, solver_iterations=max(sim.solver_iterations, 4),
          ls_iterations=max(sim.ls_iterations, 8)))
    if self.spec.mass_bodies:
      env = dataclasses.replace(env, mass_bodies=self.spec.mass_bodies)
    return env

  @property
  def cost_work_scale(self) -> float:
    """The cost's ``work_scale``, N m: the config's, else the task's (``TaskSpec.work_scale``)."""
    if self.work_scale is not None:
      return self.work_scale
    return self.spec.work_scale

  def target_at(self, t) -> jnp.ndarray:
    """(3,) m relative to home, the target at ``t`` s after the episode's start: home, or with
    the spec's ``goal`` the minimum-jerk path 10τ³ - 15τ⁴ + 6τ⁵ there, τ = (t - rest_s) /
    target_ramp_s clipped to [0, 1] (a step at rest_s when the ramp is 0)."""
    if self.spec.goal is None:
      return jnp.zeros(3)
    t = t - self.rest_s
    if self.target_ramp_s > 0:
      tau = jnp.clip(t / self.target_ramp_s, 0.0, 1.0)
      progress = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    else:
      progress = (t >= -1e-6).astype(jnp.float32)
    return progress * jnp.asarray(self.spec.goal, jnp.float32)

  def cost_params(self) -> mpc.TrackingCostParams:
    return mpc.TrackingCostParams(alpha_r=jnp.float32(self.alpha_r),
                                  q_linear=jnp.float32(self.q_linear),
                                  work_scale=jnp.float32(self.cost_work_scale))
