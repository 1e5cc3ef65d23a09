"""What the stand-in robot's scene holds beside franky-sim's FR3: the tray of task d (boxes set
onto it) or the drawer of task e, added to franky-sim's scene (``sim.worldbody``) before it
starts, and what the stand-in reads of them while it runs.

``add(sim, scene)`` adds a scene's bodies to a ``franky_sim.mujoco_simulator.MujocoSimulator``
(after ``add_robot``, before the server starts); ``SceneObjects(model, scene)`` then resets them
(``reset``), sets a box down above the TCP (``drop``), sums the contact force the objects exert
on the hand (``hand_contact_force``, N, world frame: what the wrist would sense) and reads the
scene's success measure (``measure``: the drawer's opening, m). ``build_model(scene)`` compiles
the same scene for rendering. Sizes follow the simulation's scenes (``panda_mjcf/scene_tray.xml``,
``scene_drawer.xml``), placed for the FR3's home pose (TCP at about (0.554, 0, 0.521) m, hand
pointing down).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

SCENES = ("none", "tray", "drawer")
HAND_BODY = "robot0_hand"
HAND_BODIES = ("robot0_hand", "robot0_left_finger", "robot0_right_finger")
TCP_OFFSET = 0.1034  # m from the hand body along its z axis (franky's default end effector)
BOXES = ("box0", "box1", "box2", "box3")
BOX_MASSES = (0.2, 0.4, 0.6, 0.8)  # kg, as task d's boxes in simulation
BOX_HALF = 0.03  # m
DRAWER_JOINT = "drawer_slide"
CAMERA = "side"
# The tray and the boxes collide with each other only (group 2), not with the arm (group 1): a
# box set down in a quadrant may overlap the hand's mesh without a spurious contact.
_OBJECTS = {"contype": "2", "conaffinity": "2"}


def check_scene(scene: str) -> None:
  if scene not in SCENES:
    raise ValueError(f"scene={scene!r} must be one of {SCENES}")


def _hand(sim) -> ET.Element:
  for body in sim.worldbody.iter("body"):
    if body.get("name") == HAND_BODY:
      return body
  raise ValueError(f"franky-sim's scene has no body {HAND_BODY!r}: call sim.add_robot() first")


def add(sim, scene: str) -> None:
  """Adds ``scene``'s bodies (and a camera) to franky-sim's scene tree (see the module doc)."""
  check_scene(scene)
  world = sim.worldbody
  ET.SubElement(world, "camera", name=CAMERA, pos="1.55 -1.1 1.0",
                xyaxes="0.58 0.81 0 -0.33 0.24 0.91")
  if scene == "tray":
    # A massless 30 x 30 cm plate with rims, held 1.6 cm below the closed fingertips (hand z
    # points down: +z in the hand frame is down in the world).
    hand, z = _hand(sim), TCP_OFFSET + 0.016
    for size, pos in (("0.15 0.15 0.004", f"0 0 {z}"),
                      ("0.15 0.004 0.015", f"0 0.146 {z - 0.015}"),
                      ("0.15 0.004 0.015", f"0 -0.146 {z - 0.015}"),
                      ("0.004 0.15 0.015", f"0.146 0 {z - 0.015}"),
                      ("0.004 0.15 0.015", f"-0.146 0 {z - 0.015}")):
      ET.SubElement(hand, "geom", type="box", size=size, pos=pos, density="0",
                    rgba="0.6 0.45 0.3 1", **_OBJECTS)
    for i, (name, mass) in enumerate(zip(BOXES, BOX_MASSES)):
      ET.SubElement(world, "geom", type="box", size="0.05 0.05 0.01",
                    pos=f"1.5 {-0.6 + 0.4 * i} 0.01", **_OBJECTS)  # the box's parking stand
      body = ET.SubElement(world, "body", name=name, pos=f"1.5 {-0.6 + 0.4 * i} 0.05")
      ET.SubElement(body, "freejoint")
      ET.SubElement(body, "geom", type="box", size=f"{BOX_HALF} {BOX_HALF} {BOX_HALF}",
                    mass=str(mass), friction="0.8 0.005 0.0001",
                    rgba=("0.9 0.3 0.3 1", "0.3 0.9 0.3 1", "0.3 0.3 0.9 1", "0.9 0.9 0.3 1")[i],
                    **_OBJECTS)
  elif scene == "drawer":
    # The handle hangs just in front (-x) of the closed fingers, overlapping them in z: pulling
    # the hand toward the robot (-x) hooks it. Only the handle collides (with the arm's geoms).
    handle_x, handle_z = 0.554 - 0.0144 - 0.0005 - 0.012, 0.53
    cabinet = ET.SubElement(world, "body", name="cabinet", pos=f"{handle_x + 0.25} 0 {handle_z}")
    wood = {"type": "box", "rgba": "0.45 0.35 0.25 1", "contype": "0", "conaffinity": "0"}
    for size, pos in (("0.2 0.25 0.02", "0 0 0.16"), ("0.2 0.25 0.02", "0 0 -0.16"),
                      ("0.2 0.02 0.18", "0 0.23 0"), ("0.2 0.02 0.18", "0 -0.23 0")):
      ET.SubElement(cabinet, "geom", size=size, pos=pos, **wood)
    drawer = ET.SubElement(cabinet, "body", name="drawer")
    ET.SubElement(drawer, "joint", name=DRAWER_JOINT, type="slide", axis="-1 0 0",
                  range="0 0.3", damping="20", frictionloss="5", armature="0.5")
    ET.SubElement(drawer, "inertial", mass="2.0", pos="0 0 0", diaginertia="0.03 0.03 0.04")
    ET.SubElement(drawer, "geom", size="0.18 0.2 0.01", pos="0 0 -0.1",
                  **{**wood, "rgba": "0.6 0.5 0.35 1"})
    ET.SubElement(drawer, "geom", size="0.01 0.2 0.12", pos="-0.19 0 0",
                  **{**wood, "rgba": "0.6 0.5 0.35 1"})
    ET.SubElement(drawer, "geom", name="handle", type="capsule", size="0.012",
                  fromto="-0.25 -0.06 0 -0.25 0.06 0", rgba="0.2 0.2 0.2 1", contype="0",
                  conaffinity="1")


def build_model(scene: str):
  """The stand-in's scene (franky-sim's FR3 and ``scene``'s bodies) as a ``mujoco.MjModel``, for
  rendering the joint positions it records."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from franky_sim.mujoco_simulator import MujocoSimulator  # pylint: disable=import-outside-toplevel
  sim = MujocoSimulator(enable_visualization=False)
  sim.add_robot()
  add(sim, scene)
  return mujoco.MjModel.from_xml_string(ET.tostring(sim.scene, encoding="unicode"))


