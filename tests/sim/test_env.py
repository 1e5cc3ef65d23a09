"""Compliance physics of the VIC-controlled Panda, checked against closed forms.

Each batched rollout below runs several robots with different stiffness, force and target at once
(one compile per shape); the expectations are the mass-spring-damper of eq. (3) with M = 1 kg,
D = 2 sqrt(K): static deflection force / K, and the critically damped step response.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpvic_jax import platform
from mpvic_jax.sim.env import EnvConfig, Excitation, FrankyTracker, ImpedanceEnv, Physics

STEPS = 30  # 3 s at 10 Hz


@pytest.fixture(scope="module")
def env():
  return ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), excitation=Excitation(enabled=False)))


@pytest.fixture(scope="module")
def rollout(env):
  return jax.jit(env.rollout)


def run(env, rollout, stiffness, force, target):
  """stiffness, force, target: (N, 3) held for STEPS steps. Returns transitions (T, N, ...)."""
  n = len(stiffness)
  state = env.reset_batch(jax.random.PRNGKey(0), n)
  state = state.replace(force=jnp.asarray(force, jnp.float32),
                        target=jnp.asarray(target, jnp.float32))
  k_seq = jnp.broadcast_to(jnp.asarray(stiffness, jnp.float32), (STEPS, n, 3))
  _, transitions = rollout(state, k_seq)
  return jax.tree.map(np.asarray, transitions)


@pytest.fixture(scope="module")
def compliance_runs(env, rollout):
  """Four robots: static pushes along each axis and diagonally, at different stiffness."""
  stiffness = [[500, 500, 500], [800, 800, 800], [300, 300, 300], [1500, 600, 1000]]
  force = [[10, 0, 0], [0, -15, 0], [0, 0, 8], [12, -6, 5]]
  target = np.zeros((4, 3))
  return np.array(stiffness, float), np.array(force, float), run(env, rollout, stiffness, force,
                                                                 target)


def test_constant_force_deflects_by_force_over_stiffness(compliance_runs):
  stiffness, force, tr = compliance_runs
  assert tr.valid.all()
  final = tr.next_obs[-1, :, :3]
  expected = force / stiffness
  np.testing.assert_allclose(final, expected, rtol=0.03, atol=2e-4)
  # At rest: the TCP velocity is ~0.
  assert np.abs(tr.next_obs[-1, :, 3:]).max() < 1e-3


def test_higher_stiffness_deviates_less(env, rollout):
  stiffness = [[200] * 3, [800] * 3, [2000] * 3, [3000] * 3]
  force = [[0, 15, -10]] * 4
  tr = run(env, rollout, stiffness, force, np.zeros((4, 3)))
  deviation = np.linalg.norm(tr.next_obs[-1, :, :3], axis=-1)
  assert np.all(np.diff(deviation) < 0), deviation


def test_settles_on_target_without_force(env, rollout):
  target = np.array([[0.05, -0.05, 0.03], [-0.08, 0.02, -0.06], [0.0, 0.09, 0.0],
                     [0.1, 0.1, 0.1]])
  tr = run(env, rollout, [[400] * 3, [1000] * 3, [2500] * 3, [200, 700, 1500]], np.zeros((4, 3)),
           target)
  np.testing.assert_allclose(tr.next_obs[-1, :, :3], target, atol=1e-3)


def test_step_response_is_the_critically_damped_mass_spring(env, rollout):
  """One axis, K = 100 N/m, M = 1 kg: x(t) = d (1 - (1 + w t) e^{-w t}), w = sqrt(K)."""
  step = 0.05
  tr = run(env, rollout, [[100, 100, 100]], [[0, 0, 0]], [[step, 0, 0]])
  t = 0.1 * np.arange(1, STEPS + 1)
  omega = 10.0
  expected = step * (1 - (1 + omega * t) * np.exp(-omega * t))
  x = tr.next_obs[:, 0, 0]
  assert np.max(np.abs(x - expected)) < 0.04 * step, np.c_[t, x, expected][:10]
  assert x.max() < step * 1.02  # critically damped: no overshoot
  # The other axes stay put.
  assert np.abs(tr.next_obs[:, 0, 1:3]).max() < 0.02 * step


def test_violent_commands_saturate_torques_but_stay_valid(env, rollout):
  """Max stiffness, max force, targets at the corners of the excitation box: the raw law asks for
  more than the Panda's torque limits (saturation > 1), the clipped torques keep it sound."""
  tr = run(env, rollout, [[3000] * 3, [3000] * 3], [[20, -20, 20], [-20, 20, -20]],
           [[0.1, -0.1, 0.1], [-0.1, 0.1, -0.1]])
  assert tr.valid.all()
  assert np.isfinite(tr.next_obs).all()
  assert tr.saturation.max() > 1.0
  # Still ends within a few mm of where K dx = force puts it.
  expected = np.array([[0.1, -0.1, 0.1], [-0.1, 0.1, -0.1]]) + np.array(
      [[20, -20, 20], [-20, 20, -20]]) / 3000
  np.testing.assert_allclose(tr.next_obs[-1, :, :3], expected, atol=5e-3)


