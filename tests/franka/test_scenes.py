"""The stand-in's scenes (franky-sim's FR3 with task d's tray or task e's drawer), stepped in
MuJoCo with the arm held at home: the boxes set onto the tray rest on it and press on the hand
with their weight, and the drawer's handle hangs where a pull toward the robot hooks it."""

import mujoco
import numpy as np
import pytest

pytest.importorskip("franky_sim")

from mpvic_jax.franka import scenes  # noqa: E402

HOME = [0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785]


def held_arm(scene, damping=1e4):
  """The scene with the arm's bodies gravity-compensated and damped (heavily: held at home)."""
  model = scenes.build_model(scene)
  model.opt.timestep = 0.001
  for b in range(model.nbody):
    if model.body(b).name.startswith("robot0"):
      model.body_gravcomp[b] = 1.0
  model.dof_damping[:7] = damping
  model.dof_damping[7:9] = 1e4  # the fingers held closed (franky-sim's gripper controller)
  data = mujoco.MjData(model)
  data.qpos[:7] = HOME
  mujoco.mj_forward(model, data)
  objects = scenes.SceneObjects(model, scene)
  objects.reset(data)
  return model, data, objects


def test_boxes_on_the_tray_press_on_the_hand_with_their_weight():
  model, data, objects = held_arm("tray")
  np.testing.assert_allclose(objects.tcp(data), [0.554, 0.0, 0.521], atol=2e-3)
  np.testing.assert_allclose(objects.hand_contact_force(data), 0.0)
  objects.drop(data, 0, (0.07, 0.07, 0.05))
  objects.drop(data, 3, (-0.07, -0.07, 0.08))
  for _ in range(1500):
    mujoco.mj_step(model, data)
  weight = 9.81 * (scenes.BOX_MASSES[0] + scenes.BOX_MASSES[3])
  np.testing.assert_allclose(objects.hand_contact_force(data), [0.0, 0.0, -weight], atol=0.02)
  box = data.xpos[model.body("box0").id]
  np.testing.assert_allclose(box[:2], objects.tcp(data)[:2] + 0.07, atol=0.01)  # where it was set
  objects.reset(data)  # back on its stand, off the tray
  mujoco.mj_forward(model, data)
  assert data.xpos[model.body("box0").id][0] == pytest.approx(1.5)


def test_the_drawer_handle_hangs_just_in_front_of_the_fingers():
  """The handle is the nearest thing to the closed fingers on their -x side (toward the robot),
  under 1 cm away and overlapping them in z: a pull toward the robot hooks it (the pull itself
  is in tests/franka/test_robot_tasks.py, on the stand-in)."""
  model, data, objects = held_arm("drawer")
  assert objects.measure(data) == 0.0
  handle, nearest = model.geom("handle").id, np.zeros(6)
  gaps = []
  for g in range(model.ngeom):
    if "finger" in model.body(model.geom_bodyid[g]).name and model.geom_contype[g]:
      gap = mujoco.mj_geomDistance(model, data, g, handle, 0.1, nearest)
      assert nearest[3] < nearest[0]  # the handle's side is -x of the finger's
      gaps.append(gap)
  assert 0.0 < min(gaps) < 0.01
  data.qpos[model.jnt_qposadr[model.joint(scenes.DRAWER_JOINT).id]] = 0.1
  assert objects.measure(data) == pytest.approx(0.1)


def test_unknown_scene_is_refused():
  with pytest.raises(ValueError, match="scene='shelf' must be one of"):
    scenes.check_scene("shelf")
