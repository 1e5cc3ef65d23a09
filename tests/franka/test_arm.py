"""franky drives the stand-in robot (franky-sim's FR3 over the libfranka protocol, in its own
process on a loopback address) through the impedance session: the arm yields to the scenario's
force by F / K, and bad settings or an unreachable robot are clear errors before any motion."""

import dataclasses
import time

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from mpvic_jax.franka import runtime, standin  # noqa: E402
from mpvic_jax.franka.arm import ArmConfig, ForceLimitError, FrankaArm, WorkspaceError, prior_home  # noqa: E402
from mpvic_jax.sim import robot as sim_robot  # noqa: E402
from mpvic_jax.sim.env import Arm, EnvConfig  # noqa: E402

HOST = "127.0.0.61"
FORCE = (0.0, 0.0, -10.0)  # N on the hand, downward


@pytest.fixture(scope="module")
def robot():
  """The stand-in robot under a constant force, connected (its wrist-force reports read). One
  client for the robot, as on a real Franka (libfranka serves one at a time)."""
  reader = standin.SceneReader()
  with standin.running(HOST, standin.Scenario("constant", force=FORCE), reader.address):
    yield FrankaArm(ArmConfig(address=HOST), scene_reader=reader)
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


def test_velocity_is_the_measured_motion(robot):
  """The reading's velocity (J(q) dq of the robot's model) is the rate of change of the measured
  TCP position: a central difference over 10 ms of robot time while the arm moves off home
  under the push."""
  arm = robot
  with arm.impedance([200.0, 200.0, 200.0]) as session:
    session.hold([1500.0, 1500.0, 1500.0])
    arm.wait_until(arm.time() + 1.0)  # settled stiff against the push
    session.hold([100.0, 100.0, 100.0])  # now it gives way: about 0.1 m/s down
    arm.wait_until(arm.time() + 0.15)
    readings = []
    for _ in range(3):
      readings.append(arm.reading())
      arm.wait_until(readings[-1].time + 0.005)
  before, middle, after = readings
  difference = (after.position - before.position) / (after.time - before.time)
  assert np.linalg.norm(middle.velocity) > 0.02  # moving
  np.testing.assert_allclose(middle.velocity, difference, atol=0.1 * np.linalg.norm(difference))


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
                                          ("stiffness_min", 0.0),  # a floating arm
                                          ("workspace", 0.0), ("force_sign", 0.5),
                                          ("payload_mass", 5.0), ("payload_mass", -0.1),
                                          ("payload_com", (0.0, 0.0, 1.0)),
                                          ("stale_limit", 0.0),
                                          ("address", ""), ("gains_time_constant", 0.0),
                                          ("gains_time_constant", float("nan")),
                                          ("collision_force", 30.0),  # below force_limit
                                          ("collision_torque", 0.0)])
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
  arm.go_home()  # between sessions the stand-in's arm floats under the push (a real one holds)
  schedule = [800.0] * 5 + [2000.0] * 5

  held = []

  def choose(k, reading):
    held.append(reading.stiffness)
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
  # K_prev: the session's stiffness at each reading (the start's, then the step before's), what
  # the planner is told acts now
  np.testing.assert_allclose(out["prev_stiffness"], np.vstack([[800.0] * 3, out["stiffness"][:-1]]))
  planned = [k for k in range(10) if k != 4]  # step 4 planned nothing
  np.testing.assert_allclose(np.stack(held), out["prev_stiffness"][planned])
  np.testing.assert_allclose(out["force"], np.broadcast_to(FORCE, (10, 3)))
  assert out["next_obs"][-1, 2] > out["next_obs"][4, 2]  # stiffer: less deflection


def test_model_period_must_match_the_loop():
  runtime.check_model_period(0.2, 5.0)
  with pytest.raises(ValueError, match="rate=5.0 Hz does not match the model's transition period"):
    runtime.check_model_period(0.1, 5.0)
  with pytest.raises(ValueError, match="rate"):
    runtime.LoopConfig(rate=0.0)


def test_an_idle_robot_runs_at_most_at_real_time(robot):
  # Between motions the stand-in paces its 1 kHz ticks on the wall clock (free-running, it ran
  # its clock 2.3x ahead and took a core from the client).
  t0, wall0 = robot.time(), time.monotonic()
  time.sleep(1.0)
  advanced, wall = robot.time() - t0, time.monotonic() - wall0
  assert 0.2 < advanced <= wall + 0.01


def test_joint_limits_are_the_robots_own(robot):
  """franky's soft joint limits get the limits the robot reports (its URDF): the FR3 datasheet's."""
  lower, upper = robot.joint_limits
  np.testing.assert_allclose(lower, [-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508])
  np.testing.assert_allclose(upper, [2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508])
  # the simulation's franky law pushes from the same limits
  np.testing.assert_allclose(sim_robot.ARMS["fr3"].repulsion_limits, (lower, upper))
  np.testing.assert_allclose(robot.home_joints, [0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785], atol=0.02)


