"""Tasks c (push a cube) and e (open a drawer), and the per-robot body masses task c draws.

Independent expectations: MuJoCo's C engine stepping a model whose body mass was edited by hand,
the minimum-jerk path's closed form, the scene geometry (the cube and the drawer end where the
TCP ends, less the 0.5 mm gaps), Coulomb friction growing with the cube's mass, a contact that
only pulls, and the paper's qualitative claims with the ideal-impedance model as the planner's.
"""

import copy
import dataclasses
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mpvic_jax import tasks
from mpvic_jax.jobs import report
from mpvic_jax.model import analytic
from mpvic_jax.planning import cem, presets
from mpvic_jax.sim import env as env_lib
from mpvic_jax.sim.env import EnvConfig, Excitation, ImpedanceEnv, Physics

# The tasks in MuJoCo's C engine (the CPU's fast physics), one robot.
C_ENGINE = EnvConfig(physics=Physics(backend="c"))

K_CONST = 1500.0
GAP = 0.0005  # m between the paddle / fingers and the cube / handle at home


def _constant_k_episodes(task, trials, duration, key=0):
  env = tasks.make(tasks.TaskConfig(task=task, duration=duration, env=C_ENGINE))

  def episode(k):
    def step(state, _):
      state = env.step(state, env.stiffness_to_action(jnp.full(3, K_CONST)))
      return state, state
    start = env.reset(k)
    return start, jax.lax.scan(step, start, None, length=env.config.steps)[1]

  start, states = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(key), trials))
  return env, jax.tree.map(np.asarray, start), jax.tree.map(np.asarray, states)


@pytest.fixture(scope="module")
def push_episodes():
  """Task c, 3 trials of 3.5 s at K = 1500 N/m on every axis asked (K_z is held at 1000)."""
  return _constant_k_episodes("c", 3, 3.5)


@pytest.fixture(scope="module")
def drawer_episodes():
  """Task e, 2 trials of 3.5 s at K = 1500 N/m."""
  return _constant_k_episodes("e", 2, 3.5)


MASSES = (0.5, 3.0)  # kg, the cube of two robots in one batch


def _push_resting_cubes(backend):
  """5 N along +x on the resting cube of two robots (0.5 and 3.0 kg) for one VIC update: 0.5 kg
  slides (a = 10 m/s² - μg), 3 kg sticks (μ m g ≈ 12 N). Returns (env, dof, start, stepped)."""
  env = ImpedanceEnv(EnvConfig(scene="push", excitation=Excitation(enabled=False),
                               physics=Physics(backend=backend, solver_iterations=4,
                                               ls_iterations=8), mass_bodies=("scene/cube",)))
  model = env.mj_model
  dof = model.jnt_dofadr[model.body("scene/cube").jntadr[0]]
  start = env.physics.init(env.home_qpos, jnp.zeros(model.nv))
  batch = jax.tree.map(lambda a: jnp.stack([a, a]), start)
  qfrc = jnp.zeros((2, model.nv)).at[:, dof].set(5.0)
  stepped = jax.jit(jax.vmap(env.physics.advance))(batch, jnp.zeros((2, model.nu)), qfrc,
                                                   jnp.array(MASSES)[:, None])
  return env, dof, start, stepped


@pytest.mark.parametrize("backend", ["c", "mjx"])
def test_each_robot_pushes_its_own_cube_mass(backend):
  env, dof, _, stepped = _push_resting_cubes(backend)
  speed = np.asarray(env.physics.qvel(stepped))[:, dof]  # after 10 ms
  assert speed[0] > 0.02 and abs(speed[1]) < speed[0] / 4, speed  # soft contacts creep a little
  assert env.mj_model.body_mass[env.mj_model.body("scene/cube").id] == 1.0  # shared: untouched


def test_a_robots_body_mass_is_what_a_model_with_that_mass_simulates():
  env, dof, start, stepped = _push_resting_cubes("c")
  model = env.mj_model
  cube = model.body("scene/cube").id
  assert env.default_body_mass.tolist() == [model.body_mass[cube]]
  full = mujoco.mjtState.mjSTATE_FULLPHYSICS
  for i, mass in enumerate(MASSES):
    edited = copy.copy(model)
    edited.body_mass[cube] = mass
    data = mujoco.MjData(edited)
    mujoco.mj_setState(edited, data, np.asarray(start.state, np.float64), full)
    data.time, data.qfrc_applied[dof] = 0.0, 5.0
    for _ in range(env.config.substeps):
      mujoco.mj_step(edited, data)
    expected = np.empty(mujoco.mj_stateSize(edited, full))
    mujoco.mj_getState(edited, data, expected, full)
    np.testing.assert_allclose(np.asarray(stepped.state[i], np.float64), expected, rtol=1e-5,
                               atol=1e-5)


