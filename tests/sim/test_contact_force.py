"""The wrist force estimated from the arm's constraint torques, against MuJoCo's own contact forces.

The pusher presses down on the table of the push scene (target 5 cm below the tip, K = 1000 N/m).
Independent expectation: the sum over the tip's contacts of ``mujoco.mj_contactForce`` rotated to
the world frame (the table's force on the robot), computed by the C engine at the same state and
torque, equals ``external_force_estimate`` (J^T-inverse of qfrc_constraint).
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mpvic_jax.sim import physics as physics_lib
from mpvic_jax.sim.controller import external_force_estimate, vic_torque
from mpvic_jax.sim.env import EnvConfig, Excitation, ImpedanceEnv, Physics

TARGET = np.array([-0.05, 0.0, -0.05], np.float32)  # beside the cube, below the table top
K = 1000.0


@pytest.fixture(scope="module")
def pressed():
  env = ImpedanceEnv(EnvConfig(scene="push", excitation=Excitation(enabled=False),
                               sense_contact_force=True,
                               physics=Physics(backend="c", solver_iterations=4, ls_iterations=8)))
  state = env.reset(jax.random.PRNGKey(0)).replace(target=jnp.asarray(TARGET))

  def step(s, _):
    s, tr = env.step(s, jnp.full(3, K))
    return s, tr.force

  state, forces = jax.jit(lambda s: jax.lax.scan(step, s, None, length=15))(state)
  return env, state, np.asarray(forces)


def contact_force_on_robot(model, data):
  """(3,) world-frame sum of the contact forces on robot geoms (contype 2), from MuJoCo."""
  total = np.zeros(3)
  wrench = np.zeros(6)
  for i in range(data.ncon):
    contact = data.contact[i]
    robot_first = model.geom_contype[contact.geom1] == 2
    robot_second = model.geom_contype[contact.geom2] == 2
    if robot_first == robot_second:
      continue
    mujoco.mj_contactForce(model, data, i, wrench)
    frame = contact.frame.reshape(3, 3)  # rows: normal (geom1 -> geom2), tangents
    on_second = frame.T @ wrench[:3]  # the force on geom2, world frame
    total += on_second if robot_second else -on_second
  return total


def test_estimate_matches_mujocos_contact_forces(pressed):
  env, state, forces = pressed
  model = env.mj_model
  assert forces[-1][2] > 10.0  # pressed: the table pushes up (env on robot, +z)
  # Recompute the last VIC torque at the final state and let the C engine solve the contacts.
  tau, _ = vic_torque(state.arm, jnp.full(3, K), env.home_tcp_pos + TARGET, env.home_tcp_rot,
                      state.force, env.vic_params)
  data = mujoco.MjData(model)
  mujoco.mj_setState(model, data, np.asarray(state.physics.state, np.float64),
                     physics_lib._FULLPHYSICS)
  data.ctrl[:] = np.asarray(tau)
  mujoco.mj_forward(model, data)
  expected = contact_force_on_robot(model, data)
  assert data.ncon > 0 and expected[2] > 10.0
  arm = state.arm._replace(tau_constraint=jnp.asarray(data.qfrc_constraint[:7], jnp.float32))
  estimate = np.asarray(external_force_estimate(arm))
  np.testing.assert_allclose(estimate, expected, atol=0.02 * np.linalg.norm(expected))
  # and the env's own reading at the end (it senses after each VIC update) agrees
  np.testing.assert_allclose(np.asarray(external_force_estimate(state.arm)), expected,
                             atol=0.05 * np.linalg.norm(expected))


def test_pressing_is_steady(pressed):
  """The press settles: the last steps' sensed forces agree; the tip only creeps (friction holds
  it short of its x target)."""
  _, state, forces = pressed
  np.testing.assert_allclose(forces[-1], forces[-3], atol=0.02 * np.linalg.norm(forces[-1]))
  assert np.linalg.norm(np.asarray(state.obs[3:])) < 1e-2


def test_free_space_senses_no_contact_force():
  env = ImpedanceEnv(EnvConfig(excitation=Excitation(), sense_contact_force=True,
                               physics=Physics(backend="c")))
  state = env.reset(jax.random.PRNGKey(1))
  state, tr = jax.jit(env.step)(state, jnp.full(3, 800.0))
  plain = ImpedanceEnv(dataclasses.replace(env.config, sense_contact_force=False))
  _, tr_plain = jax.jit(plain.step)(plain.reset(jax.random.PRNGKey(1)), jnp.full(3, 800.0))
  np.testing.assert_allclose(np.asarray(tr.force), np.asarray(tr_plain.force), atol=1e-4)
  np.testing.assert_allclose(np.asarray(tr.next_obs), np.asarray(tr_plain.next_obs), atol=1e-6)


@pytest.mark.parametrize("scene", ["cup_drop", "tray"])
def test_cup_and_tray_open_upwards_at_home(scene):
  from mpvic_jax.sim import robot
  model = robot.load_model(scene)
  _, rot = robot.tcp_pose(model, robot.home_qpos(model))
  assert rot[2, 2] > 0.999  # the TCP z axis (out of the cup / tray) points up


def test_ball_resting_in_the_cup_weighs_m_g():
  """A 0.25 kg ball put into the cup: the sensed force settles at its weight, -m g along z."""
  env = ImpedanceEnv(EnvConfig(scene="cup_drop", excitation=Excitation(enabled=False),
                               sense_contact_force=True,
                               physics=Physics(backend="c", solver_iterations=4, ls_iterations=8)))
  model = env.mj_model
  ball = model.body("scene/ball1")
  assert abs(model.body_mass[ball.id] - 0.25) < 1e-9
  adr = model.jnt_qposadr[ball.jntadr[0]]
  state = env.reset(jax.random.PRNGKey(0))
  qpos = np.asarray(env.physics.qpos(state.physics)).copy()
  qpos[adr:adr + 3] = np.asarray(env.home_tcp_pos) + [0.0, 0.0, 0.04]
  phys = env.physics.init(jnp.asarray(qpos), jnp.zeros(model.nv))
  state = state.replace(physics=phys, arm=env.physics.sense(phys))

  def step(s, _):
    s, tr = env.step(s, jnp.full(3, 1500.0))
    return s, (tr.force, tr.valid)

  state, (forces, valid) = jax.jit(lambda s: jax.lax.scan(step, s, None, length=20))(state)
  forces = np.asarray(forces)
  assert np.all(np.asarray(valid))
  np.testing.assert_allclose(forces[-5:].mean(axis=0), [0.0, 0.0, -0.25 * 9.81], atol=0.15)
  assert np.linalg.norm(np.asarray(state.obs[:3])) < 0.01  # the arm holds near home
