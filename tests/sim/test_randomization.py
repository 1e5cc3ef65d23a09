"""Domain randomisation of the arm (``EnvConfig.randomisation``) against independent
expectations: MuJoCo stepped by hand with the drawn joints, the static sag that a gravity error
gives under the nominal VIC (closed form from the nominal model), and noise that touches only the
reading."""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mpvic_jax.sim import physics, robot
from mpvic_jax.sim.controller import VICParams
from mpvic_jax.sim.env import (
  Arm,
  DomainRandomisation,
  EnvConfig,
  Excitation,
  ImpedanceEnv,
  Physics,
)

DR = DomainRandomisation(link_mass=0.3, damping=(0.0, 0.5), friction=(0.0, 1.5), delay=0.004)


def test_drawn_joints_are_what_mujoco_stepped_by_hand_simulates():
  """``advance`` with a robot's damping, friction and a 2-step actuation delay against mj_step on
  a model with those values, the last ctrl applied for the first two of the five steps. Both
  backends (MJX on its own compile: one step of one robot)."""
  model = robot.load_model("free_space", solver_iterations=1, ls_iterations=4)
  n = robot.N_JOINTS
  damping = np.array([0.4, 0.1, 0.3, 0.05, 0.2, 0.45, 0.15])
  friction = np.array([1.2, 0.9, 0.3, 1.4, 0.6, 0.1, 0.8])
  qpos = model.key("home").qpos.copy()
  qvel = np.array([0.5, -0.4, 0.3, 0.8, -0.6, 0.9, -1.0])
  prev = np.array([1.0, -30.0, 2.0, 15.0, -1.0, 2.0, -1.0])
  ctrl = np.array([5.0, -20.0, 3.0, 10.0, -2.0, 4.0, -3.0])
  qfrc = np.array([1.0, 0.5, -0.5, 0.2, 0.0, 0.1, -0.1])

  ref_model = copy.copy(model)
  ref_model.dof_damping[:n], ref_model.dof_frictionloss[:n] = damping, friction
  d = mujoco.MjData(ref_model)
  d.qpos[:], d.qvel[:], d.qfrc_applied[:] = qpos, qvel, qfrc
  for i in range(5):
    d.ctrl[:] = prev if i < 2 else ctrl
    mujoco.mj_step(ref_model, d)
  # Without the delay, damping and friction the motion is another one.
  plain = mujoco.MjData(model)
  plain.qpos[:], plain.qvel[:], plain.qfrc_applied[:], plain.ctrl[:] = qpos, qvel, qfrc, ctrl
  for _ in range(5):
    mujoco.mj_step(model, plain)
  assert np.abs(plain.qvel - d.qvel).max() > 0.05

  f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
  joints = physics.Joints(f32(damping), f32(friction), jnp.asarray(2, jnp.int32), f32(prev))
  for backend, atol in (("c", 2e-5), ("mjx", 2e-3)):
    phys = physics.make_physics(model, backend, 5, joint_params=True)
    out = jax.jit(lambda s: phys.advance(s, f32(ctrl), f32(qfrc), None, joints))(
        phys.init(f32(qpos), f32(qvel)))
    np.testing.assert_allclose(phys.qvel(out), d.qvel, atol=atol, err_msg=backend)
    np.testing.assert_allclose(phys.qpos(out), d.qpos, atol=atol / 10, err_msg=backend)


@pytest.fixture(scope="module")
def dr_env():
  return ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), excitation=Excitation(enabled=False),
                                randomisation=DR))


