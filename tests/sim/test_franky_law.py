"""franky's tracker law (``sim.franky_law``) against closed forms of its terms, and the FR3 under
it in the simulation against the physics of a spring: the arm settles at F / K."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpvic_jax.sim import franky_law, physics, robot
from mpvic_jax.sim.env import (
  Arm,
  DomainRandomisation,
  EnvConfig,
  Excitation,
  ImpedanceEnv,
  Physics,
)
from mpvic_jax.sim.env_config import robot_prior

DT = 0.001


@pytest.fixture(scope="module")
def arm():
  """The FR3 sensed at its home, moving (qd != 0)."""
  model = robot.load_model(arm="fr3", physics_dt=DT)
  c = physics.CPhysics(model, substeps=1)
  qd = np.random.default_rng(0).normal(0.0, 0.3, 7)
  return c.sense(c.init(robot.home_qpos(model), qd))


@pytest.fixture(scope="module")
def params():
  spec = robot.ARMS["fr3"]
  return franky_law.FrankyParams.default(spec.q_min, spec.q_max, spec.tau_max)


def test_gains_follow_a_first_order_filter_with_critical_damping(arm, params):
  """Held set gains: K_c(n) = K + (K_0 - K)(1 - a)^n, a = 1 - exp(-dt / T), and D_c -> 2 sqrt(K)."""
  state = franky_law.settled(jnp.full(3, 200.0), arm.tcp_pos, params)
  goal = jnp.array([2000.0, 800.0, 200.0])
  tick = jax.jit(lambda s: franky_law.tick(arm, s, goal, arm.tcp_pos, arm.tcp_rot, params, DT)[1])
  for _ in range(100):
    state = tick(state)
  decay = np.exp(-100 * DT / 0.1)
  np.testing.assert_allclose(state.stiffness[:3], goal + (200.0 - goal) * decay, rtol=1e-4)
  assert state.stiffness[2] == 200.0 and np.all(state.stiffness[3:] == 30.0)  # snapped: settled
  for _ in range(900):
    state = tick(state)
  np.testing.assert_allclose(state.damping[:3], 2.0 * np.sqrt(goal), rtol=1e-3)


def test_torque_is_the_impedance_wrench_through_the_jacobian(arm, params):
  """Settled gains, a small error: tau - bias = J^T (-K e - D J qd), limited to 1 N m per tick."""
  k = jnp.array([1000.0, 500.0, 2000.0])
  target = arm.tcp_pos + jnp.array([0.002, -0.001, 0.0005])
  state = franky_law.settled(k, target, params)
  jac, qd = np.asarray(arm.jacobian, np.float64), np.asarray(arm.qd, np.float64)
  k6, d6 = np.concatenate([k, [30.0] * 3]), 2.0 * np.sqrt(np.concatenate([k, [30.0] * 3]))
  error = np.concatenate([np.asarray(arm.tcp_pos - target), np.zeros(3)])
  wrench = -k6 * error - d6 * (jac @ qd)
  expected = np.clip(jac.T @ wrench, -1.0, 1.0)  # from a zero last command: the rate limit
  tau, new, _ = franky_law.tick(arm, state, k, target, arm.tcp_rot, params, DT)
  np.testing.assert_allclose(tau - arm.bias, expected, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(new.torque, expected, rtol=1e-4, atol=1e-4)
  # With the last command already there, the law's torque is the wrench's, unlimited.
  state = state._replace(torque=jnp.asarray(jac.T @ wrench, jnp.float32))
  tau, _, _ = franky_law.tick(arm, state, k, target, arm.tcp_rot, params, DT)
  np.testing.assert_allclose(tau - arm.bias, jac.T @ wrench, rtol=1e-3, atol=1e-3)


def test_the_position_error_is_clipped_per_axis(arm, params):
  """A target 0.5 m away pulls as hard as one 0.1 m away (franky's translational clip)."""
  still = arm._replace(qd=jnp.zeros(7))
  k = jnp.full(3, 1000.0)
  state = franky_law.settled(k, arm.tcp_pos, params)
  free = params.replace(max_delta_tau=jnp.float32(1e6), tau_max=jnp.full(7, 1e6))  # no limits
  far, _, _ = franky_law.tick(still, state, k, arm.tcp_pos + jnp.array([0.5, 0, 0]), arm.tcp_rot,
                              free, DT)
  near, _, _ = franky_law.tick(still, state, k, arm.tcp_pos + jnp.array([0.1, 0, 0]),
                               arm.tcp_rot, free, DT)
  np.testing.assert_allclose(far, near, rtol=1e-5)
  assert not np.allclose(near, still.bias)


def test_joint_limit_repulsion_matches_frankys_formula(params):
  """Inside the activation band: 4 (exp(p) - 1) + 1 * |qd into the limit|, at most 5 N m."""
  q = np.asarray(robot.FR3_Q_HOME, np.float32).copy()
  qd = np.zeros(7, np.float32)
  q[0] = robot.FR3_Q_MAX[0] - 0.05  # half-way into the 0.1 rad band: p = 0.5
  qd[0] = 0.2
  q[1] = robot.FR3_Q_MIN[1] + 0.01  # deep: p = 0.9, capped at 5 N m
  tau = np.asarray(franky_law.joint_limit_torque(jnp.asarray(q), jnp.asarray(qd), params))
  assert tau[0] == pytest.approx(-(4.0 * (np.exp(0.5) - 1.0) + 1.0 * 0.2), rel=1e-4)
  assert tau[1] == pytest.approx(min(4.0 * (np.exp(0.9) - 1.0), 5.0), rel=1e-4)
  assert np.all(tau[2:] == 0.0)


def test_fr3_under_frankys_law_settles_at_force_over_stiffness():
  """Without joint friction, a push F on the hand settles the TCP at F / K along it (a spring)."""
  config = EnvConfig(arm=Arm("fr3"), controller="franky", physics=Physics(dt=DT, backend="c"),
                     control_dt=DT, env_dt=0.5, excitation=Excitation(enabled=False),
                     push_at="hand", randomisation=DomainRandomisation(friction=(0.0, 0.0)))
  env = ImpedanceEnv(config)
  state = env.reset_batch(jax.random.PRNGKey(0), 2)
  state = state.replace(force=jnp.array([[8.0, 0.0, 0.0], [0.0, 0.0, -8.0]]))
  k = jnp.tile(jnp.array([800.0, 800.0, 1600.0]), (4, 2, 1))
  _, tr = jax.jit(env.rollout)(state, k)
  final = np.asarray(tr.next_obs[-1, :, :3])
  assert final[0, 0] == pytest.approx(8.0 / 800.0, rel=0.03)
  assert final[1, 2] == pytest.approx(-8.0 / 1600.0, rel=0.03)
  assert bool(tr.valid.all())
  # K_prev, what the tracker was given before each step: its reset setting, then the step's own
  np.testing.assert_allclose(tr.prev_stiffness[0], np.full((2, 3), env.mid_stiffness))
  np.testing.assert_allclose(tr.prev_stiffness[1:], tr.stiffness[:-1])


def test_mjx_honours_the_fr3s_joint_friction():
  """One 5 Hz step of the robot prior's simulation (franky's law, FR3 friction, implicitfast) by
  MJX and by MuJoCo's C engine agree far closer than the friction moves the arm. Sensing the
  contact force, both read the push alone: the joints' dry friction (a constraint in MuJoCo) is
  no external force, as a Franka's link-side torque sensors do not see it."""
  push = jnp.array([[8.0, -5.0, 3.0], [-12.0, 4.0, 9.0]])

  def one_step(backend, **overrides):
    prior = robot_prior("fr3")
    env = ImpedanceEnv(EnvConfig(**{**prior, "physics": dataclasses.replace(prior["physics"],
                                                                            backend=backend),
                                    "excitation": Excitation(enabled=False),
                                    "sense_contact_force": True, **overrides}))
    state = env.reset_batch(jax.random.PRNGKey(0), 2).replace(force=push)
    _, tr = jax.jit(env.step_batch)(state, jnp.array([[300.0, 900.0, 1500.0],
                                                      [2500.0, 100.0, 700.0]]))
    return np.asarray(tr.next_obs[:, :3]), np.asarray(tr.force)
  (c, c_force), (m, m_force) = one_step("c"), one_step("mjx")
  frictionless, _ = one_step("c", randomisation=DomainRandomisation(friction=(0.0, 0.0)))
  assert np.abs(frictionless - c).max() > 2e-3  # the friction matters: mm
  np.testing.assert_allclose(m, c, atol=2e-4)
  np.testing.assert_allclose(c_force, push, atol=1e-3)
  np.testing.assert_allclose(m_force, push, atol=1e-3)
