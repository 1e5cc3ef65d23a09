"""Deep MPVIC on the evaluation tasks with the model of an exploration run, never retrained
(``python -m mpvic_jax.evaluate`` is its command line).

One model (``RUN_DIR/model``, written by ``python -m mpvic_jax.explore``), one planner, and per
task only the cost weights, the schedule and the fixed axes change. Each task runs as variants
(task a: ``a_high`` with α_R = 0.1 and ``a_low`` with α_R = 0.01, the paper's Fig. 6 a and b;
``b``, ``c``, ``d``, ``e`` with α_R = 0.1: Fig. 6 c, d and the two real-robot tasks, with the drop
statistics (b, d) or the cube's distance to its target (c) and the drawer's opening (e) in their
summaries), every variant all its trials at once (vmap over trials, ``lax.scan`` over steps,
jitted chunks). Into ``--out``
(default ``RUN_DIR/eval``) it writes per variant V:

* ``V.png``: Δpos, K and f_ext per axis vs time, mean ± std over trials (as the paper's Fig. 6);
* ``V.csv``: every trial's time series (trial, t, dpos_*, stiffness_*, force_*, reward, and
  ``object_error`` in c, ``drawer_opening`` in e, m);
* ``V.mp4``: trial 0 rendered;

and ``summary.json``: per variant the episode return (mean, std over trials), the success
measures, the qualitative checks of the paper's claims, timing and fault counts.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time

import jax
import numpy as np
from tqdm import tqdm

from mpvic_jax import platform, sharding, tasks
from mpvic_jax._checks import as_config, require_nonnegative_int, require_positive_int
from mpvic_jax.data import rundir
from mpvic_jax.jobs import plots, report
from mpvic_jax.planning import mpc
from mpvic_jax.planning.presets import PlannerSettings, tracking_planner
from mpvic_jax.sim import render

CHUNK_STEPS = 10  # env steps per jitted call (progress granularity)


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
  """How the tasks are run (validated on construction).

  Attributes:
    trials: episodes per variant (the paper: 20 for task a).
    seed: the one seed of the evaluation.
    duration: episode length, s (``tasks.TaskConfig.duration``).
    planner: the task planner (``PlannerSettings``' defaults: the simulation preset, the
      ensemble's mean with 'truncate', from the middle of the bounds; on the main job's model
      that beat TS-inf with 'cap' on every task's return, with K at rest about half,
      docs/journal/tasks.md).
  """
  trials: int = 20
  seed: int = 0
  duration: float = tasks.TaskConfig.duration
  planner: PlannerSettings = PlannerSettings()

  def __post_init__(self):
    require_positive_int("trials", self.trials)
    tasks.TaskConfig(duration=self.duration)  # validates it
    require_nonnegative_int("seed", self.seed)
    object.__setattr__(self, "planner", as_config("planner", self.planner, PlannerSettings))

  @classmethod
  def default_for(cls, platform: str) -> "EvaluateConfig":
    """TS-inf's particles by platform (with ``propagation='ts_inf'``): CPU 5 (one per member),
    a few minutes on 2 cores; accelerators P = 20."""
    return cls() if platform == "cpu" else cls(planner=PlannerSettings(particles=20))


def make_planner(ensemble, task_env: tasks.TaskEnv, config: EvaluateConfig) -> mpc.MPVICPlanner:
  """The planner of ``config`` for one task (its robot's bounds and fixed axes)."""
  return tracking_planner(ensemble, task_env.robot.config, config.planner,
                          task_env.config.fixed_stiffness)


def run_variant(ensemble, model_state, task_env: tasks.TaskEnv, config: EvaluateConfig,
                key, name: str = "", progress: bool = True,
                cost_params: mpc.TrackingCostParams | None = None,
                programs: dict | None = None,
                devices: list | None = None) -> tuple[dict[str, np.ndarray], dict]:
  """All trials of one task variant, in jitted chunks of up to ``CHUNK_STEPS`` steps (a progress
  bar between them). ``cost_params`` (default: the task config's) weight both the plans and the
  reward, so variants that differ only in them (task a's α_R) share one compiled program
  through ``programs`` (a dict the caller keeps, keyed by task env). ``devices`` (default: the
  first device): the trials are split over them (``sharding``; ``model_state`` and
  ``cost_params`` must be replicated there, as ``evaluate`` does). Returns ((steps, trials,
  ...) arrays, timing dict)."""
  task_config = task_env.config
  steps = task_config.steps
  chunk = math.gcd(steps, CHUNK_STEPS)
  cost_params = task_config.cost_params() if cost_params is None else cost_params
  programs = {} if programs is None else programs
  devices = jax.devices()[:1] if devices is None else devices
  start = time.perf_counter()
  if task_env not in programs:
    planner = make_planner(ensemble, task_env, config)
    def start_trials(k, c):
      carry = tasks.mpvic_start(task_env, planner, config.trials, k,
                                 config.planner.start_stiffness)
      return carry._replace(state=tasks.with_cost_params(carry.state, c))
    programs[task_env] = {"begin": jax.jit(start_trials), "advance": jax.jit(
        lambda m, p, c: tasks.mpvic_steps(task_env, planner, m, p, c, chunk))}
  program = programs[task_env]
  carry = sharding.split_batch(program["begin"](key, cost_params), devices)
  if "compiled" not in program:  # compiled for the carry's placement (split over the devices)
    program["compiled"] = program["advance"].lower(model_state, cost_params, carry).compile()
  compiled = program["compiled"]
  compile_s = time.perf_counter() - start
  pieces = []
  with tqdm(total=steps, unit="step", desc=name,
            disable=not (progress and sharding.is_primary())) as bar:
    start = time.perf_counter()
    for _ in range(steps // chunk):
      carry, out = compiled(model_state, cost_params, carry)
      pieces.append(sharding.to_host(out))  # also trials spread over several hosts
      bar.update(chunk)
    run_s = time.perf_counter() - start
  out = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *pieces)
  return out, {"compile_s": compile_s, "run_s": run_s,
               "plans_per_s": steps * config.trials / run_s}


def evaluate(model_dir: pathlib.Path, task_names: list[str], config: EvaluateConfig,
             out_dir: pathlib.Path, devices: int = 1) -> dict:
  """Runs every variant of ``task_names`` with the model of ``model_dir`` (loaded once; see
  ``rundir.load_model`` for the errors of a bad directory); returns the summary. ``devices``:
  split the trials over this many JAX devices (0 = all; ``config.trials`` must divide evenly),
  the same numbers as one device's up to float rounding."""
  device_list = sharding.resolve_devices(devices, config.trials, "trials")
  ensemble, model_state, meta = rundir.load_model(model_dir)
  model_state = sharding.replicate(model_state, device_list)
  env_config = meta["env_config"].with_backend("auto", num_envs=1)
  # A bad particle count fails here, before compiling.
  tracking_planner(ensemble, env_config, config.planner)
  out_dir.mkdir(parents=True, exist_ok=True)
  summary = {"model": str(model_dir), "config": dataclasses.asdict(config),
             "jax_backend": platform.backend(), "devices": len(device_list), "variants": {}}
  key = jax.random.PRNGKey(config.seed)
  programs = {}
  for task in task_names:
    # The variants of a task differ only in cost weights, traced: one env and one compile
    task_env = tasks.make(tasks.TaskConfig(task=task, env=env_config,
                                              duration=config.duration))
    for name, alpha_r in task_env.spec.variants:
      task_config = dataclasses.replace(task_env.config, alpha_r=alpha_r)
      print(f"{name}: {config.trials} trials x {task_config.steps} steps "
            f"({config.planner.cem_preset} CEM, {config.planner.label}) ...", flush=True)
      out, timing = run_variant(ensemble, model_state, task_env, config,
                                jax.random.fold_in(key, len(summary["variants"])), name,
                                cost_params=sharding.replicate(task_config.cost_params(),
                                                               device_list),
                                programs=programs, devices=device_list)
      result = {**report.summarise(out, task_config), **timing, "alpha_r": task_config.alpha_r}
      print(f"  return {result['return_mean']:.3f} ± {result['return_std']:.3f}, mean deviation "
            f"{100 * result['deviation_mean_m']:.2f} cm, K at rest / under force "
            f"{result.get('stiffness_at_rest_mean') or float('nan'):.0f} / "
            f"{result['stiffness_under_force_mean']:.0f} N/m; {timing['run_s']:.1f} s "
            f"(+{timing['compile_s']:.1f} s compile)", flush=True)
      if "object_error_mean_m" in result:
        print(f"  cube {100 * result['object_error_mean_m']:.2f} ± "
              f"{100 * result['object_error_std_m']:.2f} cm from its target", flush=True)
      if "drawer_opening_mean_m" in result:
        print(f"  drawer open {100 * result['drawer_opening_mean_m']:.2f} ± "
              f"{100 * result['drawer_opening_std_m']:.2f} cm", flush=True)
      if result["diverged"]:
        steps, trials = np.nonzero(np.asarray(out["diverged"]))
        print(f"  diverged in trial(s) {sorted(set(trials.tolist()))}, first at t = "
              f"{(steps.min() + 1) * task_config.env.env_dt:.1f} s (the arm past its limits or "
              f"an object launched by a contact blow-up): the robot was reset there", flush=True)
      summary["variants"][name] = result
      if not sharding.is_primary():  # several hosts: process 0 writes the files
        continue
      dt = task_config.env.env_dt
      report.write_csv(out, dt, out_dir / f"{name}.csv")
      plots.plot_variant(out, dt, f"task {name} (α_R = {task_config.alpha_r}), "
                   f"{config.trials} trials, mean ± std", out_dir / f"{name}.png",
                   moving_target=task_env.spec.goal is not None)
      robot = task_env.robot
      home = np.asarray(robot.home_qpos)[None]
      render.write_mp4_or_warn(robot.mj_model, np.concatenate([home, out["qpos"][:, 0]]),
                               out_dir / f"{name}.mp4")
  summary.update(report.variant_checks(summary["variants"]))
  if sharding.is_primary():
    rundir.write_settings(out_dir / "summary.json", summary)  # its config, version-stamped
  return summary
