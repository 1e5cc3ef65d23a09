"""Task a as a brax Env: schedule, reward, Hooke's-law physics, and deep MPVIC on it.

Independent expectations: the force schedule's closed form, eq. (7) written again in numpy, the
quasi-static displacement f / K of a spring (the 0.2 Hz force is far below the arm's ~5 Hz
impedance bandwidth, and the 10 Hz noise steps settle within a step at D = 2√K), and the paper's
qualitative claims with the ideal-impedance model as the planner's model.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env

from mpvic_jax import tasks
from mpvic_jax.jobs import report
from mpvic_jax.model import analytic
from mpvic_jax.planning import cem, mpc
from mpvic_jax.sim.env import EnvConfig, Physics
from mpvic_jax.sim.env_config import robot_prior

# The tasks in MuJoCo's C engine (the CPU's fast physics), one robot.
C_ENGINE = EnvConfig(physics=Physics(backend="c"))

CONFIG = tasks.TaskConfig(duration=3.0, rest_s=1.0, random_phase=True, env=C_ENGINE)
K_CONST = 1500.0


@pytest.fixture(scope="module")
def task_env():
  return tasks.make(CONFIG)


@pytest.fixture(scope="module")
def constant_k_episodes(task_env):
  """3 trials with K = 1500 N/m on every axis: the states after every step."""
  action = task_env.stiffness_to_action(jnp.full(3, K_CONST))

  def episode(key):
    def step(state, _):
      state = task_env.step(state, action)
      return state, state
    return jax.lax.scan(step, task_env.reset(key), None, length=CONFIG.steps)[1]

  return jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), 3))


def test_is_a_brax_env_with_the_models_inputs_as_observation(task_env):
  assert isinstance(task_env, Env)
  assert task_env.observation_size == 12 and task_env.action_size == 3
  state = jax.jit(task_env.reset)(jax.random.PRNGKey(1))
  assert state.obs.shape == (12,)
  np.testing.assert_allclose(state.obs[:6], np.zeros(6), atol=1e-12)  # at rest at home
  np.testing.assert_array_equal(state.obs[6:9], np.zeros(3))  # no force during the rest phase
  np.testing.assert_allclose(task_env.action_to_stiffness(jnp.array([-1.0, 0.0, 1.0])),
                             [0.0, 1500.0, 3000.0])
  k = jnp.array([10.0, 999.0, 2900.0])
  np.testing.assert_allclose(task_env.action_to_stiffness(task_env.stiffness_to_action(k)), k,
                             rtol=1e-5)


def test_tasks_are_made_by_name_with_a_typed_info(task_env):
  state = task_env.reset(jax.random.PRNGKey(1))
  info = state.info["task"]
  assert isinstance(info, tasks.TaskInfo) and info.draws is None  # task a draws no drop spots
  assert int(task_env.step_stiffness(state, jnp.full(3, 500.0)).info["task"].t) == 1
  assert type(tasks.make(dataclasses.replace(CONFIG, task="d"))) is tasks.TrayTask
  with pytest.raises(TypeError, match="tasks.make"):
    tasks.TaskEnv(CONFIG)  # the base class is no task of its own
  with pytest.raises(ValueError, match="task='a'"):
    tasks.TrayTask(CONFIG)  # a task's class refuses another task's config


def test_force_schedule_follows_its_closed_form(constant_k_episodes):
  states = constant_k_episodes
  t = np.arange(1, CONFIG.steps + 1) * 0.1  # force ahead of step i acts from t = (i + 1) dt
  force = np.asarray(states.obs[..., 6:9])  # (trials, steps, 3)
  phase = np.asarray(states.info["task"].phase[:, 0])  # (trials, 3)
  wave = 10.0 * np.sin(2 * math.pi * 0.2 * (t[None, :, None] - 1.0) + phase[:, None, :])
  active = t >= 1.0 - 1e-6
  assert np.all(force[:, ~active] == 0)
  noise = force[:, active] - wave[:, active]
  assert np.all(np.abs(noise) <= 5.0 + 1e-4)
  assert noise.std() > 2.0  # uniform on [-5, 5]: std 2.89
  assert np.ptp(phase) > 1.0  # random phases here; the default is phase 0 on every axis
  default = tasks.make(dataclasses.replace(CONFIG, random_phase=False))
  np.testing.assert_array_equal(default.reset(jax.random.PRNGKey(4)).info["task"].phase,
                                np.zeros(3))
  np.testing.assert_array_equal(np.asarray(states.done[:, -1]), 1.0)
  assert np.all(np.asarray(states.done[:, :-1]) == 0)


def test_reward_is_minus_eq7_of_the_real_transition(constant_k_episodes):
  states = constant_k_episodes
  obs = np.asarray(states.obs)  # (trials, steps, 12) after each step
  dpos, vel = -obs[..., :3], obs[..., 3:6]  # target 0
  k = np.asarray([states.metrics[f"stiffness_{a}"] for a in "xyz"]).transpose(1, 2, 0)
  np.testing.assert_allclose(k, K_CONST, rtol=1e-5)
  expected = -(np.sum(100.0 * dpos ** 2 + vel ** 2, axis=-1)
               + 0.1 * np.sum((k / 3000.0) ** 2, axis=-1))
  np.testing.assert_allclose(np.asarray(states.reward), expected, rtol=1e-4, atol=1e-7)


def test_swapped_cost_params_reward_as_an_env_configured_with_them(task_env):
  """``with_cost_params`` (traced, one env) gives the rewards of an env built with those weights."""
  low = tasks.make(dataclasses.replace(CONFIG, alpha_r=0.01))
  action = task_env.stiffness_to_action(jnp.full(3, K_CONST))

  def rewards(env, swap):
    def episode(key):
      state = env.reset(key)
      state = tasks.with_cost_params(state, low.config.cost_params()) if swap else state
      step = lambda s, _: (env.step(s, action),) * 2
      return jax.lax.scan(step, state, None, length=5)[1].reward
    return np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(1), 2)))

  swapped, configured = rewards(task_env, True), rewards(low, False)
  original = rewards(task_env, False)
  np.testing.assert_allclose(swapped, configured, rtol=1e-6, atol=1e-9)
  # α_R 0.1 -> 0.01 removes 0.09 · Σ(K / K_max)² from the cost of every step
  np.testing.assert_allclose(swapped - original, 0.09 * 3 * (K_CONST / 3000.0) ** 2, rtol=1e-4)


def test_displacement_is_the_springs_f_over_k(constant_k_episodes):
  states = constant_k_episodes
  obs = np.asarray(states.obs)
  applied = obs[:, :-1, 6:9]  # the force acting during step i + 1
  moved = obs[:, 1:, :3]  # the position at its end
  under_force = np.abs(applied) > 3.0
  expected = applied / K_CONST  # a spring K pushed by f (the sign convention: f on the robot)
  err = np.abs(moved - expected)[under_force]
  assert np.median(err / np.abs(expected[under_force])) < 0.1
  assert np.all(np.asarray(states.metrics["diverged"]) == 0)


@pytest.fixture(scope="module")
def mpvic_runs():
  """Deep MPVIC with the ideal-impedance model on task a, α_R = 0.1 and 0.01, 3 trials each."""
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem.CEMConfig.simulation(), particles=5))
  runs = {}
  for alpha_r in (0.1, 0.01):
    config = tasks.TaskConfig(duration=4.0, rest_s=1.5, alpha_r=alpha_r,
                              env=C_ENGINE)
    env = tasks.make(config)
    out = jax.jit(lambda k, env=env, config=config: tasks.run_mpvic(
        env, planner, None, config.cost_params(), 3, k))(jax.random.PRNGKey(2))
    runs[alpha_r] = jax.tree.map(np.asarray, out)
  return runs


def _stack(out, name):
  return np.stack([out[f"{name}_{a}"] for a in "xyz"], axis=-1)


def test_mpvic_is_compliant_at_rest_and_stiffens_against_force(mpvic_runs):
  out = mpvic_runs[0.1]
  k = _stack(out, "stiffness")  # (steps, trials, 3), row i applied during step i
  force = _stack(out, "force")  # row i: the force of step i + 1
  rest = k[9:14]  # the last steps before the force starts at t = 1.5 s
  assert rest.mean() < 0.1 * 3000.0  # K -> K_min at rest (as test_mpc's closed loop)
  acting = np.abs(force[14:-1])  # forces of steps 15.., against K of rows 15..
  assert np.corrcoef(acting.ravel(), k[15:].ravel())[0, 1] > 0.5
  assert k[15:].mean() > 2 * rest.mean()
  assert out["nonfinite_costs"].sum() == 0 and out["diverged"].sum() == 0


def test_mpvic_high_compliance_deviates_more(mpvic_runs):
  deviation = {a: np.abs(_stack(out, "dpos"))[15:].mean() for a, out in mpvic_runs.items()}
  stiffness = {a: _stack(out, "stiffness")[15:].mean() for a, out in mpvic_runs.items()}
  assert deviation[0.1] > 1.2 * deviation[0.01]
  assert stiffness[0.1] < stiffness[0.01]


def test_mpvic_in_chunks_equals_one_call():
  """``mpvic_steps`` in chunks (what evaluate does, for its progress bar) gives the same numbers
  as one call over the episode (to float32 rounding: XLA fuses the two programs differently)."""
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), particles=5))
  config = tasks.TaskConfig(duration=1.2, rest_s=0.5, env=C_ENGINE)
  env, params, key = tasks.make(config), config.cost_params(), jax.random.PRNGKey(5)
  whole = jax.jit(lambda k: tasks.run_mpvic(env, planner, None, params, 2, k))(key)
  carry = tasks.mpvic_start(env, planner, 2, key)
  pieces = []
  for _ in range(3):
    carry, out = jax.jit(lambda c: tasks.mpvic_steps(env, planner, None, params, c, 4))(carry)
    pieces.append(out)
  for name in ("reward", "stiffness_x", "dpos_z", "qpos"):
    np.testing.assert_allclose(np.concatenate([np.asarray(p[name]) for p in pieces]),
                               np.asarray(whole[name]), rtol=1e-4, atol=1e-6)


def test_first_plan_starts_from_the_start_stiffness():
  """``mpvic_start(..., start_stiffness)``: every trial's first plan is warm-started at it, so at
  rest (only α_R costs) the robot preset's first K comes out lower from 0 than from 3 000 N/m."""
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), propagation="mean"))
  config = tasks.TaskConfig(duration=1.0, env=C_ENGINE)
  env, params, key = tasks.make(config), config.cost_params(), jax.random.PRNGKey(5)
  start = jax.jit(lambda k, s: tasks.mpvic_start(env, planner, 2, k, s))
  step = jax.jit(lambda c: tasks.mpvic_steps(env, planner, None, params, c, 1)[1])
  first = {}
  for k0 in (0.0, 3000.0):
    carry = start(key, k0)
    np.testing.assert_array_equal(carry.plan_state.mean, np.full((2, 5, 3), k0))
    first[k0] = _stack(step(carry), "stiffness")[0]
  assert np.all(first[0.0] < first[3000.0]), first


