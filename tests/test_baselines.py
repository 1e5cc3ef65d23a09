"""brax's SAC on a task env, tiny: it trains, its policy runs on the very trials MPVIC runs, and
bad settings are rejected."""

import jax
import numpy as np
import pytest

from mpvic_jax import analytic, baselines, cem, evaluate, mpc, tasks
from mpvic_jax.env import EnvConfig

TASK = tasks.TaskConfig(duration=1.0, rest_s=0.3, env=EnvConfig(backend="c"))
TINY = baselines.SACConfig(num_timesteps=400, num_envs=4, batch_size=32, min_replay_size=64,
                           max_replay_size=2_000, num_evals=2, num_eval_envs=2)


@pytest.fixture(scope="module")
def trained():
  seen = []
  policy, _, metrics = baselines.train_sac(TASK, TINY, lambda step, m: seen.append(step))
  return policy, metrics, seen


def test_sac_trains_and_reports_progress(trained):
  _, metrics, seen = trained
  assert seen[0] == 0 and seen[-1] >= TINY.num_timesteps
  assert np.isfinite(float(metrics["eval/episode_reward"]))


def test_sac_policy_runs_on_mpvics_trials(trained):
  policy, _, _ = trained
  env = tasks.TaskEnv(TASK)
  key = jax.random.PRNGKey(7)
  sac_out = jax.tree.map(np.asarray, jax.jit(
      lambda k: baselines.run_policy(env, policy, 3, k))(key))
  planner = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                             mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), particles=5))
  mpvic_out = jax.tree.map(np.asarray, jax.jit(
      lambda k: tasks.run_mpvic(env, planner, None, TASK.cost_params(), 3, k))(key))
  for axis in "xyz":  # the schedule depends on the trial's reset key only: identical trials
    # (to float32 rounding of the sine, which XLA fuses differently in the two programs)
    np.testing.assert_allclose(sac_out[f"force_{axis}"], mpvic_out[f"force_{axis}"],
                               rtol=1e-5, atol=1e-6)
  stiffness = evaluate.series(sac_out, "stiffness")
  assert stiffness.min() >= 0.0 and stiffness.max() <= 3000.0
  summary = evaluate.summarise(sac_out, TASK)
  assert np.isfinite(summary["return_mean"]) and summary["diverged"] == 0


@pytest.mark.parametrize("field, value", [("num_timesteps", 0), ("discounting", 1.5),
                                          ("learning_rate", -1.0), ("min_replay_size", 10**7)])
def test_bad_sac_config_rejected(field, value):
  with pytest.raises(ValueError, match=field):
    baselines.SACConfig(**{field: value})
