"""Panda model: kinematics against an independent DH implementation, limits, scenes load."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mpvic_jax.sim import robot


def random_configurations(count, seed=0):
  rng = np.random.default_rng(seed)
  return rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(count, robot.N_JOINTS))


def test_tcp_matches_dh_forward_kinematics_c_engine():
  model = robot.load_model("free_space")
  for q in random_configurations(50):
    pos, rot = robot.tcp_pose(model, q)
    expected = robot.dh_forward_kinematics(q)
    np.testing.assert_allclose(pos, expected[:3, 3], atol=1e-9)
    # The hand quaternion (0.92388, 0, 0, -0.38268) is rounded to 5 digits in the MJCF.
    np.testing.assert_allclose(rot, expected[:3, :3], atol=2e-5)


def test_tcp_matches_dh_forward_kinematics_mjx():
  model = robot.load_model("free_space")
  mx = mjx.put_model(model)
  site = model.site(robot.TCP_SITE).id
  data = mjx.make_data(model)
  qs = random_configurations(8, seed=1)

  @jax.jit
  @jax.vmap
  def tcp(q):
    return mjx.kinematics(mx, data.replace(qpos=q)).site_xpos[site]

  got = np.asarray(tcp(jnp.asarray(qs, jnp.float32)))
  for q, pos in zip(qs, got):
    np.testing.assert_allclose(pos, robot.dh_forward_kinematics(q)[:3, 3], atol=2e-5)


def test_home_pose_is_the_known_panda_home():
  pos, rot = robot.tcp_pose(robot.load_model(), robot.home_qpos(robot.load_model()))
  # Franka's "ready" pose puts the hand TCP 0.307 m in front of and 0.487 m above the base,
  # pointing straight down.
  np.testing.assert_allclose(pos, [0.3069, 0.0, 0.4869], atol=1e-3)
  np.testing.assert_allclose(rot[:, 2], [0, 0, -1], atol=1e-6)


def test_limits_and_masses_come_from_the_public_numbers():
  model = robot.load_model()
  for i in range(robot.N_JOINTS):
    np.testing.assert_allclose(model.joint(f"joint{i + 1}").range, [robot.Q_MIN[i], robot.Q_MAX[i]])
    np.testing.assert_allclose(model.actuator(f"actuator{i + 1}").ctrlrange,
                               [-robot.TAU_MAX[i], robot.TAU_MAX[i]])
  arm_mass = sum(model.body(f"link{i}").mass[0] for i in range(8))
  np.testing.assert_allclose(arm_mass, 17.421902 - 0.73, atol=1e-5)


@pytest.mark.parametrize("scene", sorted(robot.SCENES))
def test_scene_loads_in_c_engine_and_mjx(scene):
  model = robot.load_model(scene)
  data = mujoco.MjData(model)
  data.qpos[:] = robot.home_qpos(model)
  mujoco.mj_step(model, data)
  assert np.all(np.isfinite(data.qpos))
  mx = mjx.put_model(model)
  assert mx.nq == model.nq and mx.nv == model.nv
  assert model.site(robot.TCP_SITE).id >= 0 and model.sensor("wrist_force").dim[0] == 3


def test_unknown_scene_and_end_effector_are_rejected():
  with pytest.raises(ValueError, match="scene="):
    robot.load_model("moon")
  with pytest.raises(ValueError, match="end_effector="):
    robot.build_spec("free_space", end_effector="hammer")
  with pytest.raises(ValueError, match="physics_dt="):
    robot.build_spec("free_space", physics_dt=0.0)


def test_fr3_model_is_franky_sims_arm():
  """fr3.xml's inertials, joint ranges, armature, damping and friction are those of the FR3 that
  franky-sim simulates (its own MJCF, compiled by MuJoCo), and its TCP at home is where franky
  reports the stand-in's."""
  franky_sim = pytest.importorskip("franky_sim")
  import pathlib  # pylint: disable=import-outside-toplevel
  assets = pathlib.Path(franky_sim.__file__).parent / "assets"
  spec = mujoco.MjSpec.from_file(str(assets / "fr3.xml"))
  spec.meshdir = str(assets / "meshes")
  theirs = spec.compile()
  ours = robot.load_model(arm="fr3", physics_dt=0.001)
  for i in range(1, 8):
    a, b = theirs.body(f"fr3_link{i}"), ours.body(f"link{i}")
    np.testing.assert_allclose(b.mass, a.mass, rtol=1e-6)
    np.testing.assert_allclose(b.inertia, a.inertia, rtol=1e-5)
    np.testing.assert_allclose(b.ipos, a.ipos, atol=1e-7)
    ja, jb = theirs.joint(f"fr3_joint{i}"), ours.joint(f"joint{i}")
    np.testing.assert_allclose(jb.range, ja.range)
    for field in ("dof_armature", "dof_damping", "dof_frictionloss"):
      assert getattr(ours, field)[jb.dofadr[0]] == getattr(theirs, field)[ja.dofadr[0]], field
  np.testing.assert_allclose(robot.FR3_Q_MIN, ours.jnt_range[:7, 0])
  np.testing.assert_allclose(robot.FR3_Q_MAX, ours.jnt_range[:7, 1])
  assert ours.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
  tcp, _ = robot.tcp_pose(ours, robot.home_qpos(ours))
  np.testing.assert_allclose(tcp, [0.55443, 0.0, 0.52140], atol=1e-4)  # the stand-in's O_T_EE


