"""The model-rate loop on a robot: read the state, choose the stiffness, apply it, log the
transition, at ``rate`` Hz of the robot's own clock.

``run_loop(arm, session, choose, steps, rate)`` runs ``steps`` steps of period 1 / rate s: at step
k it waits for the robot's clock to reach t0 + k / rate, reads the arm (``Reading``), calls
``choose(k, reading) -> (stiffness (3,) N/m, target (3,) m)`` and applies them within the arm's
limits. A choice that took longer than the period (wall clock: a plan that missed its deadline)
is not applied, the last stiffness is kept, and the miss is counted. The transitions
``(s, K, f, s_r) -> s'`` between consecutive readings are returned in the simulation's
``Transition`` layout, so the data layer's buffer, datasets and checkpoints take them as they
take simulated ones. A step whose wait overran the period (the robot's clock jumped by more than
1.5 periods) is marked invalid: its transition is not of the model's period.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from mpvic_jax._checks import require_float, require_positive_int
from mpvic_jax.franka.arm import FrankaArm, ImpedanceSession, Reading

Choose = Callable[[int, Reading], tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass(frozen=True)
class LoopConfig:
  """The loop's rate and length (validated on construction).

  Attributes:
    rate: Hz of the robot's clock (the paper's robot: 5).
    steps: transitions to collect.
  """
  rate: float = 5.0
  steps: int = 50

  def __post_init__(self):
    require_float("rate", self.rate, 0.0, 1000.0, low_open=True, unit=" (Hz)")
    require_positive_int("steps", self.steps)

  @property
  def period(self) -> float:
    return 1.0 / self.rate


def check_model_period(env_dt: float, rate: float) -> None:
  """The model's transition period (s) must be the loop's: a model explored at another rate
  predicts another step."""
  if abs(env_dt * rate - 1.0) > 1e-6:
    raise ValueError(f"rate={rate} Hz does not match the model's transition period env_dt="
                     f"{env_dt} s (a {1.0 / env_dt:g} Hz model); explore the prior at the robot's "
                     f"rate (python -m mpvic_jax.explore --env-dt {1.0 / rate:g}) or pass "
                     f"--rate {1.0 / env_dt:g}")


def run_loop(arm: FrankaArm, session: ImpedanceSession, choose: Choose,
             config: LoopConfig) -> tuple[dict[str, np.ndarray], dict]:
  """Runs the loop (see the module doc). Returns (transitions: dict of (steps, ...) arrays with
  the ``Transition`` fields obs, stiffness, force, target, next_obs, valid, and ``time`` s of
  each step's start; stats: deadline ``misses``, ``choose_ms`` of every step, ``late_steps``)."""
  period = config.period
  start = arm.time()
  readings, stiffness, targets, choose_ms, valid = [], [], [], [], []
  misses = late = 0
  reading = arm.reading()
  for k in range(config.steps):
    due = start + k * period
    if k:
      arm.wait_until(due)
      reading = arm.reading()
    on_time = reading.time - due < 0.5 * period
    clock = time.perf_counter()
    wanted, target = choose(k, reading)
    spent = time.perf_counter() - clock
    choose_ms.append(1e3 * spent)
    if spent > period:  # the plan is stale: keep acting with the last stiffness
      misses += 1
      wanted = session.stiffness
    applied = session.apply(wanted, target)
    readings.append(reading)
    stiffness.append(applied)
    targets.append(np.clip(np.asarray(target, float), -arm.config.workspace,
                           arm.config.workspace))
    late += not on_time
    valid.append(on_time)
  arm.wait_until(start + config.steps * period)
  readings.append(arm.reading())
  states = np.stack([np.concatenate([r.position, r.velocity]) for r in readings])
  transitions = {
      "obs": states[:-1], "next_obs": states[1:], "stiffness": np.stack(stiffness),
      "force": np.stack([r.force for r in readings[:-1]]), "target": np.stack(targets),
      "time": np.asarray([r.time for r in readings[:-1]]),
      "valid": np.asarray(valid) & (np.diff([r.time for r in readings]) < 1.5 * period)}
  return transitions, {"misses": misses, "choose_ms": np.asarray(choose_ms), "late_steps": late}
