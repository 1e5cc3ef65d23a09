"""The simulation of the robot (FR3, franky's tracker law at 1 kHz, the push at the hand) against
franky-sim itself: from the same recorded states, with the same random stiffness and push, the
next position agrees far better than the paper's simulation (the Panda under the VIC) does."""

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from mpvic_jax.franka import standin  # noqa: E402
from mpvic_jax.franka.arm import ArmConfig, FrankaArm  # noqa: E402
from mpvic_jax.jobs import agreement  # noqa: E402
from mpvic_jax.sim import robot  # noqa: E402
from mpvic_jax.sim.env import Arm, EnvConfig, Excitation, ImpedanceEnv  # noqa: E402

HOST = "127.0.0.64"
STEPS = 24
# m², the Panda-simulation prior's error on stand-in data at the paper's scale
# (docs/journal/robot.md):
# the simulation of the robot must be at least 30x below it.
PRIOR_GAP = 3.2e-4


@pytest.fixture(scope="module")
def record():
  reader = standin.SceneReader()
  with standin.running(HOST, standin.Scenario(), reader.address) as stand_in:
    arm = FrankaArm(ArmConfig(address=HOST), scene_reader=reader)
    with arm.impedance(np.full(3, 1500.0)) as session:
      arm.wait_until(arm.time() + 0.5)
      rec = agreement.collect(arm, session, stand_in, STEPS, 5.0, 3, 20.0, (0.0, 3000.0))
  reader.close()
  return rec


def test_the_tracker_state_is_rebuilt_from_the_schedule(record):
  """The rebuilt filter starts at the session's settled gains and moves toward each setting."""
  params = ImpedanceEnv(agreement.robot_config(0.2)).franky_params
  tracker = agreement.tracker_states(record, params)
  np.testing.assert_allclose(tracker["stiffness"][0, :3], record["start_stiffness"], rtol=1e-6)
  k = tracker["stiffness"][:, :3]
  goals = np.concatenate([record["start_stiffness"][None], record["stiffness"]])
  # Closed form of the 1 ms filter (tau 0.1 s: the gap times q = exp(-0.01) per tick): from step
  # i's start, m ticks toward the last setting until step i's arrives (the recorded latency),
  # then n ticks toward it until step i + 1 starts; both counts from the robot's clock.
  ticks = np.rint(np.asarray(record["time"]) / agreement.TICK)[:, None]
  set_at = np.rint(np.asarray(record["applied_at"]) / agreement.TICK)[:, None]
  m, n = set_at[:-1] - ticks[:-2], ticks[1:-1] - set_at[:-1]
  q = np.exp(-0.01)
  before, after = goals[:-2], goals[1:-1]
  middle = before + (k[:-1] - before) * q ** m
  expected = after + (middle - after) * q ** n
  wide = np.abs(k[1:] - after) > 1.0  # the filter's 1e-6 snap does not touch these
  assert wide.sum() > 30
  np.testing.assert_allclose(k[1:][wide], expected[wide], rtol=1e-6)


def test_the_robot_simulation_agrees_with_the_standin(record):
  env = ImpedanceEnv(agreement.robot_config(0.2))
  real = agreement.robot_deltas(env, record)
  ours = agreement.agreement(agreement.simulate(env, record), real)
  vic = ImpedanceEnv(EnvConfig(arm=Arm("panda", tuple(robot.FR3_Q_HOME)), env_dt=0.2,
                               excitation=Excitation(enabled=False, target_range=0.0)))
  paper = agreement.agreement(agreement.simulate(vic, record), agreement.robot_deltas(vic, record))
  assert ours["invalid"] == 0 and ours["steps"] == STEPS
  assert ours["position_ms"] > 1e-5  # the steps moved the arm (cm, not noise)
  assert ours["position_mse"] < PRIOR_GAP / 30
  assert ours["position_mse"] < paper["position_mse"] / 30
  assert ours["velocity_mse"] < 0.1 * ours["velocity_ms"]