@pytest.mark.parametrize("speed, healthy", [(40.0, False), (5.0, True)])
def test_a_launched_object_counts_as_diverged(speed, healthy):
  """A cube flying up at 40 m/s (a contact blow-up's speed; 39 m/s after the step, past
  OBJECT_SPEED_LIMIT) resets the robot and is counted; at 5 m/s (a free flight) it is not."""
  env = ImpedanceEnv(dataclasses.replace(C_ENGINE, scene="push",
                                         excitation=Excitation(enabled=False)))
  model = env.mj_model
  dof = int(model.jnt_dofadr[model.body("scene/cube").jntadr[0]])
  assert env_lib.linear_dofs(model) == [dof, dof + 1, dof + 2]  # the pusher has no fingers
  state = env.reset(jax.random.PRNGKey(0))
  qvel = jnp.zeros(model.nv).at[dof + 2].set(speed)
  state = state.replace(physics=env.physics.init(env.home_qpos, qvel))
  after, transition = jax.jit(env.step)(state, jnp.full(3, 800.0))
  assert bool(transition.valid) is healthy
  assert int(after.diverged) == (0 if healthy else 1)
  cube_z = float(env.physics.qpos(after.physics)[int(model.jnt_qposadr[model.body(
      "scene/cube").jntadr[0]]) + 2])
  if healthy:  # ballistic: z0 + v t - g t² / 2 over the 0.1 s step (mm; no contact up there)
    assert cube_z == pytest.approx(0.49 + speed * 0.1 - 9.81 * 0.1 ** 2 / 2, abs=2e-3)
  else:  # reset: the cube back on the table
    assert cube_z == pytest.approx(0.49, abs=2e-3)


def test_the_drawers_slide_is_a_linear_dof():
  model = ImpedanceEnv(dataclasses.replace(C_ENGINE, scene="drawer")).mj_model
  assert env_lib.linear_dofs(model) == [int(model.jnt_dofadr[model.joint("scene/drawer_slide").id])]


def test_mass_bodies_survive_a_json_round_trip():
  config = tasks.TaskConfig(task="c").robot_config()
  again = EnvConfig(**json.loads(json.dumps(dataclasses.asdict(config))))
  assert again == config and again.mass_bodies == ("scene/cube",)


def test_unknown_mass_body_rejected():
  with pytest.raises(ValueError, match="mass_bodies"):
    ImpedanceEnv(dataclasses.replace(C_ENGINE, scene="push", mass_bodies=("scene/nothing",)))
  with pytest.raises(ValueError, match="mass_bodies"):
    EnvConfig(mass_bodies="scene/cube")


def test_push_schedule_masses_and_fixed_z_stiffness(push_episodes):
  env, _, states = push_episodes
  config = env.config
  t = np.arange(1, config.steps + 1) * 0.1  # the target of step i acts from t = (i + 1) dt
  tau = np.clip((t - config.rest_s) / config.target_ramp_s, 0.0, 1.0)
  path = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
  np.testing.assert_allclose(states.obs[:, :, 9:12],
                             np.broadcast_to(path[:, None] * [0.1, 0.1, 0.0], (3, len(t), 3)),
                             atol=1e-6)
  np.testing.assert_array_equal(states.metrics["stiffness_z"], 1000.0)  # whatever was asked
  np.testing.assert_array_equal(states.metrics["stiffness_x"], K_CONST)
  many = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(7), 64))
  masses = np.asarray(many.pipeline_state.body_mass)[:, 0]
  assert masses.min() >= 0.5 and masses.max() <= 3.0 and masses.std() > 0.5  # U[0.5, 3]: 0.72
  assert np.all(states.metrics["diverged"] == 0)


def test_observed_contact_force_is_the_steps_mean_estimate(push_episodes):
  """The pusher's force in the observation is the wrist-force estimate averaged over the step
  that led to it (the force the step's transition records; task c applies none), and while the
  paddle drives the cube it never reads ~0: the cube's sliding friction, at least μ m g / √2 =
  1.4 N per axis for the lightest cube, pushes back on x and y."""
  env, _, states = push_episodes
  step = jax.jit(env.robot.step)
  for i in (12, 15):  # after the steps ending at t = 1.3 s and 1.6 s
    before = jax.tree.map(lambda a: a[0, i - 1], states.pipeline_state)
    _, transition = step(before, jnp.array([K_CONST, K_CONST, 1000.0]))
    np.testing.assert_allclose(states.obs[0, i, 6:9], transition.force, atol=1e-3)
  assert np.all(states.obs[:, 12:19, 6:8] < -0.5)  # t = 1.3-1.9 s, every trial