def test_zero_stiffness_under_force_drifts_off_and_is_reset(env, rollout):
  """K = 0 with a steady push is a free mass: it runs into the joint limits, gets reset, counted."""
  tr = run(env, rollout, [[0, 0, 0]], [[0, 20, 0]], [[0, 0, 0]])
  assert not tr.valid.all()
  assert np.isfinite(tr.next_obs).all()


def test_same_key_same_rollout_bit_for_bit():
  env = ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), excitation=Excitation(), num_envs=3))
  fn = jax.jit(lambda key, k: env.rollout(env.reset_batch(key), k))
  k_seq = jax.random.uniform(jax.random.PRNGKey(1), (5, 3, 3), maxval=3000.0)
  a = jax.tree.map(np.asarray, fn(jax.random.PRNGKey(7), k_seq)[1])
  b = jax.tree.map(np.asarray, fn(jax.random.PRNGKey(7), k_seq)[1])
  c = jax.tree.map(np.asarray, fn(jax.random.PRNGKey(8), k_seq)[1])
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)
  assert not np.array_equal(a.force, c.force)
  # Excitation draws forces and targets within the paper's ranges, new ones every step.
  assert np.abs(a.force).max() <= 20.0 and np.abs(a.target).max() <= 0.1
  assert len(np.unique(a.force[:, 0, 0])) == 5


def test_diverged_robot_is_reset_and_counted(env):
  state = env.reset_batch(jax.random.PRNGKey(0), 3)
  qpos = env.physics.qpos(state.physics)
  qvel = env.physics.qvel(state.physics)
  qvel = qvel.at[0, 2].set(jnp.nan)        # robot 0: non-finite velocity
  qpos = qpos.at[1, 3].set(0.6)            # robot 1: joint 4 far past its upper limit
  state = state.replace(physics=jax.vmap(env.physics.init)(qpos, qvel))
  new_state, tr = jax.jit(env.step_batch)(state, jnp.full((3, 3), 500.0))
  np.testing.assert_array_equal(np.asarray(tr.valid), [False, False, True])
  np.testing.assert_array_equal(np.asarray(new_state.diverged), [1, 1, 0])
  assert np.isfinite(np.asarray(new_state.obs)).all()
  np.testing.assert_allclose(np.asarray(new_state.obs[:2]), 0.0, atol=1e-6)  # back at home


def test_nonfinite_stiffness_is_replaced_and_counted(env):
  state = env.reset_batch(jax.random.PRNGKey(0), 2)
  k = jnp.array([[jnp.nan, 500.0, 500.0], [500.0, 1e9, -5.0]])
  new_state, tr = jax.jit(env.step_batch)(state, k)
  np.testing.assert_array_equal(np.asarray(new_state.nonfinite_stiffness), [1, 0])
  np.testing.assert_allclose(np.asarray(tr.stiffness), [[0, 500, 500], [500, 3000, 0]])
  assert np.asarray(tr.valid).all()


def test_mjx_and_c_engine_agree():
  """The same step of two different robots simulated by MJX (on the CPU robot by robot, see
  ``ImpedanceEnv.batch_by_map``) and by MuJoCo's C engine (two implementations)."""
  def one_step(backend):
    e = ImpedanceEnv(EnvConfig(physics=Physics(backend=backend),
                               excitation=Excitation(enabled=False)))
    s = e.reset_batch(jax.random.PRNGKey(0), 2)
    s = s.replace(force=jnp.array([[8.0, -5.0, 3.0], [-12.0, 4.0, 9.0]]),
                  target=jnp.array([[0.03, 0.02, -0.04], [-0.05, 0.06, 0.01]]))
    _, tr = jax.jit(e.step_batch)(s, jnp.array([[300.0, 900.0, 1500.0], [2500.0, 100.0, 700.0]]))
    assert e.batch_by_map == (backend == "mjx" and platform.is_cpu())
    return np.asarray(tr.next_obs)
  c, m = one_step("c"), one_step("mjx")
  assert np.abs(c[0] - c[1]).max() > 0.01  # two different motions
  np.testing.assert_allclose(m[:, :3], c[:, :3], atol=2e-4)
  np.testing.assert_allclose(m[:, 3:], c[:, 3:], atol=5e-3)