def test_heavier_links_sag_as_the_nominal_vic_predicts(dr_env):
  """Links 1-7 at 1.3x, 1x and 0.7x their mass under a VIC that senses the nominal ones, K =
  1 000 N/m, no force. At rest the VIC's law gives alpha = J M^-1 (g_true - g_nominal) exactly
  (J M^-1 removes the null-space torque), so the TCP settles M_a alpha_lin / K off its target."""
  env, n = dr_env, robot.N_JOINTS
  scales = np.array([1.3, 1.0, 0.7])
  state = env.reset_batch(jax.random.PRNGKey(0), 3)
  nominal = np.asarray(env.nominal_dynamics.link_mass)
  state = state.replace(dynamics=state.dynamics._replace(
      link_mass=jnp.asarray(scales[:, None] * nominal, jnp.float32),
      damping=jnp.full((3, n), 0.1), friction=jnp.zeros((3, n)),
      delay=jnp.zeros(3, jnp.int32)))
  stiffness = 1000.0
  _, tr = jax.jit(env.rollout)(state, jnp.full((40, 3, 3), stiffness))
  sag = np.asarray(tr.next_obs[-1, :, :3])
  assert np.abs(np.asarray(tr.next_obs[-1, :, 3:])).max() < 1e-3  # at rest

  model, qpos = env.mj_model, np.asarray(env.home_qpos)
  links = [model.body(b).id for b in robot.LINK_BODIES]
  apparent_mass = float(VICParams.default().apparent_mass)
  for scale, got in zip(scales, sag):
    true = copy.copy(model)
    true.body_mass[links] *= scale
    gravity = []
    for m in (true, model):
      d = mujoco.MjData(m)
      d.qpos[:] = qpos
      mujoco.mj_forward(m, d)
      gravity.append(d.qfrc_bias[:n].copy())
      if m is model:
        full_m = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full_m)
        jac = np.zeros((6, m.nv))
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], m.site(robot.TCP_SITE).id)
    alpha = jac[:, :n] @ np.linalg.solve(full_m[:n, :n], gravity[0] - gravity[1])  # J M^-1 dg
    want = -apparent_mass * alpha[:3] / stiffness  # the VIC pulls back by K dx / M_a
    np.testing.assert_allclose(got, want, atol=2e-5 + 0.03 * np.abs(want).max(),
                               err_msg=f"scale {scale}")
  assert sag[0, 2] < -1e-3 < 1e-3 < sag[2, 2]  # heavier sinks, lighter rises
  assert np.abs(sag[1]).max() < 2e-4  # the nominal arm holds its target


def test_draws_follow_the_ranges_and_the_seed(dr_env):
  env = dr_env
  a = env.reset_batch(jax.random.PRNGKey(3), 64)
  b = env.reset_batch(jax.random.PRNGKey(3), 64)
  c = env.reset_batch(jax.random.PRNGKey(4), 64)
  jax.tree.map(np.testing.assert_array_equal, a.dynamics, b.dynamics)
  assert not np.array_equal(a.dynamics.damping, c.dynamics.damping)
  dyn = jax.tree.map(np.asarray, a.dynamics)
  ratio = dyn.link_mass / np.asarray(env.nominal_dynamics.link_mass)
  assert 0.7 <= ratio.min() < 0.75 and 1.25 < ratio.max() <= 1.3
  assert 0.0 <= dyn.damping.min() and dyn.damping.max() <= 0.5
  assert 0.0 <= dyn.friction.min() and dyn.friction.max() <= 1.5 and dyn.friction.max() > 1.3
  assert set(dyn.delay.tolist()) == {0, 1, 2}  # 0.004 s = 2 physics steps of 2 ms
  # The draws have a stream of their own: the excitation is the unrandomised env's.
  plain = ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), num_envs=4))
  randomized = ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), num_envs=4, randomisation=DR))
  p, r = plain.reset_batch(jax.random.PRNGKey(5)), randomized.reset_batch(jax.random.PRNGKey(5))
  np.testing.assert_array_equal(p.force, r.force)
  np.testing.assert_array_equal(p.target, r.target)


def test_force_noise_touches_only_the_recorded_force():
  """The same robots with and without 2 N of sensor noise: the same motion, the transitions'
  force off the applied one by zero-mean noise of that standard deviation."""
  runs = []
  for noise in (0.0, 2.0):
    env = ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), num_envs=16,
                                  randomisation=DomainRandomisation(force_noise=noise)))
    state = env.reset_batch(jax.random.PRNGKey(1))
    _, tr = jax.jit(env.rollout)(state, jnp.full((10, 16, 3), 800.0))
    runs.append(jax.tree.map(np.asarray, tr))
  clean, noisy = runs
  np.testing.assert_array_equal(noisy.next_obs, clean.next_obs)
  error = (noisy.force - clean.force).ravel()
  assert abs(error.mean()) < 0.3 and 1.7 < error.std() < 2.3  # 480 draws of N(0, 2 N)


