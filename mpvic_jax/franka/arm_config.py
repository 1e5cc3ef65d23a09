"""What the arm may do: ``ArmConfig``, validated on construction, before any motion."""

from __future__ import annotations

import dataclasses

import numpy as np

from mpvic_jax._checks import require_float
from mpvic_jax.sim import franky_law, robot

# N/m: the highest translational stiffness libfranka's Cartesian impedance accepts.
ROBOT_STIFFNESS_LIMIT = 3000.0
# N/m: the lowest stiffness floor allowed. franky's damping is 2 sqrt(K): at K = 0 the arm floats
# undamped under any push; the paper started compliant, not floating.
STIFFNESS_FLOOR = 10.0
PAYLOAD_LIMIT = 3.0  # kg, the FR3's and the Panda's rated payload


@dataclasses.dataclass(frozen=True)
class ArmConfig:
  """How the arm is reached and what it may do (validated on construction, before any motion).

  Attributes:
    address: the robot's (FCI) address; the stand-in's loopback address for franky-sim.
    stiffness_min, stiffness_max: N/m per axis; ``apply`` clips to them (min at least
      ``STIFFNESS_FLOOR``, max at most ``ROBOT_STIFFNESS_LIMIT``).
    stiffness_rate: N/m per s, the fastest the stiffness may change on an axis.
    rotational_stiffness: N m/rad, held constant.
    workspace: m, the target stays within this box (per axis) around home.
    workspace_margin: m, a measured TCP this far outside the target box (on any axis) stops the
      motion (``WorkspaceError``): a push or a fault that carries the arm off.
    force_sign: +1 or -1, the wrist force on the hand is ``force_sign * O_F_ext_hat_K[:3]``:
      libfranka reports the force the robot exerts on its environment (-1; ``deploy check``
      confirms it with a guided push).
    force_offset_time: s of robot time the force offset is measured over at rest (before each
      episode and before fine-tuning; ``FrankaArm.calibrate_force``).
    payload_mass: kg carried by the hand (a tool, a tray), told to the robot (``set_load``) so
      its gravity compensation and force estimate include it; 0: none.
    payload_com: (3,) m, the payload's centre of mass in the flange frame.
    realtime: require a real-time kernel (franky's ``RealtimeConfig.Enforce``); off for
      franky-sim and machines without one.
    force_limit: N, a wrist force of larger norm stops the motion (``ForceLimitError``): the
      robot's own 1 kHz reaction on the tracker's motion (raw estimate) and the loop's check.
    collision_force, collision_torque: the robot's own 1 kHz reflex (franky's collision
      behaviour): a contact force above ``collision_force`` N or a joint torque above
      ``collision_torque`` N m stops the arm. At least ``force_limit``, so the compliant stop
      comes first (franky's 30 N default would stop a hand push before the 60 N limit).
    stale_limit: s of wall clock, a robot state (its clock) unchanged this long stops the loop
      (``StaleStateError``).
    joint_limit_margin: rad, franky's tracker pushes a joint back once it is this close to its
      limit (``joint_limit_activation_distance``); 0: off.
    gains_time_constant: s, franky's tracker moves the stiffness to each new setting with this
      first-order time constant (franky's default 0.1 s: half of a 5 Hz step).
    home_joints: (7,) rad, where ``go_home`` moves the arm and the home the readings and targets
      are relative to after it (``prior_home``: a robot prior's home); None: where the arm was
      at connection.
  """
  address: str
  stiffness_min: float = 50.0
  stiffness_max: float = 3000.0
  stiffness_rate: float = franky_law.STIFFNESS_RATE
  rotational_stiffness: float = franky_law.ROTATIONAL_STIFFNESS
  workspace: float = 0.15
  workspace_margin: float = 0.05
  force_sign: float = -1.0
  force_offset_time: float = 0.3
  payload_mass: float = 0.0
  payload_com: tuple[float, float, float] = (0.0, 0.0, 0.05)
  realtime: bool = False
  force_limit: float = 60.0
  collision_force: float = 100.0
  collision_torque: float = 40.0
  stale_limit: float = 0.25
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
    require_float("stiffness_max", self.stiffness_max, STIFFNESS_FLOOR, ROBOT_STIFFNESS_LIMIT,
                  unit=" (N/m; the robot's limit)")
    require_float("stiffness_min", self.stiffness_min, STIFFNESS_FLOOR, self.stiffness_max,
                  unit=" (N/m; at K = 0 franky's damping 2 sqrt(K) is 0 too: a floating arm)")
    require_float("stiffness_rate", self.stiffness_rate, 0.0, low_open=True, unit=" (N/m per s)")
    require_float("rotational_stiffness", self.rotational_stiffness, 0.0, 300.0,
                  low_open=True, unit=" (N m/rad)")
    require_float("workspace", self.workspace, 0.0, 0.5, low_open=True, unit=" (m)")
    require_float("workspace_margin", self.workspace_margin, 0.0, 0.3, low_open=True,
                  unit=" (m)")
    if self.force_sign not in (1.0, -1.0):
      raise ValueError(f"force_sign={self.force_sign!r} must be +1 or -1")
    require_float("force_offset_time", self.force_offset_time, 0.0, 5.0, unit=" (s; 0: off)")
    require_float("payload_mass", self.payload_mass, 0.0, PAYLOAD_LIMIT, unit=" (kg)")
    com = tuple(float(v) for v in self.payload_com)
    if len(com) != 3 or not all(np.isfinite(com)) or max(map(abs, com)) > 0.3:
      raise ValueError(f"payload_com={self.payload_com!r} must be 3 finite numbers in "
                       f"[-0.3, 0.3] m (the flange frame)")
    object.__setattr__(self, "payload_com", com)
    require_float("force_limit", self.force_limit, 0.0, 200.0, low_open=True, unit=" (N)")
    require_float("collision_force", self.collision_force, self.force_limit, 1000.0,
                  unit=" (N; from force_limit up)")
    require_float("collision_torque", self.collision_torque, 0.0, 100.0, low_open=True,
                  unit=" (N m)")
    require_float("stale_limit", self.stale_limit, 0.0, 5.0, low_open=True, unit=" (s)")
    require_float("joint_limit_margin", self.joint_limit_margin, 0.0, 0.5, unit=" (rad)")
    require_float("gains_time_constant", self.gains_time_constant, 0.0, 1.0, low_open=True,
                  unit=" (s)")


def prior_home(env_config) -> tuple[float, ...] | None:
  """The home joints (rad) the robot side moves to for a prior explored with ``env_config``
  (``sim.env.EnvConfig``): a robot prior's (an arm other than the paper's Panda) home, its
  ``home`` or the arm's own; None for a Panda prior, whose home is the Panda simulation's (the
  robot then keeps where it was at connection)."""
  arm = env_config.arm
  if arm.name == "panda":
    return None
  return tuple(arm.home if arm.home is not None else robot.ARMS[arm.name].home)
