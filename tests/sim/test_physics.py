"""The MJX backend's fused physics step against plain ``mjx.step`` (a second implementation),
and the skipped wrist sensors against a model that computes them."""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mpvic_jax.sim import physics, robot


def test_mjx_advance_and_sense_match_plain_mjx_step():
  """``MjxPhysics`` keeps the position/velocity stages current and skips them in the first
  physics step of each ``advance``; the result must be what ``substeps`` plain ``mjx.step`` calls
  and a fresh forward pass give, for a moving arm (the
  joint-limit constraint rows are solved in every step)."""
  model = robot.load_model("free_space")
  backend = physics.MjxPhysics(model, substeps=5)
  assert backend.stages_current
  qpos = jnp.asarray(model.key("home").qpos, jnp.float32)
  qvel = jnp.asarray([0.5, -0.4, 0.3, 0.8, -0.6, 0.9, -1.0], jnp.float32)
  ctrl = jnp.asarray([5.0, -20.0, 3.0, 10.0, -2.0, 4.0, -3.0], jnp.float32)
  qfrc = jnp.asarray([1.0, 0.5, -0.5, 0.2, 0.0, 0.1, -0.1], jnp.float32)
  mx = backend.model

  def plain(qpos, qvel, updates):
    d = mjx.make_data(model).replace(qpos=qpos, qvel=qvel, ctrl=ctrl, qfrc_applied=qfrc)
    d = jax.lax.fori_loop(0, 5 * updates, lambda _, d: mjx.step(mx, d), d)
    return mjx.fwd_velocity(mx, mjx.fwd_position(mx, d))

  def fused(qpos, qvel, updates):
    d = backend.init(qpos, qvel)
    return jax.lax.fori_loop(0, updates, lambda _, d: backend.advance(d, ctrl, qfrc), d)

  @jax.jit
  def both(qpos, qvel):
    a, b = plain(qpos, qvel, 4), fused(qpos, qvel, 4)
    return a, b, backend.sense(b)

  want, got, arm = both(qpos, qvel)
  np.testing.assert_allclose(got.qpos, want.qpos, atol=1e-5)
  np.testing.assert_allclose(got.qvel, want.qvel, atol=1e-4)
  np.testing.assert_allclose(arm.mass_matrix, mjx.full_m(mx, want)[:7, :7], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(arm.bias, want.qfrc_bias[:7], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(arm.tcp_pos, want.site_xpos[model.site(robot.TCP_SITE).id], atol=1e-5)
  np.testing.assert_allclose(arm.tau_constraint, want.qfrc_constraint[:7], atol=1e-3)
  assert np.abs(np.asarray(got.qpos) - np.asarray(qpos)).max() > 0.01  # it did move


def test_mass_randomised_mjx_backend_recomputes_every_call():
  model = robot.load_model("push")
  cube = model.body("scene/cube").id
  assert not physics.MjxPhysics(model, substeps=5, mass_bodies=(cube,)).stages_current


def test_wrist_sensors_are_not_computed_and_dynamics_unchanged():
  """The scenes' models skip the F/T sensors; enabling them again changes only sensordata."""
  model = robot.load_model("free_space")
  with_sensors = copy.copy(model)
  with_sensors.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
  finals = []
  for m in (model, with_sensors):
    data = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, data, m.key("home").id)
    data.ctrl[:] = 2.0
    for _ in range(50):
      mujoco.mj_step(m, data)
    finals.append((data.qpos.copy(), data.qvel.copy(), data.sensordata.copy()))
  np.testing.assert_array_equal(finals[0][0], finals[1][0])
  np.testing.assert_array_equal(finals[0][1], finals[1][1])
  assert not finals[0][2].any() and np.abs(finals[1][2]).max() > 0.1
