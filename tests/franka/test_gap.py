"""The stand-in's reality gap (``standin.Gap``) against its physics: an unannounced payload sags
the hand by m g / K and its weight reads in the wrist force, as a real arm's torque-based
estimate shows it (neither once told to the robot), the robot state's force carries the bias and
noise asked for (removed by the offset measured at rest), and bad gap settings are refused
before the stand-in starts."""

import re
import time

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from mpvic_jax.franka import standin  # noqa: E402
from mpvic_jax.franka.arm import ArmConfig, FrankaArm  # noqa: E402

HOST = "127.0.0.65"
GAP = standin.Gap(payload=0.5, friction_scale=0.0, force_bias=(1.0, -2.0, 0.5), force_noise=0.3)
K = 1000.0  # N/m


def settled(arm, seconds=2.0, count=200):
  """The arm held at K for ``seconds``, then (sag m, raw forces (count, 3) N of distinct robot
  states, the offset ``calibrate_force`` measures)."""
  with arm.impedance(np.full(3, K)):
    arm.wait_until(arm.time() + seconds)  # settled under the payload
    samples, last = [], None
    deadline = time.monotonic() + 5.0
    while len(samples) < count and time.monotonic() < deadline:
      state = arm.robot.state
      if state.time.to_sec() != last:
        samples.append(arm.raw_force(state))
        last = state.time.to_sec()
      time.sleep(0.001)
    sag = arm.reading().position[2]
    offset = arm.calibrate_force(0.3)
    calibrated = arm.reading().force
  return sag, np.stack(samples), offset, calibrated


def test_payload_sags_the_hand_and_the_robot_state_reads_bias_and_noise():
  """The force in the robot's own state (O_F_ext_hat_K, libfranka's sign) carries the bias and
  noise asked for and the unannounced payload's weight; the offset measured at rest removes both
  (and the arm notes the load); the payload told to the robot (set_load) takes the sag and the
  weight's reading away."""
  reader = standin.SceneReader()
  with standin.running(HOST, standin.Scenario(), reader.address, gap=GAP):
    arm = FrankaArm(ArmConfig(address=HOST), scene_reader=reader)
    sag, forces, offset, calibrated = settled(arm)
    arm.close()  # one client at a time
    told = FrankaArm(ArmConfig(address=HOST, payload_mass=GAP.payload), scene_reader=reader)
    assert told.robot.state.m_load == pytest.approx(GAP.payload)
    told_sag, _, told_offset, _ = settled(told, count=1)
    hints = arm.load_hint(offset), told.load_hint(told_offset)
  reader.close()
  weight = np.array([0.0, 0.0, -GAP.payload * 9.81])  # N on the hand
  assert len(forces) >= 100
  np.testing.assert_allclose(forces.mean(axis=0), GAP.force_bias + weight, atol=0.1)
  np.testing.assert_allclose(forces.std(axis=0), GAP.force_noise, rtol=0.3)
  np.testing.assert_allclose(offset, GAP.force_bias + weight, atol=0.15)  # 0.3 s of the noise
  np.testing.assert_allclose(told_offset, GAP.force_bias, atol=0.15)
  assert np.abs(calibrated).max() < 4 * GAP.force_noise
  # (4.4 N down) / g, within the offset's 0.15 N of noise and the hint's rounding to 0.01 kg
  heavier = re.search(r"a tool ([0-9.]+) kg heavier", hints[0])
  assert heavier and float(heavier[1]) == pytest.approx(4.405 / 9.81, abs=0.02), hints[0]
  assert "--payload 0 kg" in hints[0]
  assert hints[1] is None  # the bias's 0.5 N up and no weight
  # Frictionless joints: the spring alone holds the 0.5 kg, 4.9 mm below home (the FR3's URDF
  # gravity model differs from its MJCF by a fraction of a newton at the hand).
  assert sag == pytest.approx(-0.5 * 9.81 / K, rel=0.2)
  assert abs(told_sag) < 0.3 * abs(sag)  # gravity compensation carries the payload


@pytest.mark.parametrize("field, value", [("payload", -1.0), ("friction_scale", float("nan")),
                                          ("torque_noise", 5.0), ("force_bias", (0.0, 0.0))])
def test_bad_gap_settings_name_the_field(field, value):
  with pytest.raises(ValueError, match=field):
    standin.Gap(**{field: value})
