"""A Franka (or the stand-in robot) driven through franky-control: the state the model uses, and
stiffness and target applied through franky's own Cartesian impedance controller.

``FrankaArm(ArmConfig(address="172.16.0.2"))`` connects (``franky.Robot``; errors recovered, the
payload told to the robot); ``reading()`` is the model's view of the arm from one robot state: the
robot's clock (s), the TCP position relative to home (m, ``O_T_EE``), its measured velocity
J(q) dq (m/s) and the force on the hand (N: the robot's estimate ``O_F_ext_hat_K`` in the sign of
``ArmConfig.force_sign``, less the offset ``calibrate_force`` measured at rest).
``impedance(stiffness)`` starts ``franky.CartesianImpedanceTracker`` (its 1 kHz loop is C++;
Python only sets its gains and target) with a 1 kHz reaction that stops it (franky's
``TorqueStopMotion``: a damping-only ramp) when the force estimate exceeds ``force_limit``.
``ImpedanceSession.apply(stiffness, target)`` changes both within ``ArmConfig``'s limits:
stiffness clipped to [stiffness_min, stiffness_max] and rate-limited, the target clipped to a
box around home, the joints kept off their limits by franky's soft joint-limit torques (the
limits the robot reports in its URDF; a Panda's libfranka serves none: its datasheet's).
``check_limits`` (every loop step) stops the arm compliantly and raises a ``stops.ArmStop``: the
robot out of control or in error (``RobotFaultError``, with the robot's errors and stored
exception), the force over the limit (``ForceLimitError``), the measured TCP past the workspace
box by more than ``workspace_margin`` (``WorkspaceError``). Pace a model-rate loop with
``wait_until`` on the robot's clock (the stand-in's runs at its own pace, not the wall clock's);
a clock that stops for ``stale_limit`` s raises ``StaleStateError``.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from typing import NamedTuple

import numpy as np

from mpvic_jax.franka import scheduling
from mpvic_jax.franka.arm_config import (  # noqa: F401  (re-exported: the arm's settings)
  PAYLOAD_LIMIT,
  ROBOT_STIFFNESS_LIMIT,
  STIFFNESS_FLOOR,
  ArmConfig,
  prior_home,
)
from mpvic_jax.franka.stops import (  # noqa: F401  (re-exported: the causes of a stop)
  ArmStop,
  ForceLimitError,
  RobotFaultError,
  StaleStateError,
  WorkspaceError,
)
from mpvic_jax.sim import robot

GRAVITY = 9.81  # m/s²
LOAD_HINT_FORCE = 1.0  # N down at rest: more is worth a note (load_hint)


class Reading(NamedTuple):
  """The arm as the model sees it: ``time`` s (the robot's clock), ``position`` (3,) m of the TCP
  relative to home, ``velocity`` (3,) m/s, ``force`` (3,) N acting on the hand, ``measure``
  the stand-in scene's measure (the drawer's opening, m; NaN on a robot), ``stiffness`` (3,) N/m
  the impedance session held when it was read (``runtime.run_loop`` sets it; None otherwise)."""
  time: float
  position: np.ndarray
  velocity: np.ndarray
  force: np.ndarray
  measure: float = float("nan")
  stiffness: np.ndarray | None = None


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


def errors_text(errors) -> str:
  """The flags set in a franky ``Errors`` (libfranka's error flags), comma-separated."""
  names = [n for n in dir(errors) if not n.startswith("_") and getattr(errors, n) is True]
  return ", ".join(names) or "none"


def _force_recorder(fired: list):
  """A franky reaction callback appending the force norm (N) of the state it fired at to
  ``fired``. It holds nothing else: franky keeps it with the motion, and a callback holding the
  arm would keep the robot's connection alive in a cycle through C++."""
  def record(state, *_):
    fired.append(float(np.linalg.norm(np.asarray(state.O_F_ext_hat_K, float).reshape(6)[:3])))
  return record


class FrankaArm:
  """The connected arm (see the module doc). ``scene_reader``: the stand-in's side channel
  (``standin.SceneReader``: the scene's measure, e.g. the drawer's opening), None on a real arm."""

  def __init__(self, config: ArmConfig, scene_reader=None):
    import franky  # pylint: disable=import-outside-toplevel
    self.config, self._franky, self._scene = config, franky, scene_reader
    self.force_offset = np.zeros(3)
    self.control_error = ""  # what franky's control thread stored in the last motion
    realtime = franky.RealtimeConfig.Enforce if config.realtime else franky.RealtimeConfig.Ignore
    try:
      with scheduling.kept_policy():  # libfranka's connection leaves this thread in real time
        self.robot = franky.Robot(config.address, realtime_config=realtime,
                                  default_force_threshold=config.collision_force,
                                  default_torque_threshold=config.collision_torque)
        self.robot.recover_from_errors()  # a reflex of the last run: the resume starts here
        if config.payload_mass > 0:
          self.robot.set_load(config.payload_mass, list(config.payload_com), [0.0] * 9)
      pose = self.robot.current_pose.end_effector_pose
    except Exception as err:  # libfranka raises its own types for an unreachable robot
      raise ConnectionError(f"cannot reach the robot at address={config.address!r} "
                            f"({type(err).__name__}: {err}); check the address and that the "
                            f"robot (or `python -m mpvic_jax.franka.standin`) is up") from err
    self.home = np.asarray(pose.translation, float).reshape(3)
    self.orientation = np.asarray(pose.quaternion, float).reshape(4)
    self.home_joints = (np.asarray(config.home_joints, float) if config.home_joints is not None
                        else np.asarray(self.robot.current_joint_positions, float).reshape(7))
    try:  # franky serves the URDF with libfranka >= 0.15 (FR3 firmware) only
      self.joint_limits = joint_limits(self.robot.model_urdf)
    except AttributeError:  # a Panda's older libfranka: its datasheet's limits
      self.joint_limits = robot.ARMS["panda"].repulsion_limits
    if self.joint_limits is None and config.joint_limit_margin > 0:
      raise ConnectionError(f"the robot at {config.address!r} reports no joint limits in its "
                            f"URDF; set joint_limit_margin=0 to run without franky's soft limits")
    if self.joint_limits is not None and (np.any(self.home_joints < self.joint_limits[0]) or
                                          np.any(self.home_joints > self.joint_limits[1])):
      raise ValueError(f"home_joints={tuple(np.round(self.home_joints, 4))} lie outside the "
                       f"robot's joint limits [{np.round(self.joint_limits[0], 4).tolist()}, "
                       f"{np.round(self.joint_limits[1], 4).tolist()}]")

  def close(self) -> None:
    """Drops the connection (libfranka serves one client at a time)."""
    self.robot = None

  def time(self) -> float:
    """The robot's clock, s."""
    return float(self.robot.state.time.to_sec())

  def raw_force(self, state=None) -> np.ndarray:
    """(3,) N on the hand from the robot's estimate (``force_sign * O_F_ext_hat_K[:3]``), no
    offset removed."""
    state = self.robot.state if state is None else state
    return self.config.force_sign * np.asarray(state.O_F_ext_hat_K, float).reshape(6)[:3]

  def reading(self) -> Reading:
    """The arm now, from one robot state: the TCP's position (``O_T_EE``), its measured
    velocity J(q) dq (the robot model's end-effector Jacobian; franky's Cartesian velocity is
    libfranka's commanded ``O_dP_EE_c``, not the motion under torque control) and the force."""
    state = self.robot.state
    pose = np.asarray(state.O_T_EE.translation, float).reshape(3)
    jacobian = np.asarray(self.robot.model.zero_jacobian(self._franky.Frame.EndEffector, state),
                          float).reshape(6, 7)
    velocity = jacobian[:3] @ np.asarray(state.dq, float).reshape(7)
    measure = self._scene.latest()[2] if self._scene is not None else float("nan")
    return Reading(float(state.time.to_sec()), pose - self.home, velocity,
                   self.raw_force(state) - self.force_offset, measure)

  def calibrate_force(self, seconds: float | None = None) -> np.ndarray:
    """Measures the force offset: the mean raw force over ``seconds`` (default
    ``force_offset_time``) of robot time, read every 2 ms, with nothing pushing the hand (on a
    real arm: hands off). Later readings subtract it; returns it, (3,) N. A mean over 20 N
    is refused (``ValueError``: something pushes or the payload is wrong)."""
    seconds = self.config.force_offset_time if seconds is None else seconds
    if seconds <= 0:
      return self.force_offset
    samples, end = [], self.time() + seconds
    while (now := self.time()) < end:
      samples.append(self.raw_force())
      self.wait_until(now + 0.002)
    offset = np.mean(samples, axis=0)
    if not np.all(np.isfinite(offset)) or np.linalg.norm(offset) > 20.0:
      raise ValueError(f"the force at rest reads {np.round(offset, 2).tolist()} N: more than "
                       f"20 N; something pushes the hand, or the payload (payload_mass="
                       f"{self.config.payload_mass} kg) is not the one carried")
    self.force_offset = offset
    return offset

  def load_hint(self, offset) -> str | None:
    """A note for the person when ``offset`` (3,) N, ``calibrate_force``'s, pulls the hand down
    by more than ``LOAD_HINT_FORCE``: the reading of a tool heavier than the load told to the
    robot (or a sensor's offset). Its weight, not carried by the gravity compensation, sags the
    arm by m g / K, which the offset cannot remove; None otherwise."""
    down = -float(offset[2])
    if down <= LOAD_HINT_FORCE:
      return None
    told = self.config.payload_mass
    return (f"note: at rest the wrist force pulls the hand down by {down:.2f} N: a tool "
            f"{down / GRAVITY:.2f} kg heavier than the one told to the robot (--payload "
            f"{told:g} kg) would read so. Its weight sags the arm by m g / K (a few mm at 500 "
            f"N/m), which the fine-tuned model learns to hold with a stiffer z; if the hand "
            f"carries a tool, pass its mass and centre of mass (--payload, --payload-com)")

  def go_home(self, speed: float = 0.1) -> None:
    """Moves the joints to ``home_joints`` (franky's ``JointMotion`` at ``speed`` of the robot's
    dynamics limits, stopped by a reaction when the force exceeds ``force_limit``; no impedance
    session may be open); the TCP there is then the home the readings and targets are relative
    to."""
    franky = self._franky
    self.robot.relative_dynamics_factor = speed
    motion, fired = franky.JointMotion(self.home_joints), []
    reaction = franky.JointPositionReaction(self._force_over_limit(), franky.JointStopMotion())
    reaction.register_callback(_force_recorder(fired))
    motion.add_reaction(reaction)
    self.control_error = ""
    self.robot.move(motion)
    if fired:
      raise ForceLimitError(f"the wrist force reached {fired[0]:.1f} N, over "
                            f"force_limit={self.config.force_limit:g} N, while the arm moved "
                            f"home; it stopped there")
    pose = self.robot.current_pose.end_effector_pose
    self.home = np.asarray(pose.translation, float).reshape(3)
    self.orientation = np.asarray(pose.quaternion, float).reshape(4)

  def _force_over_limit(self):
    """franky's condition: the norm of the robot's raw force estimate over ``force_limit``."""
    m = self._franky.Measure
    return (m.FORCE_X ** 2 + m.FORCE_Y ** 2 + m.FORCE_Z ** 2) ** 0.5 > self.config.force_limit

  def wait_until(self, t: float, timeout: float = 60.0) -> float:
    """Blocks until the robot's clock reaches ``t`` s; returns the clock then. Raises
    ``StaleStateError`` when the clock stays put for ``stale_limit`` s of wall clock (a frozen
    robot state) and ``TimeoutError`` when it has not reached ``t`` after ``timeout`` s."""
    deadline, last = time.monotonic() + timeout, self.time()
    changed = time.monotonic()
    while (now := self.time()) < t:
      wall = time.monotonic()
      if now != last:
        last, changed = now, wall
      elif wall - changed > self.config.stale_limit:
        raise StaleStateError(f"the robot's state stayed at robot time {now:.3f} s for "
                              f"{wall - changed:.2f} s (stale_limit={self.config.stale_limit:g} "
                              f"s): its connection or its controller stalled")
      if wall > deadline:
        raise TimeoutError(f"the robot's clock stayed short of {t:.3f} s (at {now:.3f} s)")
      time.sleep(0.0005)
    return now

  def fault(self) -> str | None:
    """What stopped the robot's motion, or None while it is in control without errors: its
    mode, its error flags and the exception franky's control thread stored."""
    robot = self.robot
    if robot.is_in_control and not robot.has_errors:
      return None
    state = robot.state
    try:
      robot.poll_motion()  # rethrows what the control thread stored (once: kept here)
    except Exception as err:  # pylint: disable=broad-except  (libfranka's own types)
      self.control_error = f"; franky: {type(err).__name__}: {str(err).splitlines()[0]}"
    return (f"robot mode {state.robot_mode.name}, errors: {errors_text(state.current_errors)}, "
            f"last motion's errors: {errors_text(state.last_motion_errors)}"
            f"{self.control_error}")

  @contextlib.contextmanager
  def impedance(self, stiffness):
    """An ``ImpedanceSession`` holding home with ``stiffness`` (3,) N/m (clipped to the limits);
    on leaving, the tracker stops (what its control thread stored is raised, as a
    ``RobotFaultError``, unless the block raised already)."""
    session = ImpedanceSession(self, stiffness)
    try:
      yield session
    except BaseException:
      session.close(quiet=True)
      raise
    session.close()


class ImpedanceSession:
  """franky's Cartesian impedance tracker on the arm, with the ``ArmConfig`` limits applied to
  every change."""

  def __init__(self, arm: FrankaArm, stiffness):
    self.arm, c, franky = arm, arm.config, arm._franky
    self.stiffness = np.clip(np.asarray(stiffness, float), c.stiffness_min, c.stiffness_max)
    self.target = np.zeros(3)
    self._time, self._closed, self._lock = arm.time(), False, threading.Lock()
    arm.control_error = ""
    self._fired: list[float] = []  # the force reaction's force norm, N, once it fired
    limits = {}
    if c.joint_limit_margin > 0:
      limits = {"lower_joint_limits": arm.joint_limits[0],
                "upper_joint_limits": arm.joint_limits[1],
                "joint_limit_activation_distance": c.joint_limit_margin}
    self.tracker = franky.CartesianImpedanceTracker(
        arm.robot, gains=self._gains(self.stiffness), gains_time_constant=c.gains_time_constant,
        **limits)
    reaction = franky.TorqueReaction(arm._force_over_limit(), franky.TorqueStopMotion())
    reaction.register_callback(_force_recorder(self._fired))
    self.tracker.motion.add_reaction(reaction)

  @property
  def reaction_force(self) -> float | None:
    """N, the force norm at which the 1 kHz force reaction fired; None while it has not."""
    return self._fired[0] if self._fired else None

  def _gains(self, stiffness: np.ndarray):
    rot = self.arm.config.rotational_stiffness
    return self.arm._franky.CartesianImpedanceGains.diagonal([*stiffness, rot, rot, rot])

  @property
  def last_command(self) -> float:
    """Robot time (s) of the last stiffness and target sent."""
    return self._time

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
    with self._lock:
      if self._closed:  # stopped (a watchdog, a fault): a late command moves nothing
        return
      self.tracker.set_gains(gains=self._gains(stiffness))
      self.tracker.set_target(self.arm._franky.Affine(self.arm.home + target,
                                                      self.arm.orientation))
    self.stiffness, self.target, self._time = stiffness, target, now

  def hold(self, stiffness) -> None:
    """Between episodes: the target at home and stiffness (3,) N/m (clipped to the limits) set
    at once, not rate-limited (franky's tracker moves to it over its ``gains_time_constant``),
    so the arm stays near home whatever pushes it while nothing plans."""
    c = self.arm.config
    self._command(np.clip(np.asarray(stiffness, float), c.stiffness_min, c.stiffness_max),
                  np.zeros(3), self.arm.time())

  def check_limits(self, reading: Reading) -> None:
    """Every loop step: ``check_health``, ``check_force``, then raises ``WorkspaceError`` after
    ``soften`` if ``reading``'s TCP is more than ``workspace_margin`` outside the workspace box
    (or not finite)."""
    self.check_health(reading)
    self.check_force(reading)
    c = self.arm.config
    reach = float(np.max(np.abs(reading.position)))
    if not np.isfinite(reach) or reach > c.workspace + c.workspace_margin:
      self.soften(reading)
      raise WorkspaceError(f"the TCP reached {reach:.3f} m from home on an axis at robot time "
                           f"{reading.time:.2f} s, past the {c.workspace:g} m workspace plus its "
                           f"{c.workspace_margin:g} m margin; the arm was stopped compliantly "
                           f"(stiffness {c.stiffness_min:g} N/m at the pose it was carried to)")

  def check_health(self, reading: Reading) -> None:
    """Raises ``ForceLimitError`` if the robot's force reaction stopped the tracker,
    ``RobotFaultError`` if the robot is out of control or in error for another reason (after
    ``soften``: the tracker stopped)."""
    fault = None
    if self.reaction_force is None:
      fault = self.arm.fault()
      if fault is None:
        return
    limit = self.arm.config.force_limit
    deadline = time.monotonic() + 0.1  # the reaction's callback runs on a thread of franky's
    while self.reaction_force is None and time.monotonic() < deadline:
      time.sleep(0.002)
    self.soften(reading)
    if self.reaction_force is not None:
      raise ForceLimitError(f"the wrist force reached {self.reaction_force:.1f} N, over "
                            f"force_limit={limit:g} N (the robot's 1 kHz reaction, by robot time "
                            f"{reading.time:.2f} s); the tracker's stop motion brought the arm "
                            f"to rest compliantly (damping only)")
    raise RobotFaultError(f"the robot stopped the motion by robot time {reading.time:.2f} s "
                          f"({fault}); a reflex trips at a contact force over collision_force="
                          f"{self.arm.config.collision_force:g} N or a joint torque over "
                          f"collision_torque={self.arm.config.collision_torque:g} N m; the next "
                          f"start recovers from the errors (robot.recover_from_errors)")

  def check_force(self, reading: Reading) -> None:
    """Raises ``ForceLimitError`` after ``soften`` if ``reading``'s force is over the limit."""
    norm, limit = float(np.linalg.norm(reading.force)), self.arm.config.force_limit
    if not np.isfinite(norm) or norm > limit:
      self.soften(reading)
      raise ForceLimitError(f"the wrist force reached {norm:.1f} N at robot time "
                            f"{reading.time:.2f} s, over force_limit={limit:g} N; the arm was "
                            f"stopped compliantly (stiffness {self.arm.config.stiffness_min:g} "
                            f"N/m at the pose it was pushed to)")

  def soften(self, reading: Reading | None = None) -> None:
    """Stops the motion compliantly: the target where the arm is (``reading``'s TCP; None: read
    it now), the stiffness at its minimum (no rate limit on the way down), then the tracker
    stops (franky's ``TorqueStopMotion``: damping only). Quiet: a robot that stopped already
    has nothing to soften."""
    c, franky = self.arm.config, self.arm._franky
    with contextlib.suppress(Exception):
      if reading is None:
        reading = self.arm.reading()
      with self._lock:
        if not self._closed and self.arm.robot.is_in_control:
          self.tracker.set_target(franky.Affine(self.arm.home + reading.position,
                                                self.arm.orientation))
          self.tracker.set_gains(gains=self._gains(np.full(3, c.stiffness_min)))
      if self.arm.robot.is_in_control:
        self.arm.wait_until(reading.time + 3 * c.gains_time_constant, timeout=2.0)  # K settles
    self.close(quiet=True)

  def close(self, quiet: bool = False) -> None:
    """Stops the tracker (once). What franky's control thread stored (a reflex, a controller
    error) is raised as ``RobotFaultError``, unless ``quiet``."""
    with self._lock:
      if self._closed:
        return
      self._closed = True
    try:
      self.tracker.stop()
    except Exception as err:  # pylint: disable=broad-except  (libfranka's own types)
      if not quiet:
        raise RobotFaultError(f"the robot's controller stopped with {type(err).__name__}: "
                              f"{str(err).splitlines()[0]}; "
                              f"the next start recovers from the errors "
                              f"(robot.recover_from_errors)") from err
