"""Faults the stand-in injects mid-loop (a reflex, a stalled robot state) and the loop's own
stops (a hung planner, a hung loop): each stops the arm compliantly, raises an error naming the
cause, keeps the steps before it (the last marked invalid), and the arm takes new motions after
``recover_from_errors``. The force is the robot state's own estimate (libfranka's sign)."""

import time

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from mpvic_jax.franka import runtime, standin  # noqa: E402
from mpvic_jax.franka.arm import ArmConfig, FrankaArm  # noqa: E402
from mpvic_jax.franka.stops import (  # noqa: E402
  PlannerStallError,
  RobotFaultError,
  StaleStateError,
  WatchdogError,
)

HOST = "127.0.0.66"
PUSH = (4.0, 0.0, -6.0)  # N on the hand
LOOP = runtime.LoopConfig(rate=5.0, steps=12, max_missed_plans=3)
K = np.full(3, 800.0)


@pytest.fixture(scope="module")
def robot():
  """The stand-in under a constant push, its handle and the connected arm."""
  reader = standin.SceneReader()
  with standin.running(HOST, standin.Scenario("constant", force=PUSH), reader.address) as sim:
    yield sim, FrankaArm(ArmConfig(address=HOST), scene_reader=reader)
  reader.close()


def stopped_loop(arm, choose, target=lambda k: np.zeros(3), error=Exception, match=""):
  """Runs ``LOOP`` from home to the stop it must raise; returns the error (the arm checked
  stopped)."""
  arm.robot.recover_from_errors()
  arm.go_home()
  with arm.impedance(K) as session:
    with pytest.raises(error, match=match) as caught:
      runtime.run_loop(arm, session, choose, target, LOOP)
    assert not arm.robot.is_in_control
  return caught.value


def check_kept(err, steps_before: int):
  """The steps before the stop are attached, valid but for the last."""
  kept = err.transitions
  assert steps_before - 1 <= len(kept["obs"]) <= steps_before + 1
  assert kept["valid"][:-2].all() and not kept["valid"][-1]
  assert np.isfinite(kept["next_obs"]).all()


def test_the_force_is_the_robot_states_estimate(robot):
  """libfranka reports the force the robot exerts (O_F_ext_hat_K = -push); the reading is the
  force on the hand."""
  _, arm = robot
  np.testing.assert_allclose(np.asarray(arm.robot.state.O_F_ext_hat_K)[:3], -np.asarray(PUSH))
  np.testing.assert_allclose(arm.reading().force, PUSH, atol=1e-5)


def test_a_reflex_mid_loop_stops_and_names_the_robots_errors(robot):
  sim, arm = robot

  def choose(k, reading):
    if k == 4:
      sim.fault("reflex")
      time.sleep(0.05)
    return K

  err = stopped_loop(arm, choose, error=RobotFaultError, match=r"Reflex.*cartesian_reflex.*"
                     r"recover_from_errors")
  check_kept(err, 5)
  assert "motion aborted by reflex" in str(err)
  arm.robot.recover_from_errors()
  arm.go_home()  # the arm moves again after recovery
  assert not arm.robot.has_errors


def test_a_hung_planner_stops_after_its_missed_plans(robot):
  _, arm = robot

  def choose(k, reading):
    if k >= 2:
      time.sleep(3.0)
    return K

  err = stopped_loop(arm, choose, error=PlannerStallError, match=r"3 plans in a row missed")
  check_kept(err, 5)
  assert err.stats["misses"] == 3


def test_the_watchdog_counts_from_the_loops_start(robot):
  """A session held 1 s (past the watchdog's 3 periods, 0.6 s) with no command before the loop,
  as while the force offset is measured, and a first plan of 0.15 s (within its period): the
  loop runs its steps, the watchdog quiet."""
  _, arm = robot

  def choose(k, reading):
    if k == 0:
      time.sleep(0.15)
    return K
  arm.robot.recover_from_errors()
  arm.go_home()
  with arm.impedance(K) as session:
    arm.wait_until(arm.time() + 1.0)
    transitions, _ = runtime.run_loop(arm, session, choose, lambda k: np.zeros(3), LOOP)
  assert len(transitions["obs"]) == LOOP.steps  # every step, no stop (misses: a loaded host's)


def test_a_hung_loop_is_stopped_by_the_watchdog(robot):
  """The loop blocks 1.5 s in a step (its target); the watchdog softens and stops the arm after
  3 periods (0.6 s) without a command; the loop then raises."""
  _, arm = robot

  def target(k):
    if k == 3:
      time.sleep(1.5)
    return np.zeros(3)

  err = stopped_loop(arm, lambda k, r: K, target, error=WatchdogError,
                     match=r"no command .* watchdog_periods=3 periods")
  check_kept(err, 4)
  arm.go_home()


# Last in the module: a stall long under a loaded host can end the connection the tests share.
def test_a_stalled_robot_state_stops_the_loop(robot):
  sim, arm = robot

  def choose(k, reading):
    if k == 3:
      sim.fault("stall", 1.0)
    return K

  err = stopped_loop(arm, choose, error=StaleStateError, match=r"stale_limit=0.25 s")
  check_kept(err, 4)