FIRST_MASSES = {"b": (0.1, 0.25), "d": (0.2, 0.4)}  # kg: the first two objects of each task


@pytest.fixture(scope="module", params=["b", "d"])
def drop_runs(request):
  """Deep MPVIC with the ideal model on task b (cup) or d (tray), 6 s (two objects), 2 trials."""
  config = tasks.TaskConfig(task=request.param, duration=6.0, env=C_ENGINE)
  env = tasks.make(config)
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem.CEMConfig.simulation(), particles=5))
  out = jax.jit(lambda k: tasks.run_mpvic(env, planner, None, config.cost_params(), 2, k))(
      jax.random.PRNGKey(3))
  return env, config, jax.tree.map(np.asarray, out)


def test_objects_arrive_on_schedule_and_their_weight_is_sensed(drop_runs):
  env, config, out = drop_runs
  model = env.robot.mj_model
  first = model.body(config.spec.dropped_bodies[0])
  adr = model.jnt_qposadr[first.jntadr[0]]
  assert abs(model.body_mass[first.id] - FIRST_MASSES[config.task][0]) < 1e-9
  lo, hi = config.spec.drop_heights
  height = out["qpos"][19, :, adr + 2] - (out["obs"][19, :, 2] + env.robot.home_tcp_pos[2])
  assert np.all((height > lo - 0.01) & (height < hi + 0.01))  # set above the TCP at t = 2 s
  assert np.all(out["qpos"][18, :, adr] > 1.0)  # parked far away before
  fz = _stack(out, "force")[..., 2]  # (steps, trials): env on robot, +z up
  np.testing.assert_array_equal(fz[:19], 0.0)  # nothing carried before the first object
  g, (m0, m1) = 9.81, FIRST_MASSES[config.task]  # settled: the weight carried (the masses);
  # medians, as an object resting in the cup can lose contact for a step (seen: one step of
  # -2.54 N among -3.43 N ones)
  np.testing.assert_allclose(np.median(fz[34:38], axis=0), -m0 * g, atol=0.1)
  np.testing.assert_allclose(np.median(fz[54:58], axis=0), -(m0 + m1) * g, atol=0.15)
  assert np.all(out["diverged"] == 0)


