"""The evaluation tasks' settings: ``TaskConfig`` and the per-task data (scenes, goals, fixed
axes, dropped objects). The tasks themselves are described in ``mpvic_jax.tasks``."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from mpvic_jax._checks import require_float
from mpvic_jax.planning import mpc
from mpvic_jax.sim.env import EnvConfig

TASKS = ("a", "b", "c", "d", "e")
SCENES = {"a": "free_space", "b": "cup_drop", "c": "push", "d": "tray", "e": "drawer"}
# Tasks c and e move the target from home to GOALS (m, relative to home) from rest_s on.
GOALS = {"c": (0.1, 0.1, 0.0), "e": (-0.15, 0.0, 0.0)}
FIXED_STIFFNESS = {"c": (None, None, 1000.0)}  # N/m per axis, None = chosen by the controller
# N m: the tasks whose cost relaxes R while the arm works against a contact, the push and the pull
# (TaskConfig.work_scale); inf elsewhere (the paper's constant R). docs/tasks.md, "Compliance that
# fades with the work against the contact".
WORK_SCALES = {"c": 3e-5, "e": 3e-5}
PUSHED_BODY, DRAWER_JOINT = "scene/cube", "scene/drawer_slide"
# The objects tasks b and d add, in order (b: balls of 0.1, 0.25, 0.5, 1.0 kg into the cup; d:
# boxes of 0.2, 0.4, 0.6, 0.8 kg onto the tray, one per quadrant).
DROPPED_BODIES = {"b": ("scene/ball0", "scene/ball1", "scene/ball2", "scene/ball3"),
                  "d": ("scene/box0", "scene/box1", "scene/box2", "scene/box3")}
DROP_SPOTS = {"b": ((0.0, 0.0),) * 4,
              "d": ((0.07, 0.07), (-0.07, 0.07), (-0.07, -0.07), (0.07, -0.07))}  # m from the TCP
DROP_HEIGHTS = {"b": (0.5, 1.0), "d": (0.05, 0.1)}  # m above the TCP
OBSERVATION_SIZE = 12


@dataclasses.dataclass(frozen=True)
class TaskConfig:
  """One task and its schedule (validated on construction).

  Attributes:
    task: a name in ``TASKS``.
    duration: episode length, s (a whole number of 10 Hz env steps).
    alpha_r: compliance weight α_R of the cost (eq. (7)).
    q_linear: 1/m; the state weight grows as 1 + q_linear ‖δp‖ (the paper's Q "linear in ‖δs‖"
      for reference-tracking tasks; ``mpc.TrackingCostParams``); 0: constant Q.
    work_scale: N m, > 0; R_i fades as 1 / (1 + (|f_i δp_i| / work_scale)²)
      (``mpc.TrackingCostParams.work_scale``); inf: constant R; None: the task's
      (``WORK_SCALES``: c and e 3e-5, else inf).
    force_amplitude: A, N.
    force_noise: n, N (uniform noise in [-n, n] per step and axis).
    force_frequency: ν, Hz.
    rest_s: time without external force at the start, s.
    random_phase: draw the wave's phase per trial and axis (else 0).
    drop_interval: task b, s between drops (the first at drop_interval).
    drop_height: tasks b and d, (low, high) m: each object starts at rest this far above the
      TCP (uniform per trial and drop), within ±1 cm of its spot; None: b 0.5–1.0, d 0.05–0.1.
    target_ramp_s: tasks c and e, s the target takes from home to ``GOALS`` (minimum jerk,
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
    if self.task not in TASKS:
      raise ValueError(f"task={self.task!r} is unknown; allowed: {TASKS}")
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
                  self.duration - self.rest_s if self.task in GOALS else math.inf,
                  unit=" (seconds; the path must end within the episode)")
    if not (len(self.object_mass) == 2 and all(math.isfinite(m) for m in self.object_mass)
            and 0.0 < self.object_mass[0] <= self.object_mass[1]):
      raise ValueError(f"object_mass={self.object_mass} must be (low, high) with "
                       f"0 < low <= high, kg")
    if not isinstance(self.env, EnvConfig):
      raise ValueError(f"env={self.env!r} must be an EnvConfig")
    steps = self.duration / self.env.env_dt
    if abs(steps - round(steps)) > 1e-6:
      raise ValueError(f"duration={self.duration} must be a whole number of env_dt="
                       f"{self.env.env_dt} s steps")

  @property
  def steps(self) -> int:
    """Env steps per episode."""
    return round(self.duration / self.env.env_dt)

  @property
  def scene(self) -> str:
    return SCENES[self.task]

  @property
  def quiet_s(self) -> float:
    """Time before the first disturbance (force, drop or command), s."""
    return self.drop_interval if self.task in DROPPED_BODIES else self.rest_s

  @property
  def fixed_stiffness(self) -> tuple[float | None, ...] | None:
    """Per-axis stiffness the task holds (N/m; None = free), or None when all are free."""
    return FIXED_STIFFNESS.get(self.task)

  def robot_config(self) -> EnvConfig:
    """The robot's ``EnvConfig`` for this task."""
    env = dataclasses.replace(self.env, scene=self.scene, num_envs=1, excitation=False)
    if self.task != "a":
      env = dataclasses.replace(env, sense_contact_force=True,
                                solver_iterations=max(env.solver_iterations, 4),
                                ls_iterations=max(env.ls_iterations, 8))
    if self.task == "c":
      env = dataclasses.replace(env, mass_bodies=(PUSHED_BODY,))
    return env

  @property
  def cost_work_scale(self) -> float:
    """The cost's ``work_scale``, N m: the config's, else the task's (``WORK_SCALES``)."""
    if self.work_scale is not None:
      return self.work_scale
    return WORK_SCALES.get(self.task, math.inf)

  def cost_params(self) -> mpc.TrackingCostParams:
    return mpc.TrackingCostParams(alpha_r=jnp.float32(self.alpha_r),
                                  q_linear=jnp.float32(self.q_linear),
                                  work_scale=jnp.float32(self.cost_work_scale))
