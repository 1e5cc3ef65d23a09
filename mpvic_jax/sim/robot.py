"""The Franka arms (Panda, FR3): public numbers, and MuJoCo models of them in each scene.

A scene is composed from three MJCF files in ``panda_mjcf/``: the arm (``ARMS``: ``panda.xml`` or
``fr3.xml``, the same kinematics and names), an end effector attached at the arm's flange
(``ee_*.xml``) and the world around it (``scene_*.xml``).
Names of the end effector get the prefix ``ee/`` and those of the world ``scene/``; the arm keeps
its own names (``joint1`` ... ``joint7``, ``ft_site``), so the TCP site is always ``ee/tcp``.
The arm's seven joints are always the first seven qpos/qvel entries.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from mpvic_jax._checks import require_positive_int

MJCF_DIR = pathlib.Path(__file__).resolve().parents[2] / "panda_mjcf"

N_JOINTS = 7
# Franka's documented limits (rad, rad/s, N m).
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QD_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
Q_HOME = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

# The Franka Research 3 (MuJoCo Menagerie's fr3.xml, as franky-sim ships it; FR3 datasheet
# velocities). Its home is where franky-sim starts the arm, franky's own default joint pose.
FR3_Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
FR3_QD_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
FR3_Q_HOME = np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])
# The FR3's limits as the robot reports them (its URDF: the datasheet's), which franky's soft
# joint-limit repulsion pushes from; the MJCF's ranges above are a little inside them.
FR3_URDF_Q_MIN = np.array([-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508])
FR3_URDF_Q_MAX = np.array([2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508])


@dataclasses.dataclass(frozen=True)
class ArmSpec:
  """One arm: its MJCF file in ``panda_mjcf/`` and its limits (rad, rad/s, N m; (7,) each).

  ``reported_limits``: (lower, upper) the robot reports (franky's joint-limit repulsion pushes
  from them; None: ``q_min``, ``q_max``). ``integrator``: MuJoCo's (the Panda's models keep
  Euler; the FR3 runs implicitfast, as franky-sim does)."""
  file: str
  q_min: np.ndarray
  q_max: np.ndarray
  qd_max: np.ndarray
  tau_max: np.ndarray
  home: np.ndarray
  integrator: str = "euler"
  reported_limits: tuple[np.ndarray, np.ndarray] | None = None

  @property
  def repulsion_limits(self) -> tuple[np.ndarray, np.ndarray]:
    return self.reported_limits or (self.q_min, self.q_max)


ARMS: dict[str, ArmSpec] = {
    "panda": ArmSpec("panda.xml", Q_MIN, Q_MAX, QD_MAX, TAU_MAX, Q_HOME),
    "fr3": ArmSpec("fr3.xml", FR3_Q_MIN, FR3_Q_MAX, FR3_QD_MAX, TAU_MAX, FR3_Q_HOME,
                   "implicitfast", (FR3_URDF_Q_MIN, FR3_URDF_Q_MAX)),
}
_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}


def check_arm_name(arm: str, field: str = "arm") -> None:
  """``arm`` must be a key of ``ARMS`` (the error names ``field``)."""
  if arm not in ARMS:
    raise ValueError(f"{field}={arm!r} is unknown; allowed: {sorted(ARMS)}")


def check_home(arm: str, home, field: str = "home") -> None:
  """``home`` (7,) rad, or None, must lie inside the arm's joint limits (the error names
  ``field``)."""
  if home is None:
    return
  q = np.asarray(home, float)
  spec = ARMS[arm]
  if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)) or np.any(q < spec.q_min) or np.any(
      q > spec.q_max):
    raise ValueError(f"{field}={tuple(home)!r} must be {N_JOINTS} finite joint angles (rad) within "
                     f"the {arm}'s limits [{np.round(spec.q_min, 4).tolist()}, "
                     f"{np.round(spec.q_max, 4).tolist()}]")


# Modified DH (Craig) parameters (a_{i-1}, d_i, alpha_{i-1}) of joints 1..7 and the flange.
DH_TABLE = np.array([
    [0.0, 0.333, 0.0],
    [0.0, 0.0, -np.pi / 2],
    [0.0, 0.316, np.pi / 2],
    [0.0825, 0.0, np.pi / 2],
    [-0.0825, 0.384, -np.pi / 2],
    [0.0, 0.0, np.pi / 2],
    [0.088, 0.0, np.pi / 2],
    [0.0, 0.107, 0.0],  # flange (no joint)
])
HAND_TCP_OFFSET = 0.1034  # m beyond the flange along its z axis
HAND_YAW = -np.pi / 4  # the hand is turned -45 deg about the flange z axis

# The arm's moving links (bodies of joints 1..7), whose masses domain randomisation scales.
LINK_BODIES = tuple(f"link{i}" for i in range(1, N_JOINTS + 1))

TCP_SITE = "ee/tcp"
FT_SITE = "ft_site"


# The cup and the tray must open upwards, which Q_HOME (flange pointing down) cannot give and
# joint 6 cannot flip within its limits: this posture (found by IK, all joints >= 0.15 rad inside
# their limits) holds the TCP at (0.50, 0.00, 0.40) m with its z axis vertical, up.
Q_FLANGE_UP = np.array([1.239, 0.926, -1.174, -2.281, -1.902, 0.894, 0.0])


@dataclasses.dataclass(frozen=True)
class SceneSpec:
  """Which world file and which end effector make up a scene, and the arm's home posture."""
  world_file: str
  end_effector: str  # ee_<end_effector>.xml, whose root body has the same name
  arm_home: tuple[float, ...] = tuple(Q_HOME)