def test_drop_tasks_draw_their_spots_at_reset(drop_runs):
  env, config, _ = drop_runs
  draws = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), 50)).info["task"].draws
  assert draws.shape == (50, len(config.spec.dropped_bodies), 3)
  spots = np.asarray(config.spec.drop_spots)  # (x, y) m per object, +- 1 cm
  assert np.all(np.abs(draws[..., :2] - spots) <= 0.01)
  lo, hi = config.drop_range
  assert np.all((draws[..., 2] >= lo) & (draws[..., 2] <= hi)) and np.ptp(draws[..., 2]) > 0


def test_stiffens_at_each_object_and_returns_to_rest(drop_runs):
  _, config, out = drop_runs
  summary = report.summarise(out, config)
  assert summary["check_stiffness_z_rises_at_each_drop"], summary
  assert summary["final_deviation_m"] < 0.005


@pytest.mark.parametrize("field, value, match", [
    ("task", "z", "task"), ("duration", 0.0, "duration"), ("duration", 1.05, "duration"),
    ("alpha_r", -1.0, "alpha_r"), ("q_linear", -5.0, "q_linear"),
    ("work_scale", -1.0, "work_scale"), ("work_scale", float("-inf"), "work_scale"),
    ("force_amplitude", float("nan"), "force_amplitude"),
    ("rest_s", 20.0, "rest_s"), ("drop_interval", 0.0, "drop_interval"),
    ("drop_height", (1.0, 0.5), "drop_height"), ("drop_height", (0.01, 0.1), "drop_height")])
def test_bad_task_config_rejected(field, value, match):
  with pytest.raises(ValueError, match=match):
    tasks.TaskConfig(**{field: value})


def test_work_scale_inf_is_the_constant_r_cost():
  assert tasks.TaskConfig(task="c", work_scale=float("inf")).cost_work_scale == float("inf")


@pytest.mark.parametrize("task,end_effector", [("a", "hand"), ("b", "cup"), ("c", "pusher"),
                                               ("d", "tray"), ("e", "hand")])
def test_a_robot_priors_tasks_push_at_their_end_effector(task, end_effector):
  # A robot prior pushes at the hand's centre of mass, as the stand-in does; in the cup, pusher
  # and tray scenes there is no hand, and the push acts on the end effector in its place.
  env = tasks.make(tasks.TaskConfig(task=task, env=EnvConfig(**robot_prior("fr3"))))
  physics = env.robot.physics
  assert env.robot.mj_model.body(physics.push_body).name == f"ee/{end_effector}"