class SceneObjects:
  """The scene's objects in a running simulation (``model``: its ``mujoco.MjModel``)."""

  def __init__(self, model, scene: str):
    import mujoco  # pylint: disable=import-outside-toplevel
    check_scene(scene)
    self._mujoco, self.model, self.scene = mujoco, model, scene
    self._hand = model.body(HAND_BODY).id
    hand_bodies = {model.body(name).id for name in HAND_BODIES}
    self._hand_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] in hand_bodies}
    # The arm's own geoms: a link pressing on the hand is no external force.
    self._arm_geoms = {g for g in range(model.ngeom)
                       if model.body(model.geom_bodyid[g]).name.startswith("robot0_")}
    self._boxes = []
    if scene == "tray":
      for name in BOXES:
        joint = model.body(name).jntadr[0]
        self._boxes.append((int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint])))
    self._drawer = None  # (qpos, dof) address of the drawer's slide
    if scene == "drawer":
      joint = model.joint(DRAWER_JOINT).id
      self._drawer = (int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint]))
    self._parked = None

  def tcp(self, data) -> np.ndarray:
    """(3,) m, the TCP in the world (the hand's origin + TCP_OFFSET along its z axis)."""
    rotation = data.xmat[self._hand].reshape(3, 3)
    return data.xpos[self._hand] + TCP_OFFSET * rotation[:, 2]

  def reset(self, data) -> None:
    """Boxes back on their stands, the drawer closed; all at rest."""
    if self._parked is None:  # the first call sees the scene as built
      self._parked = [data.qpos[q:q + 7].copy() for q, _ in self._boxes]
    for (q, v), pose in zip(self._boxes, self._parked):
      data.qpos[q:q + 7] = pose
      data.qvel[v:v + 6] = 0.0
    if self._drawer is not None:
      data.qpos[self._drawer[0]] = 0.0
      data.qvel[self._drawer[1]] = 0.0

  def drop(self, data, box: int, offset) -> None:
    """Box ``box`` appears at rest ``offset`` (3,) m from the TCP (upright)."""
    q, v = self._boxes[box]
    data.qpos[q:q + 3] = self.tcp(data) + np.asarray(offset, float)
    data.qpos[q + 3:q + 7] = (1.0, 0.0, 0.0, 0.0)
    data.qvel[v:v + 6] = 0.0

  @property
  def boxes(self) -> int:
    return len(self._boxes)

  def hand_contact_force(self, data) -> np.ndarray:
    """(3,) N, world frame: the sum of the contact forces the scene's bodies (not the arm's own
    links) exert on the hand and fingers (and the tray they hold)."""
    total, wrench = np.zeros(3), np.zeros(6)
    for i in range(data.ncon):
      contact = data.contact[i]
      on_1, on_2 = contact.geom1 in self._hand_geoms, contact.geom2 in self._hand_geoms
      if on_1 == on_2 or {contact.geom1, contact.geom2} <= self._arm_geoms:
        continue
      self._mujoco.mj_contactForce(self.model, data, i, wrench)
      # The contact frame's first row is the normal, from geom1 to geom2: ``wrench`` acts on
      # geom2 (and its opposite on geom1).
      force = contact.frame.reshape(3, 3).T @ wrench[:3]
      total += force if on_2 else -force
    return total

  def measure(self, data) -> float:
    """The scene's success measure: the drawer's opening (m), else 0."""
    return float(data.qpos[self._drawer[0]]) if self._drawer is not None else 0.0