def test_the_arm_goes_to_the_priors_home(robot):
  """A robot prior's home (``prior_home``: the FR3's own, or the prior's ``home``) is where
  ``go_home`` takes the arm, and readings and targets are relative to it after; a Panda prior
  keeps the pose at connection; a home that is not 7 angles is refused before connecting."""
  assert prior_home(EnvConfig()) is None
  assert prior_home(EnvConfig(arm=Arm("fr3"))) == tuple(sim_robot.FR3_Q_HOME)
  arm = robot
  start, start_home = arm.home_joints.copy(), arm.home.copy()
  moved = start + np.array([0.15, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
  try:
    arm.home_joints = moved
    arm.go_home()
    np.testing.assert_allclose(np.asarray(arm.robot.current_joint_positions), moved, atol=0.01)
    assert np.linalg.norm(arm.home - start_home) > 0.03  # the TCP moved with the joints
    np.testing.assert_allclose(arm.reading().position, 0.0, atol=2e-3)
  finally:
    arm.home_joints = start
    arm.go_home()
  np.testing.assert_allclose(arm.home, start_home, atol=2e-3)
  with pytest.raises(ValueError, match="home_joints=.*7 finite"):
    ArmConfig(address=HOST, home_joints=(0.0,) * 6)


def test_a_force_over_the_limit_stops_the_arm_compliantly(robot):
  """The 10 N on the hand is over a 5 N limit: the robot's 1 kHz reaction stops the tracker
  (franky's damping-only stop motion) as it starts, the loop stops at its first reading, and the
  error says what happened. Moving home under the same limit stops too."""
  arm, default = robot, robot.config
  arm.config = dataclasses.replace(default, force_limit=5.0, stiffness_min=50.0)
  try:
    with arm.impedance([800.0] * 3) as session:
      with pytest.raises(ForceLimitError, match=r"10\.0 N.* over force_limit=5 N .*1 kHz"):
        runtime.run_loop(arm, session, lambda k, r: np.full(3, 800.0), lambda k: np.zeros(3),
                         runtime.LoopConfig(rate=5.0, steps=5))
      assert not arm.robot.is_in_control
    with pytest.raises(ForceLimitError, match=r"while the arm moved home"):
      arm.go_home()
  finally:
    arm.config = default
  arm.go_home()  # the arm takes new motions after the stop
  np.testing.assert_allclose(arm.reading().position, 0.0, atol=0.02)


def test_a_tcp_carried_out_of_the_workspace_stops_the_arm(robot):
  """The 10 N push against 100 N/m carries the hand 10 cm down; past a 2 cm box and its 1 cm
  margin the loop stops at that reading, the tracker is stopped, and the error says where the
  TCP was. Within the margin nothing stops."""
  arm, default = robot, robot.config
  arm.config = dataclasses.replace(default, workspace=0.02, workspace_margin=0.01,
                                   stiffness_rate=1e5)
  arm.go_home()
  try:
    with arm.impedance([1000.0] * 3) as session:
      out, _ = runtime.run_loop(arm, session, lambda k, r: np.full(3, 1000.0),
                                lambda k: np.zeros(3), runtime.LoopConfig(rate=5.0, steps=3))
      assert np.abs(out["next_obs"][:, :3]).max() < 0.03  # 1 cm at 1 000 N/m: no stop
      with pytest.raises(WorkspaceError, match=r"TCP reached 0\.0[3-9]\d* m .* 0.02 m workspace "
                                               r"plus its 0.01 m margin"):
        runtime.run_loop(arm, session, lambda k, r: np.full(3, 100.0), lambda k: np.zeros(3),
                         runtime.LoopConfig(rate=5.0, steps=20))
      assert not arm.robot.is_in_control
    arm.go_home()
  finally:
    arm.config = default
  np.testing.assert_allclose(arm.reading().position, 0.0, atol=0.02)
  with pytest.raises(ValueError, match="workspace_margin"):
    ArmConfig(address=HOST, workspace_margin=0.0)


def test_scenarios_are_deterministic_and_hold_their_draws():
  """Task a's sinusoid: zero before its start, then the 0.2 Hz sine plus noise within ±noise
  that changes only between hold periods; the excitation stays within its bound."""
  s = standin.Scenario("sinusoid", hold=0.2, start=1.0, seed=3)
  assert (s.force_at(0.99) == 0).all()
  t = np.arange(1.0, 11.0, 0.001)
  forces = np.stack([s.force_at(v) for v in t])
  wave = 10.0 * np.sin(2 * np.pi * 0.2 * (t - 1.0))
  noise = forces - wave[:, None]
  assert np.abs(noise).max() <= 5.0 and np.abs(noise.mean(axis=0)).max() < 0.6
  periods = np.floor(t / 0.2).astype(int)
  assert len(np.unique(noise.round(9), axis=0)) == len(np.unique(periods))  # one draw per period
  np.testing.assert_array_equal(forces[123], s.force_at(t[123]))
  e = standin.Scenario("excitation", force=(20.0, 5.0, 1.0), hold=0.5)
  draws = np.stack([e.force_at(v) for v in np.arange(0, 50, 0.5)])
  assert (np.abs(draws) <= [20.0, 5.0, 1.0]).all() and np.abs(draws[:, 0]).max() > 15.0


def test_a_panda_without_a_served_urdf_gets_its_datasheets_limits(monkeypatch):
  """franky built against libfranka < 0.15 (a Panda's) has no ``Robot.model_urdf``: the soft
  joint limits are the Panda's documented ones. (A stand-in object for that older franky: the
  installed one is built for libfranka 0.15.)"""
  import types

  import franky

  class OlderFranky:
    def __init__(self, address, **_):
      pose = types.SimpleNamespace(translation=np.zeros(3), quaternion=np.array([0, 0, 0, 1.0]))
      self.current_pose = types.SimpleNamespace(end_effector_pose=pose)
      self.current_joint_positions = sim_robot.Q_HOME

    def recover_from_errors(self):
      return True

  monkeypatch.setattr(franky, "Robot", OlderFranky)
  arm = FrankaArm(ArmConfig(address="172.16.0.2"))
  np.testing.assert_array_equal(arm.joint_limits[0], sim_robot.Q_MIN)
  np.testing.assert_array_equal(arm.joint_limits[1], sim_robot.Q_MAX)