def test_relative_draws_payload_and_force_bias():
  """joint_scale scales the arm's own per-joint damping and friction (the FR3's differ by
  joint), payload adds a mass at the hand that the controller does not know (under franky's
  law, without friction: the hand sags by the extra m g / K_z), force_bias offsets only the
  recorded force, by one constant per robot."""
  base = dict(arm=Arm("fr3"), controller="franky", physics=Physics(dt=0.001, backend="c"),
              control_dt=0.001, env_dt=0.5, excitation=Excitation(enabled=False), num_envs=8)
  env = ImpedanceEnv(EnvConfig(**base, randomisation=DomainRandomisation(
      joint_scale=(0.5, 2.0), payload=0.8, force_bias=2.0)))
  state = env.reset_batch(jax.random.PRNGKey(2))
  dyn = jax.tree.map(np.asarray, state.dynamics)
  model = env.mj_model
  for field, nominal in (("damping", model.dof_damping[:7]),
                         ("friction", model.dof_frictionloss[:7])):
    ratio = getattr(dyn, field) / nominal
    assert 0.5 <= ratio.min() < 0.7 and 1.8 < ratio.max() <= 2.0, field
  hand = model.body_mass[model.body("ee/hand").id]
  extra = dyn.link_mass[:, -1] - hand
  assert extra.min() >= 0.0 and extra.max() <= 0.8 and extra.std() > 0.1
  assert np.abs(dyn.force_bias).max() <= 2.0 and dyn.force_bias.std() > 0.5

  # Frictionless, no bias: the payload alone against the spring.
  sag_env = ImpedanceEnv(EnvConfig(**{**base, "num_envs": 2}, randomisation=DomainRandomisation(
      joint_scale=(0.0, 0.0), payload=0.8)))
  state = sag_env.reset_batch(jax.random.PRNGKey(2))
  k = 1000.0
  _, tr = jax.jit(sag_env.rollout)(state, jnp.full((4, 2, 3), k))
  payload = np.asarray(state.dynamics.link_mass[:, -1]) - hand
  np.testing.assert_allclose(np.asarray(tr.next_obs[-1, :, 2]), -payload * 9.81 / k, rtol=0.05,
                             atol=2e-4)

  # The bias: the recorded force is the applied one plus the robot's constant.
  biased = ImpedanceEnv(EnvConfig(**{**base, "excitation": Excitation()},
                                  randomisation=DomainRandomisation(force_bias=2.0)))
  state = biased.reset_batch(jax.random.PRNGKey(4))
  applied = np.asarray(state.force)
  _, tr = jax.jit(biased.step_batch)(state, jnp.full((8, 3), 800.0))
  np.testing.assert_allclose(np.asarray(tr.force),
                             applied + np.asarray(state.dynamics.force_bias), rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("field, value", [
    ("link_mass", 1.0), ("link_mass", -0.1), ("damping", (0.5, 0.1)),
    ("damping", (-1.0, 0.0)), ("friction", (0.0, float("nan"))), ("friction", 1.0),
    ("delay", 0.02), ("delay", -0.001), ("force_noise", float("inf")),
    ("joint_scale", (2.0, 1.0)), ("payload", -0.5), ("payload", 10.0),
    ("force_bias", float("nan")),
])
def test_bad_randomisation_names_the_field(field, value):
  with pytest.raises(ValueError, match=f"randomisation.{field}"):
    EnvConfig(randomisation={field: value})  # a delay past control_dt: the env's check
  if field == "link_mass":
    with pytest.raises(ValueError, match="randomisation.joint_scale scales the model's own"):
      DomainRandomisation(joint_scale=(0.5, 1.5), friction=(0.0, 1.0))
    with pytest.raises(ValueError, match="randomisation=.* must be a DomainRandomisation"):
      EnvConfig(randomisation=0.3)


def test_the_payload_sits_on_every_scenes_end_effector():
  """The unknown payload goes on the end effector's root body in every scene (the hand, the
  pusher of task c's held-out set, the tray), the last of the drawn bodies."""
  for scene, body in (("free_space", "ee/hand"), ("push", "ee/pusher"), ("tray", "ee/tray")):
    env = ImpedanceEnv(EnvConfig(scene=scene, physics=Physics(backend="c"), num_envs=2,
                                 randomisation=DomainRandomisation(payload=0.5)))
    nominal = env.mj_model.body(body).mass[0]
    state = env.reset_batch(jax.random.PRNGKey(1))
    drawn = np.asarray(state.dynamics.link_mass)[:, -1]
    assert np.all((drawn >= nominal) & (drawn <= nominal + 0.5)) and np.ptp(drawn) > 0, scene
