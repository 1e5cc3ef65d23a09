"""brax's SAC on a task env, tiny: it trains, its policy runs on the very trials MPVIC runs, and
bad settings are rejected."""

import dataclasses

import jax
import numpy as np
import pytest

from mpvic_jax import baselines, tasks
from mpvic_jax.data.checkpoint import CheckpointError
from mpvic_jax.jobs import report
from mpvic_jax.model import analytic
from mpvic_jax.model.ensemble import EnsembleConfig
from mpvic_jax.planning import cem, mpc
from mpvic_jax.planning.presets import PlannerSettings
from mpvic_jax.sim.env import EnvConfig, Physics

# The tasks in MuJoCo's C engine (the CPU's fast physics), one robot.
C_ENGINE = EnvConfig(physics=Physics(backend="c"))

TASK = tasks.TaskConfig(duration=1.0, rest_s=0.3, env=C_ENGINE)
TINY = baselines.SACConfig(num_timesteps=400, num_envs=4, batch_size=32, min_replay_size=64,
                           max_replay_size=2_000, num_evals=2, num_eval_envs=2)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  seen, directory = [], tmp_path_factory.mktemp("sac") / "ckpt"
  policy, _, metrics = baselines.train_sac(TASK, TINY, lambda step, m: seen.append(step),
                                           checkpoint_dir=directory)
  return policy, metrics, seen, directory


def test_sac_trains_and_reports_progress(trained):
  _, metrics, seen, _ = trained
  assert seen[0] == 0 and seen[-1] >= TINY.num_timesteps
  assert np.isfinite(float(metrics["eval/episode_reward"]))


def test_sac_checkpoint_reloads_the_trained_policy(trained, tmp_path):
  policy, _, _, directory = trained
  obs = jax.random.normal(jax.random.PRNGKey(3), (16, 12))
  key = jax.random.PRNGKey(4)
  expected = np.asarray(policy(obs, key))
  assert np.abs(expected).max() > 0  # a trained, non-trivial policy
  np.testing.assert_array_equal(np.asarray(baselines.load_sac_policy(directory)(obs, key)),
                                expected)
  with pytest.raises(CheckpointError, match="no SAC checkpoint"):
    baselines.load_sac_policy(tmp_path)


def test_sac_policy_runs_on_mpvics_trials(trained):
  policy, _, _, _ = trained
  env = tasks.make(TASK)
  key = jax.random.PRNGKey(7)
  sac_out = jax.tree.map(np.asarray, jax.jit(
      lambda k: tasks.run_policy(env, policy, 3, k))(key))
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), particles=5))
  mpvic_out = jax.tree.map(np.asarray, jax.jit(
      lambda k: tasks.run_mpvic(env, planner, None, TASK.cost_params(), 3, k))(key))
  for axis in "xyz":  # the schedule depends on the trial's reset key only: identical trials
    # (to float32 rounding of the sine, which XLA fuses differently in the two programs)
    np.testing.assert_allclose(sac_out[f"force_{axis}"], mpvic_out[f"force_{axis}"],
                               rtol=1e-5, atol=1e-6)
  stiffness = report.series(sac_out, "stiffness")
  assert stiffness.min() >= 0.0 and stiffness.max() <= 3000.0
  summary = report.summarise(sac_out, TASK)
  assert np.isfinite(summary["return_mean"]) and summary["diverged"] == 0


@pytest.mark.parametrize("field, value", [("num_timesteps", 0), ("discounting", 1.5),
                                          ("learning_rate", -1.0), ("min_replay_size", 10**7)])
def test_bad_sac_config_rejected(field, value):
  with pytest.raises(ValueError, match=field):
    baselines.SACConfig(**{field: value})


PETS = baselines.PETSConfig(iterations=2, trials=2,
                            planner=PlannerSettings(cem_preset="real_robot", particles=2,
                                                    propagation="ts_inf"),
                            ensemble=EnsembleConfig(num_members=2, hidden_sizes=(16,),
                                                    max_epochs=2, batch_size=8))


@pytest.fixture(scope="module")
def pets_run():
  rows = []
  return (*baselines.train_pets(TASK, PETS, rows.append), rows)


def test_pets_learns_from_task_episodes_and_transfers_end_to_end(pets_run):
  ensemble, model, planner, history, rows = pets_run
  assert rows == history and [r["iteration"] for r in rows] == [0, 1]
  per_round = 2 * TASK.steps  # trials x steps, all valid unless a robot diverged
  assert [r["transitions"] + r["rejected"] for r in rows] == [per_round, 2 * per_round]
  assert all(np.isfinite(r["return_mean"]) for r in rows)
  # the task-a model, untouched, on task b (the paper's transfer test)
  task_b = tasks.TaskConfig(task="b", duration=2.5, env=C_ENGINE)
  out = jax.jit(lambda k: tasks.run_mpvic(tasks.make(task_b), planner, model,
                                          task_b.cost_params(), 2, k))(jax.random.PRNGKey(1))
  assert np.isfinite(np.asarray(out["reward"])).all()


class Killed(Exception):
  pass


def test_pets_killed_after_a_round_resumes_to_the_uninterrupted_result(pets_run, tmp_path):
  _, model, _, history, _ = pets_run

  def kill(row):
    raise Killed  # after round 0's checkpoint, as a kill between rounds would
  with pytest.raises(Killed):
    baselines.train_pets(TASK, PETS, kill, checkpoint_dir=tmp_path)
  rows = []
  _, resumed, _, resumed_history = baselines.train_pets(TASK, PETS, rows.append,
                                                        checkpoint_dir=tmp_path)
  assert [r["iteration"] for r in rows] == [1]  # round 0 was not run again
  drop_time = lambda hist: [{k: v for k, v in r.items() if k != "wall_s"} for r in hist]
  assert drop_time(resumed_history) == drop_time(history)
  for got, want in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(model.params)):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  other = dataclasses.replace(PETS, trials=3)
  with pytest.raises(ValueError, match="pets.trials"):
    baselines.train_pets(TASK, other, checkpoint_dir=tmp_path)


def test_episode_transitions_chain_the_observations():
  env = tasks.make(TASK)
  key = jax.random.PRNGKey(2)
  policy = lambda obs, k: jax.numpy.zeros(3)  # K = 1500 N/m
  out = jax.jit(lambda k: tasks.run_policy(env, policy, 2, k))(key)
  tr = baselines.episode_transitions(env, out, key, 2)
  np.testing.assert_array_equal(np.asarray(tr.next_obs[:-1]), np.asarray(tr.obs[1:]))
  np.testing.assert_allclose(np.asarray(tr.obs[0]), 0.0, atol=1e-9)  # every trial starts at home
  np.testing.assert_allclose(np.asarray(tr.stiffness), 1500.0)


@pytest.mark.parametrize("field, value, message", [
    ("iterations", 0, "iterations"), ("trials", -1, "trials"),
    ("planner", {"cem_preset": "fast", "propagation": "ts_inf"}, "cem_preset"),
    ("planner", {"particles": 0, "propagation": "ts_inf"}, "particles"),
    ("planner", PlannerSettings(), "PETS plans with 'ts_inf'")])
def test_bad_pets_config_rejected(field, value, message):
  with pytest.raises(ValueError, match=message):
    baselines.PETSConfig(**{field: value})