SCENES: dict[str, SceneSpec] = {
    "free_space": SceneSpec("scene_free_space.xml", "hand"),
    "cup_drop": SceneSpec("scene_cup_drop.xml", "cup", tuple(Q_FLANGE_UP)),
    "push": SceneSpec("scene_push.xml", "pusher"),
    "tray": SceneSpec("scene_tray.xml", "tray", tuple(Q_FLANGE_UP)),
    "drawer": SceneSpec("scene_drawer.xml", "hand"),
}
END_EFFECTORS = ("hand", "cup", "tray", "pusher")


def check_scene_name(scene: str) -> None:
  if scene not in SCENES:
    raise ValueError(f"scene={scene!r} is unknown; allowed: {sorted(SCENES)}")


def build_spec(scene: str = "free_space", end_effector: str | None = None,
               physics_dt: float = 0.002, solver_iterations: int = 4,
               ls_iterations: int = 8, arm: str = "panda",
               world_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> mujoco.MjSpec:
  """Composes arm + end effector + world into one MjSpec (not yet compiled).

  Args:
    scene: a key of ``SCENES``.
    arm: a key of ``ARMS``.
    world_offset: m, where the world's frame sits (``load_model`` moves a scene's objects with
      the arm's home TCP).
    end_effector: overrides the scene's end effector (one of ``END_EFFECTORS``).
    physics_dt: MuJoCo timestep in seconds.
    solver_iterations, ls_iterations: MuJoCo's constraint-solver and line-search iterations.
  """
  check_scene_name(scene)
  check_arm_name(arm)
  ee_name = end_effector or SCENES[scene].end_effector
  if ee_name not in END_EFFECTORS:
    raise ValueError(f"end_effector={ee_name!r} is unknown; allowed: {list(END_EFFECTORS)}")
  if not (np.isfinite(physics_dt) and physics_dt > 0):
    raise ValueError(f"physics_dt={physics_dt} must be a finite number > 0 (seconds)")
  require_positive_int("solver_iterations", solver_iterations)
  require_positive_int("ls_iterations", ls_iterations)

  arm_spec = ARMS[arm]
  spec = mujoco.MjSpec.from_file(str(MJCF_DIR / arm_spec.file))
  ee = mujoco.MjSpec.from_file(str(MJCF_DIR / f"ee_{ee_name}.xml"))
  spec.site("attachment_site").attach_body(ee.body(ee_name), prefix="ee/")
  world = mujoco.MjSpec.from_file(str(MJCF_DIR / SCENES[scene].world_file))
  spec.attach(world, frame=spec.worldbody.add_frame(pos=list(world_offset)), prefix="scene/")

  spec.modelname = f"{arm}_{scene}"
  spec.option.timestep = physics_dt
  spec.option.integrator = _INTEGRATORS[arm_spec.integrator]
  # Few solver iterations suffice: free space has only joint limits, the task scenes a handful of
  # contacts. Euler damping is off (cheap in MJX; joint damping is small). See DESIGN.md section 5.
  # The wrist F/T sensors stay in the model but are not computed: nothing reads sensordata (the
  # wrist force is estimated from qfrc_constraint), and MuJoCo/MJX would otherwise run an extra
  # post-constraint RNE pass in every physics step. Set the flag back to read them.
  spec.option.iterations = solver_iterations
  spec.option.ls_iterations = ls_iterations
  spec.option.disableflags |= (mujoco.mjtDisableBit.mjDSBL_EULERDAMP
                               | mujoco.mjtDisableBit.mjDSBL_SENSOR)
  return spec


def scene_home(scene: str, arm: str) -> tuple[float, ...]:
  """The arm's home (7,) rad in ``scene`` by default: the scene's posture where it asks one (the
  cup and the tray need the flange up, ``Q_FLANGE_UP``), else the arm's own home (the Panda's
  ``Q_HOME``, the FR3's franky default)."""
  spec = SCENES[scene]
  if arm == "panda" or spec.arm_home != tuple(Q_HOME):
    return spec.arm_home
  return tuple(ARMS[arm].home)


# A TCP turned by more than this from the Panda's in a scene cannot hold that scene's objects.
_MAX_TCP_TURN = np.deg2rad(5.0)


@functools.lru_cache(maxsize=32)
def _world_offset(scene: str, end_effector: str | None, arm: str,
                  home: tuple[float, ...]) -> tuple[float, float, float]:
  """m, the shift of ``scene``'s world that puts its objects where they sit for the Panda at the
  scene's home, relative to ``arm``'s TCP at ``home`` (zero for the Panda at that home, and in
  free space, which holds nothing). The scenes' files place their objects for the Panda; another
  arm's or home's TCP elsewhere would miss them (the FR3's home TCP is 25 cm further out).
  ValueError where the TCP at ``home`` is turned from the Panda's there."""
  reference = SCENES[scene].arm_home
  if scene == "free_space" or (arm == "panda" and np.allclose(home, reference, atol=0.0)):
    return (0.0, 0.0, 0.0)

  def tcp(arm_name, q):
    model = build_spec(scene, end_effector, arm=arm_name).compile()
    qpos = model.qpos0.copy()
    qpos[:N_JOINTS] = q
    return tcp_pose(model, qpos)

  (p_ref, r_ref), (p_arm, r_arm) = tcp("panda", reference), tcp(arm, home)
  turn = np.arccos(np.clip((np.trace(r_ref.T @ r_arm) - 1.0) / 2.0, -1.0, 1.0))
  if turn > _MAX_TCP_TURN:
    raise ValueError(f"home={home!r}: the {arm}'s TCP there is turned {np.rad2deg(turn):.0f} deg "
                     f"from the Panda's at scene {scene!r}'s home {reference!r} (at most "
                     f"{np.rad2deg(_MAX_TCP_TURN):.0f} deg), so it cannot hold that scene's "
                     f"objects: give a home with the TCP oriented as there")
  return tuple(float(d) for d in p_arm - p_ref)


@functools.lru_cache(maxsize=32)
def load_model(scene: str = "free_space", end_effector: str | None = None,
               physics_dt: float = 0.002, solver_iterations: int = 4,
               ls_iterations: int = 8, arm: str = "panda",
               home: tuple[float, ...] | None = None) -> mujoco.MjModel:
  """Compiled MjModel of a scene (cached; treat it as read-only), with a keyframe ``home``: the
  arm at ``home`` (7,) rad (None: ``scene_home``), everything else at qpos0. The scene's objects
  sit relative to the TCP at that home as they do for the Panda at the scene's own home
  (``_world_offset``)."""
  check_scene_name(scene)
  check_arm_name(arm)
  check_home(arm, home)
  if home is None:
    home = scene_home(scene, arm)
  offset = _world_offset(scene, end_effector, arm, tuple(float(q) for q in home))
  spec = build_spec(scene, end_effector, physics_dt, solver_iterations, ls_iterations, arm,
                    offset)
  qpos = spec.compile().qpos0.copy()
  qpos[:N_JOINTS] = home
  spec.add_key(name="home", qpos=qpos.tolist())
  model = spec.compile()
  _check_arm_layout(model)
  return model


def _check_arm_layout(model: mujoco.MjModel) -> None:
  for i in range(N_JOINTS):
    jnt = model.joint(f"joint{i + 1}")
    if int(jnt.qposadr[0]) != i or int(jnt.dofadr[0]) != i:
      raise AssertionError(f"joint{i + 1} is not at qpos/dof index {i} in {model.names[:40]!r}")
    act = model.actuator(f"actuator{i + 1}")
    if int(act.trnid[0]) != jnt.id:
      raise AssertionError(f"actuator{i + 1} does not drive joint{i + 1}")


def home_qpos(model: mujoco.MjModel) -> np.ndarray:
  """Full qpos of the model's ``home`` keyframe (``load_model``'s: the scene's arm home, the rest
  at qpos0); for a model without one, the arm at ``Q_HOME``."""
  if any(model.key(i).name == "home" for i in range(model.nkey)):
    return model.key("home").qpos.copy()
  qpos = model.qpos0.copy()
  qpos[:N_JOINTS] = Q_HOME
  return qpos


def tcp_pose(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """World position (3,) m and rotation matrix (3, 3) of the TCP at ``qpos`` (C engine)."""
  data = mujoco.MjData(model)
  data.qpos[:] = qpos
  mujoco.mj_kinematics(model, data)
  site = data.site(TCP_SITE)
  return site.xpos.copy(), site.xmat.reshape(3, 3).copy()


def dh_forward_kinematics(q: np.ndarray, tcp_offset: float = HAND_TCP_OFFSET,
                          yaw: float = HAND_YAW) -> np.ndarray:
  """4x4 base-to-TCP transform from the modified-DH table: an implementation independent of MJCF."""
  def link(a, d, alpha, theta):
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([[ct, -st, 0, a],
                     [st * ca, ct * ca, -sa, -d * sa],
                     [st * sa, ct * sa, ca, d * ca],
                     [0, 0, 0, 1.0]])
  transform = np.eye(4)
  for i, (a, d, alpha) in enumerate(DH_TABLE):
    transform = transform @ link(a, d, alpha, q[i] if i < N_JOINTS else 0.0)
  return transform @ link(0.0, tcp_offset, 0.0, yaw)
