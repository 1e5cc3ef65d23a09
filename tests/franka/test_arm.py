"""franky drives the stand-in robot (franky-sim's FR3 over the libfranka protocol, in its own
process on a loopback address) through the impedance session: the arm yields to the scenario's
force by F / K, and bad settings or an unreachable robot are clear errors before any motion."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from mpvic_jax.franka import runtime, standin  # noqa: E402
from mpvic_jax.franka.arm import ArmConfig, FrankaArm  # noqa: E402

HOST = "127.0.0.61"
FORCE = (0.0, 0.0, -10.0)  # N on the hand, downward


@pytest.fixture(scope="module")
def robot():
  """The stand-in robot under a constant force, connected (its wrist-force reports read). One
  client for the robot, as on a real Franka (libfranka serves one at a time)."""
  reader = standin.ForceReader()
  with standin.running(HOST, standin.Scenario("constant", force=FORCE), reader.address):
    yield FrankaArm(ArmConfig(address=HOST, force_source="standin"), force_reader=reader)
  reader.close()


def settled_z(arm, session, stiffness, seconds=2.0):
  session.apply(stiffness, np.zeros(3))
  arm.wait_until(arm.time() + seconds)
  return arm.reading()


def test_arm_yields_by_force_over_stiffness(robot):
  arm = robot
  with arm.impedance([1000.0, 1000.0, 1000.0]) as session:
    stiff = settled_z(arm, session, [1000.0, 1000.0, 1000.0])
    soft = settled_z(arm, session, [1000.0, 1000.0, 500.0], seconds=3.0)
  np.testing.assert_allclose(stiff.force, FORCE)  # the wrist-force reading is the force applied
  # An impedance at rest settles at F / K (FR3's own controller: within 35%).
  assert stiff.position[2] == pytest.approx(FORCE[2] / 1000.0, rel=0.35)
  assert soft.position[2] == pytest.approx(FORCE[2] / 500.0, rel=0.35)
  assert abs(stiff.position[0]) < 2e-3 and abs(stiff.position[1]) < 2e-3
  assert stiff.time > 0 and soft.time > stiff.time + 2.9  # the robot's clock


def test_stiffness_and_target_limits(robot):
  arm, default = robot, robot.config
  arm.config = dataclasses.replace(default, stiffness_max=2000.0, stiffness_rate=1000.0,
                                   workspace=0.05)
  try:
    with arm.impedance([500.0, 500.0, 500.0]) as session:
      start = arm.time()
      applied = session.apply([5000.0, np.nan, 0.0], [0.0, 0.0, 0.0])
      dt = arm.time() - start
      assert applied[0] <= 500.0 + 1000.0 * (dt + 0.05)  # rate-limited on the robot's clock
      assert applied[1] == 500.0  # a non-finite plan keeps the last stiffness
      arm.wait_until(arm.time() + 2.0)
      applied = session.apply([5000.0, 500.0, 500.0], [0.0, 0.0, 1.0])
      assert applied[0] == 2000.0  # clipped to stiffness_max
      arm.wait_until(arm.time() + 1.5)
      z = arm.reading().position[2]
  finally:
    arm.config = default
  # The 1 m target was clipped to the 5 cm box: the arm rose toward 5 cm (less F / K), no more.
  assert 0.01 < z < 0.05 + 0.005


@pytest.mark.parametrize("field, value", [("stiffness_max", 5000.0), ("stiffness_min", -1.0),
                                          ("workspace", 0.0), ("force_source", "wrist"),
                                          ("address", "")])
def test_bad_settings_rejected_before_connecting(field, value):
  kwargs = {"address": "127.0.0.62", field: value}
  with pytest.raises(ValueError, match=field):
    ArmConfig(**kwargs)


def test_unreachable_robot_is_a_clear_error():
  with pytest.raises(ConnectionError, match="cannot reach the robot at address='127.0.0.63'"):
    FrankaArm(ArmConfig(address="127.0.0.63"))


def test_loop_logs_transitions_of_the_robot_period(robot):
  """Ten 5 Hz steps on the robot's clock: consecutive transitions chain, each spans 0.2 s of
  robot time, a stiffer step deflects less, and a plan still running at its step's end (0.3 s
  of robot time) is a counted miss, as is the next step (the planner is busy): both keep the
  last stiffness, and the readings stay on schedule."""
  arm = robot
  schedule = [800.0] * 5 + [2000.0] * 5

  def choose(k, reading):
    if k == 3:
      arm.wait_until(reading.time + 0.3)
    return np.full(3, schedule[k])

  with arm.impedance([800.0] * 3) as session:
    out, stats = runtime.run_loop(arm, session, choose, lambda k: np.zeros(3),
                                  runtime.LoopConfig(rate=5.0, steps=10))
  assert out["obs"].shape == out["next_obs"].shape == (10, 6) and out["stiffness"].shape == (10, 3)
  np.testing.assert_allclose(out["next_obs"][:-1], out["obs"][1:])
  np.testing.assert_allclose(np.diff(out["time"]), 0.2, atol=0.01)
  assert out["valid"].all() and stats["misses"] == 2 and stats["late_steps"] == 0
  assert len(stats["plan_ms"]) == 9  # step 4 planned nothing
  np.testing.assert_allclose(out["stiffness"][:5, 2], 800.0)  # the late plan's K never acts
  np.testing.assert_allclose(out["stiffness"][5:, 2], 2000.0)
  np.testing.assert_allclose(out["force"], np.broadcast_to(FORCE, (10, 3)))
  assert out["next_obs"][-1, 2] > out["next_obs"][4, 2]  # stiffer: less deflection


def test_model_period_must_match_the_loop():
  runtime.check_model_period(0.2, 5.0)
  with pytest.raises(ValueError, match="rate=5.0 Hz does not match the model's transition period"):
    runtime.check_model_period(0.1, 5.0)
  with pytest.raises(ValueError, match="rate"):
    runtime.LoopConfig(rate=0.0)