@pytest.mark.parametrize("field, value", [
    ("stiffness_min", -1.0), ("stiffness_max", float("nan")), ("stiffness_max", float("inf")),
    ("num_envs", 0), ("num_envs", -4), ("scene", "moon"), ("physics", {"dt": 0.0}),
    ("physics", {"dt": 0.005}), ("control_dt", -0.01), ("env_dt", 0.105),
    ("excitation", {"force_range": -1.0}), ("physics", {"backend": "gpu-please"}),
    ("physics", {"solver_iterations": 0}), ("physics", {"ls_iterations": 2.5}),
    ("physics", {"platform": "abacus"}), ("physics", 0.002), ("excitation", {"rest_start": 1.5}),
    ("excitation", {"rest_stay": 1.0}), ("excitation", {"rest_stay": -0.1}),
    ("excitation", {"enabled": 1}), ("excitation", False), ("arm", {"name": "ur5"}),
    ("controller", "pid"), ("push_at", "elbow"), ("arm", {"home": (0.0,) * 6}),
    ("arm", {"home": (0.0, 0.0, 0.0, 0.0, 0.0, 1.57, 0.0)}),  # joint 4 above the Panda's -0.0698
    ("arm", "fr3"),
    ("tracker", {"stiffness_latency": 0.01}),  # the VIC has no tracker
    ("tracker", {"stiffness_rate": 100.0}), ("tracker", 0.01),
])
def test_bad_config_names_the_field(field, value):
  name = f"{field}.{next(iter(value))}" if isinstance(value, dict) else field
  with pytest.raises(ValueError, match=re.escape(name)):
    EnvConfig(**{field: value})


def test_an_excitation_is_no_bool():
  """Off is ``Excitation(enabled=False)``; truth-testing the sub-config is an error, so no code
  can read it as the flag it replaced."""
  with pytest.raises(TypeError, match="enabled"):
    bool(Excitation(enabled=False))


@pytest.mark.parametrize("fields, message", [
    ({"control_dt": 0.01, "physics": Physics(dt=0.002)},
     "controller='franky' runs at franky's 1 kHz"),
    ({"stiffness_latency": 0.2}, "tracker.stiffness_latency=0.2 must be a finite number in"),
    ({"stiffness_latency": 0.0005}, "tracker.stiffness_latency=0.0005 must be a whole multiple"),
    ({"stiffness_rate": 0.0}, "tracker.stiffness_rate=0.0 must be a finite number > 0"),
    ({"gains_time_constant": 0.0}, "tracker.gains_time_constant=0.0"),
    ({"rotational_stiffness": 1000.0}, "tracker.rotational_stiffness=1000.0"),
    ({"joint_limit_margin": -0.1}, "tracker.joint_limit_margin=-0.1"),
])
def test_bad_franky_settings_name_the_field(fields, message):
  base = {"controller": "franky", "physics": Physics(dt=0.001), "control_dt": 0.001, "env_dt": 0.2}
  tracker = {k: v for k, v in fields.items() if k in FrankyTracker.__dataclass_fields__}
  rest = {k: v for k, v in fields.items() if k not in tracker}
  with pytest.raises(ValueError, match=re.escape(message)):
    EnvConfig(**{**base, **rest}, tracker=tracker)


def test_min_above_max_and_empty_horizon_rejected(env):
  with pytest.raises(ValueError, match="stiffness_min"):
    EnvConfig(stiffness_min=2000.0, stiffness_max=1000.0)
  state = env.reset_batch(jax.random.PRNGKey(0), 2)
  with pytest.raises(ValueError, match="T >= 1"):
    env.rollout(state, jnp.zeros((0, 2, 3)))


def test_quiet_phases_are_exact_rests_of_the_expected_frequency_and_length():
  """rest_start p, rest_stay q: a two-state Markov chain, stationary quiet fraction
  p / (p + 1 - q), mean quiet-phase length 1 / (1 - q); in a phase the arm settles at home."""
  p, q, n, steps = 0.3, 0.8, 16, 60
  env = ImpedanceEnv(EnvConfig(physics=Physics(backend="c"),
                               excitation=Excitation(rest_start=p, rest_stay=q)))
  _, tr = jax.jit(env.rollout)(env.reset_batch(jax.random.PRNGKey(3), n),
                               jnp.full((steps, n, 3), 1500.0))
  force, target, valid = np.asarray(tr.force), np.asarray(tr.target), np.asarray(tr.valid)
  quiet = np.all(force == 0.0, axis=-1) & np.all(target == 0.0, axis=-1)  # (T, N)
  assert (quiet == np.any((force == 0.0) | (target == 0.0), axis=-1)).all()  # all or nothing
  np.testing.assert_allclose(quiet[1:].mean(), p / (p + 1 - q), atol=0.08)
  stays = quiet[1:][quiet[:-1]]
  np.testing.assert_allclose(stays.mean(), q, atol=0.06)
  # after 5 quiet steps (0.5 s, ~19 time constants of K = 1500 N/m, M = 1 kg) the arm rests home
  run = np.zeros(n, int)
  settled = []
  obs = np.asarray(tr.next_obs)
  for t in range(steps):
    run = np.where(quiet[t], run + 1, 0)
    settled += list(obs[t][(run >= 5) & valid[t]])
  assert len(settled) > 10
  settled = np.asarray(settled)
  assert np.abs(settled[:, :3]).max() < 1e-3 and np.abs(settled[:, 3:]).max() < 1e-2


def test_default_excitation_has_no_quiet_steps():
  env = ImpedanceEnv(EnvConfig(physics=Physics(backend="c")))
  _, tr = jax.jit(env.rollout)(env.reset_batch(jax.random.PRNGKey(3), 4),
                               jnp.full((5, 4, 3), 500.0))
  assert (np.abs(np.asarray(tr.force)) > 0).all()
