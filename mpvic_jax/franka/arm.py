"""A Franka (or the stand-in robot) driven through franky-control: the state the model uses, and
stiffness and target applied through franky's own Cartesian impedance controller.

``FrankaArm(ArmConfig(address="172.16.0.2"))`` connects (``franky.Robot``); ``reading()`` is the
model's view of the arm: the robot's clock (s), the TCP position relative to where the arm was
at connection (m) and its measured velocity J(q) dq (m/s), and the wrist force (N: the robot's own estimate
``O_F_ext_hat_K``, or the stand-in's reading). ``impedance(stiffness)`` starts
``franky.CartesianImpedanceTracker`` (its 1 kHz loop is C++; Python only sets its gains and
target) and ``ImpedanceSession.apply(stiffness, target)`` changes both with the safety limits
of ``ArmConfig``: stiffness clipped to [stiffness_min, stiffness_max] and rate-limited, the target
clipped to a box around home, the joints kept off their limits by franky's own soft joint-limit
torques (the limits the robot reports in its URDF); ``check_limits`` stops the arm compliantly
and raises ``ForceLimitError`` when the wrist force exceeds ``force_limit``, ``WorkspaceError``
when the measured TCP leaves the target box by more than ``workspace_margin``. Pace a model-rate loop
with ``wait_until`` on the robot's clock: the stand-in's runs at its own pace, not the wall
clock's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
import time
from typing import NamedTuple

import numpy as np

from mpvic_jax._checks import require_float
from mpvic_jax.sim import franky_law, robot

FORCE_SOURCES = ("robot", "standin")
# N/m: the highest translational stiffness libfranka's Cartesian impedance accepts.
ROBOT_STIFFNESS_LIMIT = 3000.0


@dataclasses.dataclass(frozen=True)
class ArmConfig:
  """How the arm is reached and what it may do (validated on construction, before any motion).

  Attributes:
    address: the robot's (FCI) address; the stand-in's loopback address for franky-sim.
    stiffness_min, stiffness_max: N/m per axis; ``apply`` clips to them (max at most
      ``ROBOT_STIFFNESS_LIMIT``).
    stiffness_rate: N/m per s, the fastest the stiffness may change on an axis.
    rotational_stiffness: N m/rad, held constant.
    workspace: m, the target stays within this box (per axis) around home.
    workspace_margin: m, a measured TCP this far outside the target box (on any axis) stops the
      motion (``WorkspaceError``): a push or a fault that carries the arm off.
    force_source: the wrist force: 'robot' (``O_F_ext_hat_K``, a real Franka) or 'standin'
      (the stand-in's readings, ``standin.ForceReader``).
    realtime: require a real-time kernel (franky's ``RealtimeConfig.Enforce``); off for
      franky-sim and machines without one.
    force_limit: N, a wrist force of larger norm stops the motion (``ForceLimitError``).
    collision_force, collision_torque: the robot's own 1 kHz reflex (franky's collision
      behaviour): a contact force above ``collision_force`` N or a joint torque above
      ``collision_torque`` N m stops the arm. At least ``force_limit``, so the compliant stop
      comes first (franky's 30 N default would stop a hand push before the 60 N limit).
    joint_limit_margin: rad, franky's tracker pushes a joint back once it is this close to its
      limit (``joint_limit_activation_distance``); 0: off.
    gains_time_constant: s, franky's tracker moves the stiffness to each new setting with this
      first-order time constant (franky's default 0.1 s: half of a 5 Hz step).
    home_joints: (7,) rad, where ``go_home`` moves the arm and the home the readings and targets
      are relative to after it (``prior_home``: a robot prior's home); None: where the arm was
      at connection.
  """
  address: str
  stiffness_min: float = 0.0
  stiffness_max: float = 3000.0
  stiffness_rate: float = franky_law.STIFFNESS_RATE
  rotational_stiffness: float = franky_law.ROTATIONAL_STIFFNESS
  workspace: float = 0.15
  workspace_margin: float = 0.05
  force_source: str = "robot"
  realtime: bool = False
  force_limit: float = 60.0
  collision_force: float = 100.0
  collision_torque: float = 40.0
  joint_limit_margin: float = franky_law.JOINT_LIMIT_MARGIN
  gains_time_constant: float = franky_law.GAINS_TIME_CONSTANT
  home_joints: tuple[float, ...] | None = None

  def __post_init__(self):
    if self.home_joints is not None:
      home = tuple(float(q) for q in self.home_joints)
      if len(home) != 7 or not all(np.isfinite(home)):
        raise ValueError(f"home_joints={self.home_joints!r} must be 7 finite joint angles (rad)")
      object.__setattr__(self, "home_joints", home)
    if not isinstance(self.address, str) or not self.address:
      raise ValueError(f"address={self.address!r} must be the robot's host name or IP address")
    require_float("stiffness_max", self.stiffness_max, 0.0, ROBOT_STIFFNESS_LIMIT,
                  low_open=True, unit=" (N/m; the robot's limit)")
    require_float("stiffness_min", self.stiffness_min, 0.0, self.stiffness_max, unit=" (N/m)")
    require_float("stiffness_rate", self.stiffness_rate, 0.0, low_open=True, unit=" (N/m per s)")
    require_float("rotational_stiffness", self.rotational_stiffness, 0.0, 300.0,
                  low_open=True, unit=" (N m/rad)")
    require_float("workspace", self.workspace, 0.0, 0.5, low_open=True, unit=" (m)")
    require_float("workspace_margin", self.workspace_margin, 0.0, 0.3, low_open=True,
                  unit=" (m)")
    require_float("force_limit", self.force_limit, 0.0, 200.0, low_open=True, unit=" (N)")
    require_float("collision_force", self.collision_force, self.force_limit, 1000.0,
                  unit=" (N; from force_limit up)")
    require_float("collision_torque", self.collision_torque, 0.0, 100.0, low_open=True,
                  unit=" (N m)")
    require_float("joint_limit_margin", self.joint_limit_margin, 0.0, 0.5, unit=" (rad)")
    require_float("gains_time_constant", self.gains_time_constant, 0.0, 1.0, low_open=True,
                  unit=" (s)")
    if self.force_source not in FORCE_SOURCES:
      raise ValueError(f"force_source={self.force_source!r} must be one of {FORCE_SOURCES}")


def prior_home(env_config) -> tuple[float, ...] | None:
  """The home joints (rad) the robot side moves to for a prior explored with ``env_config``
  (``sim.env.EnvConfig``): a robot prior's (an arm other than the paper's Panda) home, its
  ``home`` or the arm's own; None for a Panda prior, whose home is the Panda simulation's (the
  robot then keeps where it was at connection)."""
  if env_config.arm == "panda":
    return None
  return tuple(env_config.home if env_config.home is not None else robot.ARMS[env_config.arm].home)


class Reading(NamedTuple):
  """The arm as the model sees it: ``time`` s (the robot's clock), ``position`` (3,) m of the TCP
  relative to home, ``velocity`` (3,) m/s, ``force`` (3,) N acting on the hand, ``measure``
  the stand-in scene's measure (the drawer's opening, m; NaN on a robot)."""
  time: float
  position: np.ndarray
  velocity: np.ndarray
  force: np.ndarray
  measure: float = float("nan")


class ForceLimitError(RuntimeError):
  """The wrist force exceeded ``ArmConfig.force_limit``; the arm was stopped compliantly."""


class WorkspaceError(RuntimeError):
  """The measured TCP left the workspace box by more than ``ArmConfig.workspace_margin``; the
  arm was stopped compliantly."""


def joint_limits(urdf: str) -> tuple[np.ndarray, np.ndarray] | None:
  """(lower, upper) (7,) rad of the arm's revolute joints 1-7 in the robot's URDF, or None."""
  found = {}
  for name, attrs in re.findall(r'<joint\s+name="[^"]*?joint(\d)"\s+type="revolute".*?<limit'
                                r'([^>]*)>', urdf, re.S):
    lower, upper = re.search(r'lower="([^"]+)"', attrs), re.search(r'upper="([^"]+)"', attrs)
    if lower and upper:
      found[int(name)] = (float(lower.group(1)), float(upper.group(1)))
  if sorted(found) != list(range(1, 8)):
    return None
  return tuple(np.asarray([found[i][j] for i in range(1, 8)]) for j in (0, 1))


class FrankaArm:
  """The connected arm (see the module doc). ``force_reader``: the stand-in's readings
  (``standin.ForceReader``), required with ``force_source='standin'``."""

  def __init__(self, config: ArmConfig, force_reader=None):
    import franky  # pylint: disable=import-outside-toplevel
    if config.force_source == "standin" and force_reader is None:
      raise ValueError("force_source='standin' needs the stand-in's force_reader")
    self.config, self._franky, self._force_reader = config, franky, force_reader
    realtime = franky.RealtimeConfig.Enforce if config.realtime else franky.RealtimeConfig.Ignore
    try:
      self.robot = franky.Robot(config.address, realtime_config=realtime,
                                default_force_threshold=config.collision_force,
                                default_torque_threshold=config.collision_torque)
      self.robot.recover_from_errors()
      pose = self.robot.current_pose.end_effector_pose
    except Exception as err:  # libfranka raises its own types for an unreachable robot
      raise ConnectionError(f"cannot reach the robot at address={config.address!r} "
                            f"({type(err).__name__}: {err}); check the address and that the "
                            f"robot (or `python -m mpvic_jax.franka.standin`) is up") from err
    self.home = np.asarray(pose.translation, float).reshape(3)
    self.orientation = np.asarray(pose.quaternion, float).reshape(4)
    self.home_joints = (np.asarray(config.home_joints, float) if config.home_joints is not None
                        else np.asarray(self.robot.current_joint_positions, float).reshape(7))
    self.joint_limits = joint_limits(self.robot.model_urdf)
    if self.joint_limits is None and config.joint_limit_margin > 0:
      raise ConnectionError(f"the robot at {config.address!r} reports no joint limits in its "
                            f"URDF; set joint_limit_margin=0 to run without franky's soft limits")
    if self.joint_limits is not None and (np.any(self.home_joints < self.joint_limits[0]) or
                                          np.any(self.home_joints > self.joint_limits[1])):
      raise ValueError(f"home_joints={tuple(np.round(self.home_joints, 4))} lie outside the "
                       f"robot's joint limits [{np.round(self.joint_limits[0], 4).tolist()}, "
                       f"{np.round(self.joint_limits[1], 4).tolist()}]")

  def time(self) -> float:
    """The robot's clock, s."""
    return float(self.robot.state.time.to_sec())

  def reading(self) -> Reading:
    """The arm now, from one robot state: the TCP's position (``O_T_EE``) and its measured
    velocity J(q) dq (the robot model's end-effector Jacobian; franky's Cartesian velocity is
    libfranka's commanded ``O_dP_EE_c``, not the motion under torque control)."""
    state = self.robot.state
    pose = np.asarray(state.O_T_EE.translation, float).reshape(3)
    jacobian = np.asarray(self.robot.model.zero_jacobian(self._franky.Frame.EndEffector, state),
                          float).reshape(6, 7)
    velocity = jacobian[:3] @ np.asarray(state.dq, float).reshape(7)
    measure = float("nan")
    if self.config.force_source == "standin":
      _, force, measure = self._force_reader.latest()
    else:  # the robot's estimate of the force the environment exerts on it
      force = np.asarray(state.O_F_ext_hat_K, float).reshape(6)[:3]
    return Reading(float(state.time.to_sec()), pose - self.home, velocity, np.asarray(force),
                   measure)

  def go_home(self, speed: float = 0.1) -> None:
    """Moves the joints to ``home_joints`` (franky's ``JointMotion`` at ``speed`` of the robot's
    dynamics limits; no impedance session may be open); the TCP there is then the home the
    readings and targets are relative to."""
    self.robot.relative_dynamics_factor = speed
    self.robot.move(self._franky.JointMotion(self.home_joints))
    pose = self.robot.current_pose.end_effector_pose
    self.home = np.asarray(pose.translation, float).reshape(3)
    self.orientation = np.asarray(pose.quaternion, float).reshape(4)

  def wait_until(self, t: float, timeout: float = 60.0) -> float:
    """Blocks until the robot's clock reaches ``t`` s; returns the clock then. Raises
    ``TimeoutError`` when it has not after ``timeout`` s of wall clock (a stalled robot)."""
    deadline = time.monotonic() + timeout
    while (now := self.time()) < t:
      if time.monotonic() > deadline:
        raise TimeoutError(f"the robot's clock stayed at {now:.3f} s, short of {t:.3f} s")
      time.sleep(0.0005)
    return now

  @contextlib.contextmanager
  def impedance(self, stiffness):
    """An ``ImpedanceSession`` holding home with ``stiffness`` (3,) N/m (clipped to the limits);
    on leaving, the tracker stops."""
    session = ImpedanceSession(self, stiffness)
    try:
      yield session
    finally:
      session.close()


class ImpedanceSession:
  """franky's Cartesian impedance tracker on the arm, with the ``ArmConfig`` limits applied to
  every change."""

  def __init__(self, arm: FrankaArm, stiffness):
    self.arm, c = arm, arm.config
    self.stiffness = np.clip(np.asarray(stiffness, float), c.stiffness_min, c.stiffness_max)
    self.target = np.zeros(3)
    self._time = arm.time()
    limits = {}
    if c.joint_limit_margin > 0:
      limits = {"lower_joint_limits": arm.joint_limits[0],
                "upper_joint_limits": arm.joint_limits[1],
                "joint_limit_activation_distance": c.joint_limit_margin}
    self.tracker = arm._franky.CartesianImpedanceTracker(
        arm.robot, gains=self._gains(self.stiffness), gains_time_constant=c.gains_time_constant,
        **limits)

  def _gains(self, stiffness: np.ndarray):
    rot = self.arm.config.rotational_stiffness
    return self.arm._franky.CartesianImpedanceGains.diagonal([*stiffness, rot, rot, rot])

  def apply(self, stiffness, target) -> np.ndarray:
    """Sets stiffness (3,) N/m and target (3,) m relative to home, within the limits; returns
    the stiffness applied (the target set is ``self.target``)."""
    c, now = self.arm.config, self.arm.time()
    wanted = np.asarray(stiffness, float)
    if not np.all(np.isfinite(wanted)):
      wanted = self.stiffness  # a non-finite plan keeps the last stiffness
    step = c.stiffness_rate * max(now - self._time, 0.0)
    applied = np.clip(np.clip(wanted, self.stiffness - step, self.stiffness + step),
                      c.stiffness_min, c.stiffness_max)
    target = np.clip(np.nan_to_num(np.asarray(target, float)), -c.workspace, c.workspace)
    self._command(applied, target, now)
    return applied

  def _command(self, stiffness: np.ndarray, target: np.ndarray, now: float) -> None:
    """Sends stiffness (3,) N/m and target (3,) m relative to home (both within the limits)
    to the tracker and keeps them as the last command, at robot time ``now``."""
    self.tracker.set_gains(gains=self._gains(stiffness))
    self.tracker.set_target(self.arm._franky.Affine(self.arm.home + target, self.arm.orientation))
    self.stiffness, self.target, self._time = stiffness, target, now

  def hold(self, stiffness) -> None:
    """Between episodes: the target at home and stiffness (3,) N/m (clipped to the limits) set
    at once, not rate-limited (franky's tracker moves to it over its ``gains_time_constant``),
    so the arm stays near home whatever pushes it while nothing plans."""
    c = self.arm.config
    self._command(np.clip(np.asarray(stiffness, float), c.stiffness_min, c.stiffness_max),
                  np.zeros(3), self.arm.time())

  def check_limits(self, reading: Reading) -> None:
    """``check_force``, then raises ``WorkspaceError`` after ``soften`` if ``reading``'s TCP is
    more than ``workspace_margin`` outside the workspace box (or not finite)."""
    self.check_force(reading)
    c = self.arm.config
    reach = float(np.max(np.abs(reading.position)))
    if not np.isfinite(reach) or reach > c.workspace + c.workspace_margin:
      self.soften(reading)
      raise WorkspaceError(f"the TCP reached {reach:.3f} m from home on an axis at robot time "
                           f"{reading.time:.2f} s, past the {c.workspace:g} m workspace plus its "
                           f"{c.workspace_margin:g} m margin; the arm was stopped compliantly "
                           f"(stiffness {c.stiffness_min:g} N/m at the pose it was carried to)")

  def check_force(self, reading: Reading) -> None:
    """Raises ``ForceLimitError`` after ``soften`` if ``reading``'s force is over the limit."""
    norm, limit = float(np.linalg.norm(reading.force)), self.arm.config.force_limit
    if not np.isfinite(norm) or norm > limit:
      self.soften(reading)
      raise ForceLimitError(f"the wrist force reached {norm:.1f} N at robot time "
                            f"{reading.time:.2f} s, over force_limit={limit:g} N; the arm was "
                            f"stopped compliantly (stiffness {self.arm.config.stiffness_min:g} "
                            f"N/m at the pose it was pushed to)")

  def soften(self, reading: Reading) -> None:
    """Stops the motion compliantly: the target where the arm is, the stiffness at its minimum
    (no rate limit on the way down), then the tracker stops."""
    c, franky = self.arm.config, self.arm._franky
    with contextlib.suppress(Exception):  # stopped by a reflex already: nothing to soften
      self.tracker.set_target(franky.Affine(self.arm.home + reading.position,
                                            self.arm.orientation))
      self.tracker.set_gains(gains=self._gains(np.full(3, c.stiffness_min)))
      self.arm.wait_until(reading.time + 3 * c.gains_time_constant, timeout=2.0)  # K settles
    self.close()

  def close(self) -> None:
    with contextlib.suppress(Exception):  # already stopped by a reflex: nothing to stop
      self.tracker.stop()
