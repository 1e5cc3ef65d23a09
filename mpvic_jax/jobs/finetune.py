"""Fine-tuning the simulation prior on a robot: the paper's Algorithm 1 on the arm.

The prior (the final model of a ``jobs.explore`` run, ``rundir.load_model``) is the start: its
weights, normaliser and model settings, with a fresh optimiser state (``warm_start``). The arm
first goes home (``FrankaArm.go_home``: a robot prior's home joints, ``arm.prior_home``). Rounds
of ``round_steps`` robot steps at ``rate`` Hz (``franka.runtime.run_loop``: random stiffness, or
curiosity, a CEM plan per step that maximises the ensemble's disagreement, real-robot preset)
each end with a fit of the ensemble on every robot transition so far (warm start, early
stopping on robot transitions held out, the prior's epoch budget). The force comes from the robot (a
person pushes, as in the paper) or, on the stand-in, from its excitation scenario.

Run directory (``rundir``): ``config.json`` (the prior's ``explore`` / ``env`` settings, so
``load_model`` and ``python -m mpvic_jax.evaluate`` read the result like any run, and this job's
``finetune`` settings), ``checkpoints/`` (model, buffer and key after every round, and after a
stop mid-round), ``model/`` (the final model), ``metrics.csv`` (per round: transitions, holdout
MSE, epochs, deadline misses, plan latency median / p99), ``transitions.npz``, ``plan_ms.npy``
(every plan's latency) with its histogram ``latency.png``, and ``summary.json``. A resume
continues after the last checkpoint (a round, or the steps of one before a stop) with the same
settings.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from typing import Any

import jax
import numpy as np

from mpvic_jax._checks import require_nonnegative_int, require_positive_int
from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.data import rundir
from mpvic_jax.data.checkpoint import Checkpointer
from mpvic_jax.franka import runtime, standin
from mpvic_jax.franka.arm import FrankaArm
from mpvic_jax.franka.stops import ArmStop
from mpvic_jax.jobs import plots
from mpvic_jax.planning import mpc
from mpvic_jax.planning.presets import CURIOSITY_PLANNER, PlannerSettings, require_curiosity
from mpvic_jax.sim.env import Transition

EXPLORATIONS = ("random", "curiosity")


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
  """What the fine-tuning runs (validated on construction).

  Attributes:
    steps: robot transitions in all (the paper: 10 000, at 5 Hz 33 min).
    round_steps: robot steps between fits (``steps`` must be a multiple of it).
    rate: Hz of the robot's clock; must be the prior's transition rate (1 / env_dt).
    exploration: 'random' (uniform K in the prior's bounds) or 'curiosity'.
    planner: the curiosity planner (``presets.CURIOSITY_PLANNER``), with 'curiosity'.
    seed: the one seed.
  """
  steps: int = 10_000
  round_steps: int = 500
  rate: float = 5.0
  exploration: str = "random"
  planner: PlannerSettings = CURIOSITY_PLANNER
  seed: int = 0

  def __post_init__(self):
    require_positive_int("steps", self.steps)
    require_positive_int("round_steps", self.round_steps)
    if self.steps % self.round_steps:
      raise ValueError(f"steps={self.steps} must be a multiple of round_steps={self.round_steps}")
    runtime.LoopConfig(rate=self.rate)  # validates the rate
    if self.exploration not in EXPLORATIONS:
      raise ValueError(f"exploration={self.exploration!r} must be one of {EXPLORATIONS}")
    object.__setattr__(self, "planner", require_curiosity("planner", self.planner))
    require_nonnegative_int("seed", self.seed)

  @property
  def rounds(self) -> int:
    return self.steps // self.round_steps


def warm_start(ensemble, prior):
  """The fine-tuning's start from the prior's ``EnsembleState``: its weights and normaliser with
  a fresh optimiser state. The prior's Adam moments are statistics of its simulation gradients;
  carried onto robot data they made each early fit's steps worsen the holdout error until early
  stopping returned the prior unchanged (docs/journal/robot.md, "The optimiser state")."""
  return prior.replace(opt_state=ensemble.optimizer.init(prior.params))


def load_prior(prior: pathlib.Path, config: FinetuneConfig):
  """(ensemble, ``warm_start`` model state, the prior's config.json dict) of ``prior``, checked
  against the loop (before the robot moves): its transition period must be 1 / rate
  (``runtime.check_model_period``) and a round must fill one training minibatch."""
  ensemble, model, meta = rundir.load_model(prior)
  model = warm_start(ensemble, model)
  runtime.check_model_period(meta["env_config"].env_dt, config.rate)
  c = ensemble.config
  if config.round_steps - c.holdout_size(config.round_steps) < c.batch_size:
    raise ValueError(f"round_steps={config.round_steps} leaves fewer training transitions than "
                     f"the prior's batch_size={c.batch_size} after its holdout")
  return ensemble, model, meta


def last_round(out: pathlib.Path):
  """(ensemble, model state, robot transitions (numpy dict of ``buffer.FIELDS``), rounds done)
  at the last checkpoint of the fine-tuning run in ``out`` (one still going, or stopped before
  its ``model/``). Raises ``CheckpointError`` if it has none."""
  settings = rundir.read_settings(out / rundir.CONFIG_FILE, "finetune")
  config = FinetuneConfig(**settings["finetune"])
  ensemble, model, _ = rundir.load_model(pathlib.Path(settings["prior"]))
  ckpt = Checkpointer(out / "checkpoints", max_to_keep=2)
  try:
    state, saved = ckpt.restore(_fresh_state(model, config))
  finally:
    ckpt.close()
  return ensemble, state["model"], buffer_lib.as_numpy(state["buffer"]), len(saved["rows"])


def _fresh_state(model, config: FinetuneConfig) -> dict[str, Any]:
  """The run's state before its first round (a checkpoint's template): the prior's model, an
  empty buffer of ``steps`` transitions (with their K_prev for a model that reads it), the seed's
  key."""
  return {"model": model, "buffer": buffer_lib.create(config.steps, model.takes_prev_stiffness),
          "key": jax.random.PRNGKey(config.seed)}


def _save(ckpt: Checkpointer, state, meta: dict) -> None:
  """A checkpoint after the last one (a round done, or a stop in one)."""
  latest = ckpt.latest_step()
  ckpt.save(0 if latest is None else latest + 1, state, meta)


def _as_transitions(logged: dict) -> Transition:
  """``run_loop``'s transitions as the buffer's ``Transition``."""
  return Transition(**{f: np.asarray(logged[f], np.float32) for f in buffer_lib.ALL_FIELDS},
                    valid=logged["valid"], saturation=np.zeros(len(logged["valid"]), np.float32))


class _Coach:
  """On a real arm: tells the person what to push (the prior's excitation: changing directions,
  up to ``force_range`` N per axis) and, after each round, the progress over ``steps`` and the
  force range covered so far per axis, warning when a round saw too little force to learn from."""

  def __init__(self, force_range: float, steps: int, log):
    self.force_range, self.steps, self.log = force_range, steps, log
    self.low, self.high = np.zeros(3), np.zeros(3)
    log(f"push the hand in changing directions (x, y, z, both ways), changing every second or "
        f"so, up to about {force_range:g} N per axis (the range the prior explored); let go "
        f"while a round's model fits")

  def round_done(self, round_: int, round_steps: int, force: np.ndarray) -> None:
    self.low, self.high = np.minimum(self.low, force.min(0)), np.maximum(self.high, force.max(0))
    done = (round_ + 1) * round_steps
    bar = "#" * int(30 * done / self.steps)
    cover = ", ".join(f"{a} [{lo:+.0f}, {hi:+.0f}] N" for a, lo, hi in
                      zip("xyz", self.low, self.high))
    self.log(f"[{bar:<30}] {done}/{self.steps} steps; forces so far: {cover}")
    if np.percentile(np.linalg.norm(force, axis=1), 90) < 0.2 * self.force_range:
      self.log(f"warning: this round's pushes stayed under {0.2 * self.force_range:g} N (90% of "
               f"its steps): too little force to learn from; push harder in the next round")


def excitation(rate: float, seed: int, force_range: float) -> standin.Scenario:
  """The stand-in's random excitation, the simulation's (``EnvConfig.excitation``'s
  ``force_range``): a uniform force in [-force_range, force_range] N per axis, a new one every
  step at ``rate`` Hz."""
  return standin.Scenario("excitation", force=(force_range,) * 3, hold=1.0 / rate, seed=seed)


def round_seed(config: FinetuneConfig, round_: int) -> int:
  """The seed of round ``round_``'s excitation: its own draws in each round."""
  return int(np.random.default_rng([config.seed, round_]).integers(2 ** 31))


def _chooser(config: FinetuneConfig, ensemble, env_config, model, key: jax.Array):
  """``choose(k, reading) -> stiffness`` of the round's exploration (see the module doc)."""
  lo, hi = env_config.stiffness_min, env_config.stiffness_max
  if config.exploration == "random":
    rng = np.random.default_rng(np.asarray(key).ravel().tolist())
    return lambda k, reading: rng.uniform(lo, hi, 3)
  planner = mpc.MPVICPlanner(ensemble, mpc.exploration_cost,
                             config.planner.planner_config(env_config))
  cost = mpc.ExplorationCostParams(output_scale=model.normaliser.target_std ** 2)
  return runtime.PlanChooser(planner, model, cost, lambda k: np.zeros(3), key)


def finetune(arm: FrankaArm, prior: pathlib.Path, config: FinetuneConfig, out: pathlib.Path,
             resume: bool = False, log=functools.partial(print, flush=True),
             loaded=None, robot: standin.Standin | None = None,
             watchdog_periods: float = runtime.LoopConfig.watchdog_periods) -> dict:
  """Runs (or resumes) the fine-tuning into ``out`` on the connected ``arm``; returns the
  summary. ``loaded``: ``load_prior(prior, config)``'s result where the caller has it already
  (else it is loaded here). ``robot``: the stand-in, which then applies ``excitation`` over each
  round, its force changes on the loop's step boundaries (None: a real arm, where a person
  pushes, told what to do and how the rounds cover the force range). A stop of the arm
  (``stops.ArmStop``, Ctrl-C) mid-round keeps that round's steps before it: they are appended and
  checkpointed with the round's progress, the error propagates, and a resume runs the round's
  remaining steps. ``watchdog_periods``: ``runtime.LoopConfig``'s."""
  ensemble, model, meta = load_prior(prior, config) if loaded is None else loaded
  env_config = meta["env_config"]
  settings = {"explore": meta["explore"], "finetune": dataclasses.asdict(config),
              "prior": str(prior), "robot": arm.config.address,
              "gains_time_constant": arm.config.gains_time_constant,
              # the tool told to the robot: the model learned the arm carrying what this
              # tells (an untold tool's sag is in its data), so its tasks should tell the same
              "payload_mass": arm.config.payload_mass,
              "payload_com": list(arm.config.payload_com)}
  if not resume:
    rundir.write_settings(out / rundir.CONFIG_FILE, settings)
  state = _fresh_state(model, config)
  rows, plan_ms, partial = [], [], None
  ckpt = Checkpointer(out / "checkpoints", max_to_keep=2)
  if resume and ckpt.latest_step() is not None:
    state, saved = ckpt.restore(state)
    rows, plan_ms, partial = saved["rows"], saved["plan_ms"], saved.get("partial")
    log(f"resuming {out} after round {len(rows)}"
        + (f" and {partial['steps']} steps of the next" if partial else "")
        + f" ({int(state['buffer'].size)} transitions)")
  append = jax.jit(buffer_lib.append)
  # One impedance session for all rounds. While the model fits, the arm is held at home at the
  # mid stiffness: at a round's last random K (down to K_min) the excitation that goes on (the
  # stand-in's; on a real arm, the person's) would push it far (and into the floor).
  k_mid = 0.5 * (env_config.stiffness_min + env_config.stiffness_max)
  arm.go_home()  # the home the prior learned about (ArmConfig.home_joints), or where it was
  force_range = env_config.excitation.force_range
  coach = _Coach(force_range, config.steps, log) if robot is None else None
  with arm.impedance(np.full(3, k_mid)) as session:
    if coach is not None:
      log("hands off the arm: its force offset is measured at rest")
    if (hint := arm.load_hint(arm.calibrate_force())) is not None:
      log(hint)
    for round_ in range(len(rows), config.rounds):
      before = partial if partial and partial["round"] == round_ else {}  # its steps so far
      done = before.get("steps", 0)
      round_key = jax.random.fold_in(state["key"], round_)
      # A resumed round's rest draws its own stiffness and forces (the part's key and seed).
      part_key = round_key if not done else jax.random.fold_in(round_key, 1_000_000 + done)
      choose = _chooser(config, ensemble, env_config, state["model"].for_inference(), part_key)
      loop = runtime.LoopConfig(rate=config.rate, steps=max(config.round_steps - done, 1),
                                watchdog_periods=watchdog_periods)
      on_start = lambda t0: None  # noqa: E731  (a real arm: the person pushes)
      if robot is not None:
        scenario = excitation(config.rate, round_seed(config, round_) + done,
                              force_range)
        on_start = lambda t0: robot.episode(scenario, t0, loop.steps * loop.period)  # noqa: E731
      out_round, stats = None, None
      try:
        if done < config.round_steps:
          out_round, stats = runtime.run_loop(arm, session, choose, lambda k: np.zeros(3), loop,
                                              on_start=on_start)
          session.hold(np.full(3, k_mid))
          state["buffer"] = append(state["buffer"], _as_transitions(out_round))
        # The prior's normaliser stays: refitted to the robot's data it would rescale every
        # input and output under the prior's weights, and the warm start would begin far from
        # the prior.
        state["model"], fit = ensemble.fit(state["model"],
                                           buffer_lib.to_dataset(state["buffer"]),
                                           jax.random.fold_in(round_key, 1),
                                           capacity=config.steps, refit_normaliser=False)
      except (ArmStop, KeyboardInterrupt) as err:
        logged = out_round if out_round is not None else getattr(err, "transitions", None)
        if out_round is None and logged is not None:  # the round's steps before the stop
          state["buffer"] = append(state["buffer"], _as_transitions(logged))
        if logged is not None:
          ms = (stats or err.stats)["plan_ms"]
          plan_ms += [float(v) for v in ms]
          partial = {"round": round_, "steps": done + len(logged["obs"]),
                     "invalid": before.get("invalid", 0) + int(np.sum(~logged["valid"])),
                     "misses": before.get("misses", 0) + (stats or err.stats)["misses"],
                     "robot_time_s": float(logged["time"][-1])}
          _save(ckpt, state, {"rows": rows, "plan_ms": plan_ms, "partial": partial})
        raise
      if out_round is None:  # resumed after its steps, before its fit
        out_round = {"valid": np.ones(0, bool), "force": np.zeros((0, 3)),
                     "time": np.asarray([before["robot_time_s"]])}
        stats = {"plan_ms": np.zeros(0), "misses": 0}
      ms = stats["plan_ms"]
      plan_ms += [float(v) for v in ms]
      rows.append({"round": round_, "transitions": int(state["buffer"].size),
                   "invalid": before.get("invalid", 0) + int(np.sum(~out_round["valid"])),
                   "epochs": fit["epochs"],
                   "holdout_mse_norm": float(np.mean(fit["holdout_mse"])),
                   "misses": before.get("misses", 0) + stats["misses"],
                   "plan_median_ms": float(np.median(ms)) if len(ms) else None,
                   "plan_p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
                   "robot_time_s": float(out_round["time"][-1])})
      partial = None
      _save(ckpt, state, {"rows": rows, "plan_ms": plan_ms})
      log(f"round {round_ + 1}/{config.rounds}: {rows[-1]['transitions']} transitions, holdout "
          f"MSE {rows[-1]['holdout_mse_norm']:.3g} (normalised), {rows[-1]['misses']} missed "
          f"plans")
      if coach is not None and len(out_round["force"]):
        coach.round_done(round_, config.round_steps, out_round["force"])
  ckpt.close()
  rundir.write_csv(out / "metrics.csv", rows)
  rundir.save_npz(out / "transitions.npz", buffer_lib.as_numpy(state["buffer"]))
  np.save(out / "plan_ms.npy", np.asarray(plan_ms))
  plots.plot_latency(plan_ms, 1.0 / config.rate, sum(r["misses"] for r in rows),
                     out / "latency.png")
  rundir.save_model(out, config.rounds - 1, state["model"],
                    {"explore": meta["explore"]})
  summary = {"prior": str(prior), "transitions": int(state["buffer"].size),
             "rejected": int(state["buffer"].rejected),
             "misses": int(sum(r["misses"] for r in rows)),
             "plan_median_ms": float(np.median(plan_ms)) if plan_ms else None,
             "holdout_mse_norm": rows[-1]["holdout_mse_norm"]}
  rundir.write_json(out / "summary.json", summary)
  return summary
