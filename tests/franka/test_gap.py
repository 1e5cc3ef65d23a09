"""The stand-in's reality gap (``standin.Gap``) against its physics: an unannounced payload sags
the hand by m g / K, the wrist-force readings carry the bias and noise asked for, and bad gap
settings are refused before the stand-in starts."""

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


def test_payload_sags_the_hand_and_the_sensor_reads_bias_and_noise():
  reader = standin.ForceReader()
  with standin.running(HOST, standin.Scenario(), reader.address, gap=GAP):
    arm = FrankaArm(ArmConfig(address=HOST, force_source="standin"), force_reader=reader)
    with arm.impedance(np.full(3, K)):
      arm.wait_until(arm.time() + 2.0)  # settled under the payload
      samples, last = [], None
      deadline = time.monotonic() + 5.0
      while len(samples) < 200 and time.monotonic() < deadline:
        t, force, _ = reader.latest()
        if t != last:
          samples.append(force)
          last = t
        time.sleep(0.001)
      sag = arm.reading().position[2]
  reader.close()
  forces = np.stack(samples)
  assert len(forces) >= 100
  np.testing.assert_allclose(forces.mean(axis=0), GAP.force_bias, atol=0.1)
  np.testing.assert_allclose(forces.std(axis=0), GAP.force_noise, rtol=0.3)
  # Frictionless joints: the spring alone holds the 0.5 kg, 4.9 mm below home (the FR3's URDF
  # gravity model differs from its MJCF by a fraction of a newton at the hand).
  assert sag == pytest.approx(-0.5 * 9.81 / K, rel=0.2)


@pytest.mark.parametrize("field, value", [("payload", -1.0), ("friction_scale", float("nan")),
                                          ("torque_noise", 5.0), ("force_bias", (0.0, 0.0))])
def test_bad_gap_settings_name_the_field(field, value):
  with pytest.raises(ValueError, match=field):
    standin.Gap(**{field: value})