def test_push_at_constant_stiffness_delivers_the_cube_and_friction_scales_with_mass():
  env = tasks.make(tasks.TaskConfig(task="c", duration=3.5, env=C_ENGINE))
  light_heavy = jnp.array([[0.5], [3.0]])  # two trials: the lightest and the heaviest cube

  def episode(state):
    def step(s, _):
      s = env.step_stiffness(s, jnp.full(3, K_CONST))
      return s, s
    return jax.lax.scan(step, state, None, length=env.config.steps)[1]

  starts = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 2))
  starts = starts.replace(pipeline_state=starts.pipeline_state.replace(body_mass=light_heavy))
  out = jax.tree.map(np.asarray, jax.jit(jax.vmap(episode))(starts))
  error = out.metrics["object_error"][:, -1]
  assert np.all(error < 0.005), error  # the cube ends where the paddle ends
  pushing = np.linalg.norm(out.obs[:, 10:25, 6:8], axis=-1).mean(axis=1)  # while moving
  # Coulomb friction ∝ mass (6x; the light cube also coasts off the paddle between the 10 Hz
  # target updates, lowering its mean); the heavy one's is below ~μ m g (μ = 0.4).
  assert pushing[1] > 3.0 * pushing[0] and pushing[1] < 1.5 * 0.4 * 3.0 * 9.81, pushing
  resisting = out.obs[:, 10:25, 6:8]  # env on robot: the cube pushes back against +x, +y
  assert np.all(resisting.sum(axis=1) < 0)


def test_drawer_opens_as_far_as_the_hand_pulls_and_the_handle_only_pulls(drawer_episodes):
  env, _, states = drawer_episodes
  opening = states.metrics["drawer_opening"]
  np.testing.assert_allclose(opening[:, -1], 0.15 - GAP, atol=0.002)
  assert np.all(opening[:, :9] == 0)  # nothing moves before the command at 1 s
  fx = states.obs[:, :, 6]  # env on robot: the drawer resists the pull toward -x with +x
  assert np.all(fx >= -0.5), fx.min()
  assert 3.0 < fx.max() < 20.0, fx.max()  # 5 N dry friction + damping + inertia, averaged
  assert np.all(states.metrics["diverged"] == 0)


@pytest.fixture(scope="module", params=["c", "e"])
def ideal_mpvic_runs(request):
  """Deep MPVIC with the ideal model on task c or e, 4 s, 2 trials."""
  config = tasks.TaskConfig(task=request.param, duration=4.0, env=C_ENGINE)
  env = tasks.make(config)
  planner = presets.tracking_planner(analytic.IdealImpedanceModel(num_members=5),
                                      env.robot.config, presets.PlannerSettings(),
                                      config.fixed_stiffness)
  out = jax.jit(lambda k: tasks.run_mpvic(env, planner, None, config.cost_params(), 2, k))(
      jax.random.PRNGKey(5))
  return config, jax.tree.map(np.asarray, out)


def test_mpvic_stiffens_to_push_and_relaxes_at_the_target(ideal_mpvic_runs):
  config, out = ideal_mpvic_runs
  summary = report.summarise(out, config)
  assert summary["check_stiffness_falls_near_target"], summary
  assert summary["stiffness_push_peak_mean"] > 1.5 * summary["stiffness_at_rest_mean"]
  if config.task == "c":
    assert summary["check_object_within_1cm"], summary
    np.testing.assert_array_equal(out["stiffness_z"], 1000.0)
  else:
    assert summary["check_drawer_opens_15cm"], summary
  assert summary["diverged"] == 0 and summary["nonfinite_costs"] == 0


def test_planner_holds_the_tasks_fixed_axis():
  env_config = tasks.TaskConfig(task="c").robot_config()
  planner = presets.tracking_planner(analytic.IdealImpedanceModel(num_members=5), env_config,
                                      presets.PlannerSettings(cem_preset="real_robot"),
                                      (None, None, 1000.0))
  assert planner.config.cem.fixed == (None, None, 1000.0)
  with pytest.raises(ValueError, match="fixed"):
    cem.CEMConfig(fixed=(None, None, 5000.0))


@pytest.mark.parametrize("field, value, match", [
    ("target_ramp_s", -1.0, "target_ramp_s"), ("target_ramp_s", 9.5, "target_ramp_s"),
    ("object_mass", (3.0, 0.5), "object_mass"), ("object_mass", (0.0, 1.0), "object_mass"),
    ("work_scale", 0.0, "work_scale"), ("work_scale", float("nan"), "work_scale")])
def test_bad_push_config_rejected(field, value, match):
  with pytest.raises(ValueError, match=match):
    tasks.TaskConfig(task="c", **{field: value})
