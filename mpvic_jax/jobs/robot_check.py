"""The force sensor's sign and frame, checked once by a guided push (``deploy check``).

The model's force is the force acting on the hand in the robot's base frame; libfranka's
``O_F_ext_hat_K`` reports the force the robot exerts (``ArmConfig.force_sign`` = -1). The check
holds the arm at home, measures the offset at rest, then asks for a push along +x (on the
stand-in, its scenario pushes) and reads the force over ``seconds``: the check passes when the
mean force points along +x (at least ``min_force`` N, and larger than its y and z parts). A
failure says which ``force_sign`` the push implies.
"""

from __future__ import annotations

import functools

import numpy as np

from mpvic_jax.franka.arm import FrankaArm

MIN_FORCE = 5.0  # N along +x the push must show
STIFFNESS = 500.0  # N/m the arm holds home with during the check


def check_force_sign(arm: FrankaArm, push, seconds: float = 2.0, min_force: float = MIN_FORCE,
                     log=functools.partial(print, flush=True)) -> dict:
  """Runs the check (see the module doc) on the connected ``arm``; ``push(t0)`` starts the push
  at robot time ``t0`` (on a real arm: the prompt to the person). Returns the result: the mean
  force (3,) N read during the push, the offset at rest, ``passed``, and the ``force_sign`` the
  push implies."""
  arm.go_home()
  with arm.impedance(np.full(3, STIFFNESS)) as session:
    session.hold(np.full(3, STIFFNESS))
    arm.wait_until(arm.time() + 0.5)  # K settled
    offset = arm.calibrate_force()
    if (hint := arm.load_hint(offset)) is not None:
      log(hint)
    t0 = arm.time() + 0.1
    push(t0)
    arm.wait_until(t0 + 0.5 * seconds)  # the push under way
    samples, end = [], arm.time() + 0.5 * seconds
    while (now := arm.time()) < end:
      reading = arm.reading()
      session.check_limits(reading)
      samples.append(reading.force)
      arm.wait_until(now + 0.01)
  force = np.mean(samples, axis=0)
  along = force[0] >= min_force and abs(force[0]) > np.abs(force[1:]).max()
  against = -force[0] >= min_force and abs(force[0]) > np.abs(force[1:]).max()
  sign = arm.config.force_sign * (1.0 if along else -1.0 if against else float("nan"))
  result = {"force": force.round(3).tolist(), "offset": np.asarray(offset).round(3).tolist(),
            "passed": bool(along), "force_sign": None if np.isnan(sign) else sign}
  if along:
    log(f"force check passed: the push along +x read {np.round(force, 2).tolist()} N")
  elif against:
    log(f"force check FAILED: the push along +x read {np.round(force, 2).tolist()} N, along -x: "
        f"run with --force-sign {sign:+g}")
  else:
    log(f"force check FAILED: the push read {np.round(force, 2).tolist()} N, not along x by "
        f"{min_force:g} N or more: push harder along +x (the base frame's), or check the "
        f"payload")
  return result