def test_a_home_outside_the_arms_limits_is_refused():
  with pytest.raises(ValueError, match="home=.*within the fr3's limits"):
    robot.load_model(arm="fr3", home=(0.0, 0.0, 0.0, -0.1, 0.0, 1.57, 0.785))  # joint 4 > -0.1518
  with pytest.raises(ValueError, match="arm='ur5' is unknown"):
    robot.load_model(arm="ur5")


def _from_tcp(model, body):
  """(3,) m, a world body's position relative to the TCP, both at the model's home."""
  data = mujoco.MjData(model)
  data.qpos[:] = robot.home_qpos(model)
  mujoco.mj_kinematics(model, data)
  return data.xpos[model.body(body).id] - data.site(robot.TCP_SITE).xpos


@pytest.mark.parametrize("scene,body", [("drawer", "scene/drawer"), ("push", "scene/cube"),
                                        ("cup_drop", "scene/ball0"), ("tray", "scene/box0")])
def test_another_arms_scene_objects_sit_at_its_tcp_as_at_the_pandas(scene, body):
  # The scene files place their objects for the Panda's home TCP; the FR3's home TCP is 25 cm
  # further out, where the drawer's handle and the cube would be out of reach.
  panda, fr3 = robot.load_model(scene), robot.load_model(scene, arm="fr3")
  np.testing.assert_allclose(_from_tcp(fr3, body), _from_tcp(panda, body), atol=1e-9)
  # The FR3 holds the cup and the tray flange up, as the Panda does; elsewhere its own home.
  expected = robot.Q_FLANGE_UP if scene in ("cup_drop", "tray") else robot.FR3_Q_HOME
  np.testing.assert_allclose(robot.home_qpos(fr3)[:7], expected)


def test_the_pandas_scenes_do_not_move():
  # The drawer's handle where scene_drawer.xml puts it: cabinet (0.51439, 0, 0.505) + (-0.23, 0, 0).
  data = mujoco.MjData(model := robot.load_model("drawer"))
  mujoco.mj_kinematics(model, data)
  np.testing.assert_allclose(data.site("scene/handle_site").xpos, [0.28439, 0.0, 0.505], atol=1e-12)


def test_a_home_whose_tcp_cannot_hold_the_scene_is_refused():
  # The FR3's own home holds the hand down: the cup would be upside down.
  with pytest.raises(ValueError, match="turned 180 deg from the Panda's at scene 'cup_drop'"):
    robot.load_model("cup_drop", arm="fr3", home=tuple(robot.FR3_Q_HOME))
