"""Deep MPVIC's tasks on a robot: the model of a run (a fine-tuned prior, or any ``explore`` run
at the robot's rate) plans the stiffness at every step of the robot loop
(``franka.runtime.run_loop``), with the tasks' own costs and schedules, never retrained
(``python -m mpvic_jax.deploy run`` is its command line).

Tasks on the robot (``ROBOT_TASKS``, with the stand-in's scene for each): a, the sinusoidal
force of ``tasks.TaskConfig`` on the hand (applied by the stand-in; on a real arm, by a person);
d, boxes set onto a tray the hand holds; e, the hand pulls a drawer 15 cm. Each variant of a
task (a: ``a_high`` and ``a_low``) runs ``trials`` episodes, the arm moved home before each, the
stand-in's scene reset and its schedule started with the episode. Into ``out`` it writes per
variant V, as ``jobs.evaluate`` does: ``V.png`` (Fig. 6 style), ``V.csv``, ``V.mp4`` (the
stand-in's scene in trial 0), ``V_transitions.npz`` (the robot transitions, ``rundir`` layout);
and ``latency.png``, ``plan_ms.npy`` and ``summary.json`` (per variant ``report.summarise``'s
numbers and checks, deadline misses, plan latency).
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import time
from typing import NamedTuple

import jax
import numpy as np

from mpvic_jax import tasks
from mpvic_jax._checks import (
  as_config,
  require_float,
  require_nonnegative_int,
  require_positive_int,
)
from mpvic_jax.data import rundir
from mpvic_jax.franka import runtime, scenes, standin
from mpvic_jax.franka.arm import ROBOT_STIFFNESS_LIMIT, FrankaArm
from mpvic_jax.franka.stops import ArmStop
from mpvic_jax.jobs import plots, report
from mpvic_jax.planning import mpc
from mpvic_jax.planning.presets import PlannerSettings, tracking_planner
from mpvic_jax.sim import render


class RobotTask(NamedTuple):
  """A task's robot side: the stand-in's scene (``scenes.SCENES``), whether the stand-in applies
  the task's sinusoidal force (``tasks.TaskConfig.force_*``), and the record name of the scene's
  measure (None: the task has none)."""
  scene: str
  sinusoid: bool = False
  measure: str | None = None


# The tasks that run on the robot (a task of ``tasks.SPECS`` with an entry here runs there too).
ROBOT_TASKS = {"a": RobotTask("none", sinusoid=True), "d": RobotTask("tray"),
               "e": RobotTask("drawer", measure="drawer_opening")}


# The robot tasks' planner, where it differs from the simulated tasks': the paper's robot preset;
# PETS's 'cap' (with that preset's sigma restarting at a quarter of the range each plan,
# 'truncate' holds K near 650 N/m at rest even with the ideal model: docs/journal/robot.md, "Why
# it was stiff at rest"); from 300 N/m, compliant as in the paper ("a very low initial
# stiffness"), as the preset's five iterations come down from the middle of the bounds over
# several steps.
ROBOT_PLANNER = PlannerSettings(cem_preset="real_robot", bound_handling="cap",
                                start_stiffness=300.0)


@dataclasses.dataclass(frozen=True)
class RobotTaskConfig:
  """How the tasks run on the robot (validated on construction).

  Attributes:
    trials: episodes per variant.
    duration: s per episode (``tasks.TaskConfig.duration``; a whole number of the model's steps).
    planner: the task planner (``ROBOT_PLANNER``); its ``start_stiffness`` is where each episode
      starts (held axes at their values) and the first plan's CEM mean.
    seed: the one seed (plans, the force noise, the drop spots).
  """
  trials: int = 1
  duration: float = 10.0
  planner: PlannerSettings = ROBOT_PLANNER
  seed: int = 0

  def __post_init__(self):
    require_positive_int("trials", self.trials)
    tasks.TaskConfig(duration=self.duration)  # validates it
    object.__setattr__(self, "planner", as_config("planner", self.planner, PlannerSettings))
    start = self.planner.start_stiffness
    if start is None:
      raise ValueError("start_stiffness=None: the robot tasks start from a stiffness, N/m in "
                       f"[0.0, {ROBOT_STIFFNESS_LIMIT}]")
    require_float("start_stiffness", start, 0.0, ROBOT_STIFFNESS_LIMIT, unit=" (N/m)")
    require_nonnegative_int("seed", self.seed)


SUMMARY_FILE = "summary.json"  # the run's settings and the tasks done (``rundir``'s contract)


def check_out(out: pathlib.Path, summary: dict, resume: bool) -> dict:
  """``rundir.check_out`` of the robot tasks' settings (``summary``'s model, robot, rate and
  config) in ``out``: the summary to carry on, with the tasks a resumed run has done. Raises
  ``ValueError`` for a run there without ``resume``, other settings, or no writable ``out``."""
  settings = {key: summary[key] for key in ("model", "robot", "rate", "config")}
  if rundir.check_out(out, "robot_tasks", settings, resume, SUMMARY_FILE):
    return {**summary, "tasks": rundir.read_settings(out / SUMMARY_FILE, "robot_tasks")["tasks"]}
  return summary


def told_tool(meta: dict) -> tuple[float, tuple] | None:
  """(kg, centre of mass (3,) m) of the tool told to the robot a fine-tuned model
  (``rundir.load_model``'s ``meta``) learned on; None for a prior or a run before it was kept."""
  if "payload_mass" not in meta:
    return None
  return float(meta["payload_mass"]), tuple(float(v) for v in meta["payload_com"])


def tool_note(meta: dict, payload_mass: float) -> str | None:
  """A note when a fine-tuned model (``rundir.load_model``'s ``meta``) learned the arm with
  another tool told to the robot than ``payload_mass`` kg: an untold tool's sag is in its data,
  so it plans for a load the arm may no longer carry (None: the same, or not a fine-tuning)."""
  told = told_tool(meta)
  if told is None or abs(told[0] - payload_mass) < 1e-6:
    return None
  return (f"note: the model was fine-tuned with a {told[0]:g} kg tool told to the robot; this run "
          f"tells {payload_mass:g} kg (--payload): if the hand carries the same tool, pass "
          f"--payload {told[0]:g} --payload-com {' '.join(f'{v:g}' for v in told[1])}")


def check_task(task: str) -> RobotTask:
  """The robot side of ``task``; ``ValueError`` for a task the robot path lacks."""
  if task not in ROBOT_TASKS:
    raise ValueError(f"task={task!r} does not run on the robot; allowed: {tuple(ROBOT_TASKS)}")
  return ROBOT_TASKS[task]


def task_config(task: str, env_config, config: RobotTaskConfig, rate: float) -> tasks.TaskConfig:
  """The task's ``TaskConfig`` at the model's period, which must be the loop's (``rate`` Hz)."""
  check_task(task)
  runtime.check_model_period(env_config.env_dt, rate)
  return tasks.TaskConfig(task=task, env=env_config, duration=config.duration)


def schedule(task_config: tasks.TaskConfig, rng: np.random.Generator, rate: float):
  """The stand-in's side of one episode: (the force ``standin.Scenario``, the drops: (t s,
  (dx, dy, dz) m from the TCP) per box), as the simulated task draws them."""
  c, spec = task_config, task_config.spec
  scenario = standin.Scenario()
  if ROBOT_TASKS[spec.name].sinusoid:
    scenario = standin.Scenario("sinusoid", hold=1.0 / rate, amplitude=c.force_amplitude,
                                frequency=c.force_frequency, noise=c.force_noise, start=c.rest_s,
                                seed=int(rng.integers(2 ** 31)))
  drops = []
  if spec.dropped_bodies:
    lo, hi = c.drop_range
    for i, spot in enumerate(spec.drop_spots):
      offset = (*(np.asarray(spot) + rng.uniform(-0.01, 0.01, 2)), rng.uniform(lo, hi))
      drops.append((c.drop_interval * (i + 1), offset))
  return scenario, drops


def episode_record(transitions: dict, task_config: tasks.TaskConfig,
                   cost_params: mpc.TrackingCostParams,
                   nonfinite_costs: dict[int, int] | None = None) -> dict[str, np.ndarray]:
  """One robot episode (``run_loop``'s transitions) as the task runner's records
  (``tasks.rollout``: row i after step i, (steps, 1) arrays), so ``report`` and ``plots`` take it
  as a simulated trial: the deviation and force after the step, the stiffness during it, the
  reward -eq. (7) of the step, the task's success measure, and each step's non-finite sampled
  costs (``PlanChooser.nonfinite_costs``; a missed plan's count as 0)."""
  after = np.concatenate([transitions["next_obs"], transitions["next_force"],
                          np.concatenate([transitions["target"][1:],
                                          np.asarray(task_config.target_at(
                                              len(transitions["target"])
                                              * task_config.env.env_dt))[None]])], axis=1)
  step = mpc.StepInfo(*(np.asarray(transitions[f], np.float32) for f in
                        ("obs", "next_obs", "stiffness", "force", "target")), None, 0)
  cost = mpc.tracking_cost(cost_params, step)  # (steps,): eq. (7) broadcasts over steps
  nonfinite = [(nonfinite_costs or {}).get(k, 0) for k in range(len(after))]
  out = {"reward": -np.asarray(cost), "obs": after,
         "diverged": np.zeros(len(after)), "nonfinite_costs": np.asarray(nonfinite)}
  for i, axis in enumerate(report.AXES):
    out[f"dpos_{axis}"] = after[:, i] - after[:, 9 + i]
    out[f"stiffness_{axis}"] = transitions["stiffness"][:, i]
    out[f"force_{axis}"] = after[:, 6 + i]
  measure = ROBOT_TASKS[task_config.spec.name].measure
  if measure and np.all(np.isfinite(transitions["measure"])):  # NaN on a real arm
    out[measure] = transitions["measure"]
  return {k: np.asarray(v)[:, None] for k, v in out.items()}


def run_task(arm: FrankaArm, robot: standin.Standin | None, model_dir: pathlib.Path, task: str,
             config: RobotTaskConfig, rate: float, out: pathlib.Path, loaded=None,
             log=functools.partial(print, flush=True),
             before_trial=lambda name, trial: None,
             watchdog_periods: float = runtime.LoopConfig.watchdog_periods) -> dict:
  """Runs every variant of ``task`` on the connected ``arm`` (``robot``: the stand-in's handle,
  or None on a real arm) into ``out``; returns the task's summary (its variants'). ``loaded``:
  ``rundir.load_model(model_dir)`` where the caller has it; ``before_trial(variant, trial)``
  runs after the arm is home, before each trial (on a real arm: a person resets the scene). A
  control exception (a reflex, the force limit) stops the arm and propagates; the variants
  finished are saved, and the stopped variant's trials so far as
  ``V_stopped_transitions.npz``. ``watchdog_periods``: ``runtime.LoopConfig``'s."""
  ensemble, model, meta = rundir.load_model(model_dir) if loaded is None else loaded
  base = task_config(task, meta["env_config"], config, rate)
  model = model.for_inference()
  planner = tracking_planner(ensemble, base.env, config.planner, base.fixed_stiffness)
  key = jax.random.PRNGKey(config.seed)
  clock = time.perf_counter()
  chooser = runtime.PlanChooser(planner, model, base.cost_params(),
                                lambda k: base.target_at(k * base.env.env_dt), key)
  log(f"task {task}: the {config.planner.cem_preset} plan compiled in "
      f"{time.perf_counter() - clock:.1f} s")
  out.mkdir(parents=True, exist_ok=True)
  loop = runtime.LoopConfig(rate=rate, steps=base.steps, watchdog_periods=watchdog_periods)
  k_start = np.asarray([config.planner.start_stiffness if held is None else held
                        for held in base.fixed_stiffness or (None,) * 3])
  summary, plan_ms, misses = {}, [], 0
  for v, (name, alpha_r) in enumerate(base.spec.variants):
    variant = dataclasses.replace(base, alpha_r=alpha_r)
    chooser.cost_params = variant.cost_params()
    records, raw, stats_all = [], [], []
    video = out / f"{name}_qpos.npy" if robot is not None else None  # trial 0's recording
    for trial in range(config.trials):
      rng = np.random.default_rng([config.seed, v, trial])
      arm.go_home()
      before_trial(name, trial)
      if robot is not None:  # the scene as a trial starts, before the force offset is measured
        robot.reset_scene()
        arm.wait_until(arm.time() + 0.1)
      chooser.reset(jax.random.fold_in(key, v * config.trials + trial), k_start)
      start = lambda t0: None  # noqa: E731  (a real arm: the person's or the scene's own)
      if robot is not None:
        scenario, drops = schedule(variant, rng, rate)
        record = video if trial == 0 else None
        start = lambda t0: robot.episode(scenario, t0, variant.duration, drops,  # noqa: E731
                                         record=record)
      with arm.impedance(k_start) as session:
        offset = arm.calibrate_force()  # at rest, the scene reset, before the episode's force
        hint = arm.load_hint(offset) if v == trial == 0 else None  # once a task
        if hint is not None:
          log(hint)
        try:
          transitions, stats = runtime.run_loop(arm, session, chooser, chooser.target, loop,
                                                on_start=start)
        except (ArmStop, KeyboardInterrupt) as err:  # the trials so far and the stopped one
          done = raw + [err.transitions] if getattr(err, "transitions", None) else raw
          if done:
            rundir.save_npz(out / f"{name}_stopped_transitions.npz",
                            {k: np.concatenate([r[k] for r in done]) for k in done[0]})
          raise
      records.append(episode_record(transitions, variant, chooser.cost_params,
                                    chooser.nonfinite_costs))
      raw.append(transitions)
      stats_all.append(stats)
      log(f"{name} trial {trial + 1}/{config.trials}: return "
          f"{records[-1]['reward'].sum():.3f}, {stats['misses']} missed plans")
    result = _write_variant(records, raw, stats_all, variant, name, out, video)
    summary[name] = result
    plan_ms += [float(x) for s in stats_all for x in s["plan_ms"]]
    misses += result["misses"]
  summary.update(report.variant_checks(summary))
  np.save(out / f"plan_ms_{task}.npy", np.asarray(plan_ms))
  plots.plot_latency(plan_ms, loop.period, misses, out / f"latency_{task}.png")
  return summary


def _write_variant(records, raw, stats_all, variant: tasks.TaskConfig, name: str,
                   out: pathlib.Path, video: pathlib.Path | None) -> dict:
  """One variant's files (see the module doc) and its summary."""
  records = {k: np.concatenate([r[k] for r in records], axis=1) for k in records[0]}
  dt = variant.env.env_dt
  result = report.summarise(records, variant)
  ms = np.concatenate([s["plan_ms"] for s in stats_all])
  result.update(alpha_r=variant.alpha_r, misses=int(sum(s["misses"] for s in stats_all)),
                late_steps=int(sum(s["late_steps"] for s in stats_all)),
                nonfinite_plans=int(sum(s["nonfinite_plans"] for s in stats_all)),
                plan_median_ms=float(np.median(ms)) if len(ms) else None,
                plan_p99_ms=float(np.percentile(ms, 99)) if len(ms) else None)
  report.write_csv(records, dt, out / f"{name}.csv")
  plots.plot_variant(records, dt, f"task {name} on the robot (α_R = {variant.alpha_r}), "
                     f"{len(raw)} trials, mean ± std", out / f"{name}.png",
                     moving_target=variant.spec.goal is not None)
  rundir.save_npz(out / f"{name}_transitions.npz",
                  {k: np.concatenate([r[k] for r in raw]) for k in raw[0]})
  if video is not None:
    _render(video, ROBOT_TASKS[variant.spec.name].scene, out / f"{name}.mp4")
  return result


def _render(qpos_path: pathlib.Path, scene: str, path: pathlib.Path, timeout: float = 30.0):
  """The stand-in's recording of an episode (its scene's qpos at ``standin.RECORD_FPS``) as an
  MP4."""
  deadline = time.monotonic() + timeout
  while not qpos_path.exists() and time.monotonic() < deadline:
    time.sleep(0.1)
  if not qpos_path.exists():
    print(f"{path.name} not written (the stand-in saved no recording); every other output is "
          f"saved")
    return
  render.write_mp4_or_warn(scenes.build_model(scene), np.load(qpos_path), path,
                           fps=standin.RECORD_FPS, camera=scenes.CAMERA)
