"""The model-rate loop on a robot: read the state, choose the stiffness, apply it, log the
transition, at ``rate`` Hz of the robot's own clock.

``run_loop(arm, session, choose, target, config)`` runs ``config.steps`` steps of period
1 / rate s: at step k it waits for the robot's clock to reach t0 + k / rate, reads the arm
(``Reading``) and applies ``target(k)`` (3,) m and the stiffness that ``choose(k, reading)``
(3,) N/m returns, within the arm's limits. ``choose`` (the planner) runs on a thread of its own
while the last stiffness keeps acting: a plan not done by the step's end (the robot's clock) has
missed its deadline, is counted and discarded, and the last stiffness stays; while it still
runs, later steps plan nothing and count as misses too. So the readings stay on the robot's
schedule whatever the planner does, and the transitions ``(s, K, f, s_r) -> s'`` between them
are of the model's period; they come in the simulation's ``Transition`` layout, so the data
layer's buffer, datasets and checkpoints take them as they take simulated ones. A step read
more than half a period late (a stalled host) is marked invalid.

Every step checks the arm (``ImpedanceSession.check_limits``: the robot in control and without
errors, the force, the workspace); ``max_missed_plans`` missed plans in a row stop it too, and a
watchdog thread softens and stops the arm when the loop sends no command for
``watchdog_periods`` periods of the robot's clock (a hung loop). Each stop is compliant and
raises its ``stops.ArmStop`` (Ctrl-C: ``KeyboardInterrupt``, after the same stop) with the steps
before it attached (``.transitions``, ``.stats``; the step the stop fell in marked invalid).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
import time
from typing import Callable

import jax
import numpy as np

from mpvic_jax._checks import require_float, require_positive_int
from mpvic_jax.franka.arm import FrankaArm, ImpedanceSession, Reading
from mpvic_jax.franka.stops import ArmStop, PlannerStallError, WatchdogError
from mpvic_jax.planning import mpc

Choose = Callable[[int, Reading], np.ndarray]  # (step, reading) -> stiffness (3,) N/m
# s of robot time between starting a loop and its step 0: what ``on_start`` sends the stand-in
# (a UDP message, taken up at its next 1 kHz tick) is in place by then.
START_DELAY = 0.02


@dataclasses.dataclass(frozen=True)
class LoopConfig:
  """The loop's rate and length (validated on construction).

  Attributes:
    rate: Hz of the robot's clock (the paper's robot: 5).
    steps: transitions to collect.
    max_missed_plans: this many plans in a row past their deadline stop the arm
      (``PlannerStallError``).
    watchdog_periods: the loop sending no command for this many periods of the robot's clock
      softens and stops the arm (``WatchdogError``).
  """
  rate: float = 5.0
  steps: int = 50
  max_missed_plans: int = 10
  watchdog_periods: float = 3.0

  def __post_init__(self):
    require_float("rate", self.rate, 0.0, 1000.0, low_open=True, unit=" (Hz)")
    require_positive_int("steps", self.steps)
    require_positive_int("max_missed_plans", self.max_missed_plans)
    require_float("watchdog_periods", self.watchdog_periods, 1.5, 100.0,
                  unit=" (periods; above the 1 period between commands)")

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


class PlanChooser:
  """A ``Choose`` of deep MPVIC: ``chooser(k, reading)`` is the planner's stiffness (3,) N/m
  from the reading (s, f) and the target ``target(k)`` (3,) m, warm-started from the last plan,
  with the key ``fold_in(key, k)``, weighted by ``cost_params`` (traced: change the attribute
  between episodes without a compile); ``nonfinite_costs[k]`` counts step k's non-finite
  sampled costs (CEM drops them). The plan is compiled on construction (a first call,
  which also runs the target's array ops once), before the arm moves; ``reset(key, stiffness)``
  starts a new episode, its first plan from ``stiffness`` (3,) N/m (the one the session starts
  with; None: the middle of the bounds)."""

  def __init__(self, planner: mpc.MPVICPlanner, model_state, cost_params,
               target: Callable[[int], np.ndarray], key: jax.Array):
    self.planner, self.model_state, self.cost_params, self.target = (planner, model_state,
                                                                     cost_params, target)
    self._plan = jax.jit(planner.plan)
    self.reset(key)
    zeros = np.zeros(3)
    self(0, Reading(0.0, zeros, zeros, zeros))  # compiles the plan (and the target's ops)
    self.reset(key)

  def reset(self, key: jax.Array, stiffness=None) -> None:
    self._state, self._key = self.planner.init(stiffness), key
    self._last = np.asarray(self._state.mean[0], np.float32)  # the first plan's K acting now
    self.nonfinite_costs: dict[int, int] = {}  # step -> the plan's non-finite sampled costs

  def __call__(self, k: int, reading: Reading) -> np.ndarray:
    obs = np.concatenate([reading.position, reading.velocity]).astype(np.float32)
    # the stiffness acting now (a K_prev model's first step): the loop's session tells it
    last = self._last if reading.stiffness is None else np.asarray(reading.stiffness, np.float32)
    stiffness, self._state, info = self._plan(self.model_state, self._state, obs,
                                              np.asarray(reading.force, np.float32),
                                              np.asarray(self.target(k), np.float32),
                                              self.cost_params, jax.random.fold_in(self._key, k),
                                              last)
    self.nonfinite_costs[k] = int(info.nonfinite_costs)
    self._last = np.asarray(stiffness, np.float32)  # waits for the plan
    return self._last


class _Watchdog:
  """Softens and stops the session's arm when its last command is more than ``limit`` s of the
  robot's clock old (checked every quarter of it, on a thread of its own), counting from robot
  time ``since`` (the loop's start: the time before it, e.g. measuring the force offset, is no
  silence of the loop's); ``fired``: the robot time it did, ``last``: the last command's then."""

  def __init__(self, arm: FrankaArm, session: ImpedanceSession, limit: float, since: float):
    self.fired: float | None = None
    self.last = since
    self._stop = threading.Event()

    def watch():
      while not self._stop.wait(limit / 4):
        now, last = arm.time(), max(session.last_command, since)
        if now - last > limit:
          self.fired, self.last = now, last
          session.soften()
          return
    self._thread = threading.Thread(target=watch, daemon=True)
    self._thread.start()

  def close(self) -> None:
    self._stop.set()
    self._thread.join()


def run_loop(arm: FrankaArm, session: ImpedanceSession, choose: Choose,
             target: Callable[[int], np.ndarray], config: LoopConfig,
             on_start: Callable[[float], None] = lambda t0: None):
  """Runs the loop (see the module doc); ``on_start(t0)`` is called with the robot time of step
  0, ``START_DELAY`` s ahead, so what it starts (an episode's schedule) is in place at step 0's
  reading. Returns (transitions: dict of (steps, ...) arrays with the ``Transition`` fields obs,
  stiffness, force, target, next_obs, valid, prev_stiffness (the session's stiffness at the
  step's reading), and ``time`` s of each step's start (its reading), ``due`` s when it was due
  (step 0's is ``on_start``'s time; ``time - due`` is how late the reading came),
  ``next_force`` (3,) N read at its end, ``measure`` (the reading's scene measure at its end);
  stats: deadline ``misses``, ``plan_ms`` (wall clock of every plan that finished, on time or
  not), ``nonfinite_plans`` (plans with a non-finite stiffness: the last one kept),
  ``late_steps``).
  A stop raises (see the module doc) with what came before attached."""
  period = config.period
  log = {"readings": [], "stiffness": [], "prev_stiffness": [], "targets": [], "valid": [],
         "plan_ms": [], "misses": 0, "nonfinite": 0}

  def timed(k, reading):
    clock = time.perf_counter()
    result = np.asarray(choose(k, reading), float)
    log["plan_ms"].append(1e3 * (time.perf_counter() - clock))
    return result

  start = arm.time() + START_DELAY
  watchdog = _Watchdog(arm, session, config.watchdog_periods * period, since=start)
  try:
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as planner:
      _steps(arm, session, planner, timed, target, config, start, on_start, log, watchdog)
    arm.wait_until(start + config.steps * period)
    log["readings"].append(arm.reading())
  except (ArmStop, KeyboardInterrupt) as err:
    watchdog.close()
    session.soften()  # a no-op after a stop that softened already
    readings = log["readings"]
    if len(readings) == len(log["stiffness"]) and readings:  # no reading ended the last step
      if _readable(arm):
        readings.append(arm.reading())
      else:  # a stalled robot: the last step has no end
        # its start ends the step before
        for field in ("stiffness", "prev_stiffness", "targets", "valid"):
          log[field].pop()
    if log["stiffness"]:
      log["valid"][-1] = False  # the step the stop fell in
      err.transitions, err.stats = _logged(log, readings, start, period)
    raise
  watchdog.close()
  return _logged(log, log["readings"], start, period)


def _readable(arm: FrankaArm) -> bool:
  """Whether the robot still answers a state (not after a stalled connection)."""
  try:
    arm.wait_until(arm.time() + 0.002)  # a tick: StaleStateError when none comes
    return True
  except Exception:  # pylint: disable=broad-except
    return False


def _steps(arm, session, planner, timed, target, config, start, on_start, log, watchdog):
  """The loop's steps (``run_loop``), appending to ``log``."""
  period, pending, missed = config.period, None, 0
  on_start(start)
  for k in range(config.steps):
    due = start + k * period
    arm.wait_until(due)
    reading = arm.reading()._replace(stiffness=np.array(session.stiffness, float))
    log["readings"].append(reading)
    if watchdog.fired is not None:
      raise WatchdogError(f"the loop sent no command from robot time {watchdog.last:.2f} "
                          f"s to {watchdog.fired:.2f} s, over watchdog_periods="
                          f"{config.watchdog_periods:g} periods of {period:g} s; the watchdog "
                          f"stopped the arm compliantly")
    session.check_limits(reading)
    wanted = session.stiffness
    if pending is None or pending.done():
      pending = planner.submit(timed, k, reading)
      while not pending.done() and arm.time() < due + period:
        time.sleep(0.0002)
      if pending.done():
        wanted, pending, missed = pending.result(), None, 0
        log["nonfinite"] += int(not np.all(np.isfinite(wanted)))
      else:
        log["misses"], missed = log["misses"] + 1, missed + 1  # late: discarded when it ends
    else:
      log["misses"], missed = log["misses"] + 1, missed + 1  # the planner still runs a late plan
    if missed >= config.max_missed_plans:
      session.soften(reading)
      raise PlannerStallError(f"{missed} plans in a row missed their {period:g} s deadline "
                              f"(max_missed_plans={config.max_missed_plans}) by robot time "
                              f"{reading.time:.2f} s; the arm was stopped compliantly")
    goal = np.asarray(target(k), float)
    log["prev_stiffness"].append(reading.stiffness)
    log["stiffness"].append(session.apply(wanted, goal))
    log["targets"].append(session.target)
    log["valid"].append(reading.time - due < 0.5 * period)


def _logged(log: dict, readings: list, start: float, period: float):
  """``run_loop``'s (transitions, stats) of the steps in ``log`` (``readings``: one more than the
  steps, the last ending the last step)."""
  steps = len(log["stiffness"])
  states = np.stack([np.concatenate([r.position, r.velocity]) for r in readings])
  times = np.asarray([r.time for r in readings])
  valid = np.asarray(log["valid"], bool)
  transitions = {"obs": states[:-1], "next_obs": states[1:],
                 "stiffness": np.stack(log["stiffness"]),
                 "prev_stiffness": np.stack(log["prev_stiffness"]),
                 "force": np.stack([r.force for r in readings[:-1]]),
                 "target": np.stack(log["targets"]), "time": times[:-1],
                 "due": start + period * np.arange(steps),
                 "valid": valid & (np.diff(times) < 1.5 * period),
                 "next_force": np.stack([r.force for r in readings[1:]]),
                 "measure": np.asarray([r.measure for r in readings[1:]])}
  return transitions, {"misses": log["misses"], "plan_ms": np.asarray(log["plan_ms"]),
                       "nonfinite_plans": log["nonfinite"], "late_steps": int(np.sum(~valid))}
