"""Deep MPVIC on the evaluation tasks with the model of an exploration run, never retrained.

  python -m mpvic_jax.evaluate --model runs/explore --task all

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

import argparse
import csv
import dataclasses
import json
import math
import pathlib
import sys
import time

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

import jax
import numpy as np
from tqdm import tqdm

from mpvic_jax import cem, explore, mpc, render, sharding, tasks
from mpvic_jax._checks import require_nonnegative_int, require_positive_int
from mpvic_jax.checkpoint import CheckpointError
from mpvic_jax.compilation_cache import enable_compilation_cache

CHUNK_STEPS = 10  # env steps per jitted call (progress granularity)
VARIANTS = {"a": (("a_high", {"alpha_r": 0.1}), ("a_low", {"alpha_r": 0.01})),
            "b": (("b", {"alpha_r": 0.1}),), "c": (("c", {"alpha_r": 0.1}),),
            "d": (("d", {"alpha_r": 0.1}),), "e": (("e", {"alpha_r": 0.1}),)}
PUSH_AXES = {"c": (0, 1), "e": (0,)}  # the axes along which tasks c and e move their object
AXES = "xyz"
# The task planner's propagation and CEM sampler at the stiffness bounds (docs/tasks.md, "The
# ensemble mean for the tasks"): TS-inf's sampled aleatoric noise holds K up at rest and flattens
# the cost over high K; PETS's 'cap' slows K's rise from near K_min.
TASK_PROPAGATION = "mean"
TASK_BOUND_HANDLING = "truncate"


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
  """How the tasks are run (validated on construction).

  Attributes:
    trials: episodes per variant (the paper: 20 for task a).
    cem_preset: 'simulation' (the paper's, 200/40/0.1/10/5) or 'real_robot'.
    particles: TS-inf particles per sequence (the paper's PETS setting is 20); used with
      ``propagation='ts_inf'`` only.
    seed: the one seed of the evaluation.
    duration: episode length, s (``tasks.TaskConfig.duration``).
    bound_handling: the CEM sampler at the stiffness bounds (``cem.BOUND_HANDLING``): 'truncate'
      (the tasks' default, ``TASK_BOUND_HANDLING``) or PETS's 'cap'.
    propagation: ``mpc.PROPAGATIONS``: 'mean' (the tasks' default, ``TASK_PROPAGATION``: the
      ensemble's mean prediction, every member on every sequence) or 'ts_inf' (the paper's
      trajectory sampling with ``particles``). On the main job's model 'mean' with 'truncate'
      beat TS-inf with 'cap' on every task's return, with K at rest about half (docs/tasks.md).
  """
  trials: int = 20
  cem_preset: str = "simulation"
  particles: int = 5
  seed: int = 0
  duration: float = tasks.TaskConfig.duration
  bound_handling: str = TASK_BOUND_HANDLING
  propagation: str = TASK_PROPAGATION

  def __post_init__(self):
    require_positive_int("trials", self.trials)
    tasks.TaskConfig(duration=self.duration)  # validates it
    require_positive_int("particles", self.particles)
    explore.check_cem_preset(self.cem_preset)
    require_nonnegative_int("seed", self.seed)
    cem.check_bound_handling(self.bound_handling)
    mpc.check_propagation(self.propagation)

  @classmethod
  def default_for(cls, platform: str) -> "EvaluateConfig":
    """TS-inf's particles by platform (with ``propagation='ts_inf'``): CPU 5 (one per member),
    a few minutes on 2 cores; accelerators P = 20."""
    return cls() if platform == "cpu" else cls(particles=20)


def propagation_label(config: EvaluateConfig) -> str:
  """How the planner rolls out its model, for logs: 'ensemble mean' or 'TS-inf, P = 5'."""
  if config.propagation == "mean":
    return "ensemble mean"
  return f"TS-inf, P = {config.particles}"


def tracking_planner(ensemble, env_config, cem_preset: str, particles: int,
                     fixed: tuple[float | None, ...] | None = None,
                     bound_handling: str = TASK_BOUND_HANDLING,
                     propagation: str = TASK_PROPAGATION) -> mpc.MPVICPlanner:
  """The task planner: eq. (7) cost, ``propagation`` ('ts_inf' with ``particles``), the CEM
  preset over the env's stiffness bounds with the task's ``fixed`` axes and the sampler
  ``bound_handling`` (deep MPVIC's and PETS's)."""
  return mpc.MPVICPlanner(ensemble, mpc.tracking_cost, mpc.PlannerConfig(
      cem=explore.cem_config_for(cem_preset, env_config, fixed, bound_handling),
      particles=particles, propagation=propagation))


def make_planner(ensemble, task_env: tasks.TaskEnv, config: EvaluateConfig) -> mpc.MPVICPlanner:
  """The planner of ``config`` for one task (its robot's bounds and fixed axes)."""
  return tracking_planner(ensemble, task_env.robot.config, config.cem_preset, config.particles,
                          task_env.config.fixed_stiffness, config.bound_handling,
                          config.propagation)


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
      carry = tasks.mpvic_start(task_env, planner, config.trials, k)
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


def series(out: dict[str, np.ndarray], name: str) -> np.ndarray:
  """(steps, trials, 3) of ``dpos``, ``stiffness`` or ``force``."""
  return np.stack([out[f"{name}_{a}"] for a in AXES], axis=-1)


def summarise(out: dict[str, np.ndarray], task_config: tasks.TaskConfig) -> dict:
  """Returns, success measures and the numbers behind the paper's claims for one variant."""
  returns = out["reward"].sum(axis=0)
  dpos, stiffness, force = series(out, "dpos"), series(out, "stiffness"), series(out, "force")
  free = [i for i, v in enumerate(task_config.fixed_stiffness or (None,) * 3) if v is None]
  dt = task_config.env.env_dt
  # Row i holds the stiffness applied during step i and the force of step i + 1; pair each K
  # with the force it acted against (the previous row's).
  applied_force = np.concatenate([np.zeros_like(force[:1]), force[:-1]])
  resting = np.arange(len(dpos)) * dt < task_config.quiet_s - 1e-6
  summary = {
      "trials": int(returns.size), "steps": int(len(dpos)),
      "return_mean": float(returns.mean()), "return_std": float(returns.std()),
      "deviation_mean_m": float(np.linalg.norm(dpos, axis=-1).mean()),
      "deviation_max_m": float(np.linalg.norm(dpos, axis=-1).max()),
      # K statistics over the axes the controller chooses (task c holds K_z).
      "stiffness_at_rest_mean": (float(stiffness[resting][..., free].mean()) if resting.any()
                                 else None),
      "stiffness_under_force_mean": float(stiffness[~resting][..., free].mean()),
      "corr_stiffness_abs_force": _corr(stiffness[~resting][..., free],
                                        np.abs(applied_force[~resting][..., free])),
      "corr_stiffness_abs_deviation": _corr(stiffness[1:, :, free], np.abs(dpos[:-1, :, free])),
      "diverged": int(out["diverged"].sum()),
      "nonfinite_costs": int(out["nonfinite_costs"].sum()),
  }
  if summary["stiffness_at_rest_mean"] is not None:
    summary["check_compliant_at_rest"] = bool(
        summary["stiffness_at_rest_mean"] < summary["stiffness_under_force_mean"])
  summary["check_stiffness_rises_with_force"] = bool(summary["corr_stiffness_abs_force"] > 0)
  if task_config.task in tasks.DROPPED_BODIES:  # K_z around each drop, where the arm ends up
    t = np.arange(1, len(dpos) + 1) * dt  # row i ends at t = (i + 1) dt
    drops = task_config.drop_interval * np.arange(1, 5)
    drops = drops[drops < t[-1]]
    before = [stiffness[(t > d - 0.5) & (t <= d), :, 2].mean() for d in drops]
    after = [stiffness[(t > d) & (t <= d + 1.0), :, 2].max(axis=0).mean() for d in drops]
    summary["stiffness_z_before_drops"] = [float(v) for v in before]
    summary["stiffness_z_peak_after_drops"] = [float(v) for v in after]
    summary["final_deviation_m"] = float(np.linalg.norm(dpos[-5:], axis=-1).mean())
    summary["check_stiffness_z_rises_at_each_drop"] = bool(all(a > b for a, b in
                                                               zip(after, before)))
  if task_config.task in PUSH_AXES:
    summary.update(_push_summary(out, task_config, stiffness))
  return summary


def _push_summary(out: dict[str, np.ndarray], task_config: tasks.TaskConfig,
                  stiffness: np.ndarray) -> dict:
  """Tasks c and e: the success measure at the end, and K along the push axes while the target
  moves (the first half of the path, where static friction must be overcome) vs after it
  arrived (the last second)."""
  dt, c = task_config.env.env_dt, task_config
  t = np.arange(stiffness.shape[0]) * dt  # row i applies its K from t = i dt
  push = stiffness[..., list(PUSH_AXES[c.task])]  # (steps, trials, axes)
  early = (t >= c.rest_s - 1e-6) & (t < c.rest_s + max(c.target_ramp_s, dt) / 2)
  final = t >= t[-1] - 1.0 + 1e-6
  k_max = c.env.stiffness_max
  result = {"stiffness_push_early_mean": float(push[early].mean()),
            "stiffness_push_peak_mean": float(push[early].max(axis=0).mean()),
            "stiffness_push_final_mean": float(push[final].mean()),
            "stiffness_bound": k_max}
  result["check_stiffness_falls_near_target"] = bool(
      result["stiffness_push_final_mean"] < result["stiffness_push_peak_mean"])
  if c.task == "c":
    error = out["object_error"][-1]  # (trials,) m
    result.update(object_error_mean_m=float(error.mean()), object_error_std_m=float(error.std()),
                  object_error_max_m=float(error.max()),
                  check_object_within_1cm=bool(error.mean() < 0.01))
  else:
    opening = out["drawer_opening"][-1]
    result.update(drawer_opening_mean_m=float(opening.mean()),
                  drawer_opening_std_m=float(opening.std()),
                  check_drawer_opens_15cm=bool(np.all(np.abs(opening - 0.15) <= 0.01)))
  return result


def _corr(a: np.ndarray, b: np.ndarray) -> float:
  a, b = a.reshape(-1), b.reshape(-1)
  if a.std() == 0 or b.std() == 0:
    return 0.0
  return float(np.corrcoef(a, b)[0, 1])


def write_csv(out: dict[str, np.ndarray], dt: float, path: pathlib.Path) -> None:
  columns = [f"{n}_{a}" for n in ("dpos", "stiffness", "force") for a in AXES] + ["reward"]
  columns += [c for c in ("object_error", "drawer_opening") if c in out]
  steps, trials = out["reward"].shape
  with open(path, "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(["trial", "t", *columns])
    for trial in range(trials):
      for i in range(steps):
        writer.writerow([trial, f"{(i + 1) * dt:.3f}",
                         *(f"{float(out[c][i, trial]):.6g}" for c in columns)])


def plot_variant(out: dict[str, np.ndarray], dt: float, title: str, path: pathlib.Path,
                 moving_target: bool = False) -> None:
  """Fig. 6 style: rows Δpos (cm), K (N/m), f_ext (N); columns x, y, z; mean ± std. Δpos is the
  deviation from the target, or with ``moving_target`` (tasks c, e) the TCP position relative to
  home with the target dashed."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  t = (np.arange(out["reward"].shape[0]) + 1) * dt
  rows = (("dpos", 100.0, "Δpos (cm)"), ("stiffness", 1.0, "K (N/m)"), ("force", 1.0, "f_ext (N)"))
  fig, axes = plt.subplots(3, 3, figsize=(11, 7), sharex=True)
  for r, (name, scale, label) in enumerate(rows):
    values = series(out, name) * scale
    if name == "dpos" and moving_target:
      values = out["obs"][..., :3] * scale
    for c, axis in enumerate(AXES):
      mean, std = values[..., c].mean(axis=1), values[..., c].std(axis=1)
      ax = axes[r, c]
      ax.plot(t, mean, lw=1.5)
      ax.fill_between(t, mean - std, mean + std, alpha=0.3)
      if name == "dpos" and moving_target:
        ax.plot(t, out["obs"][:, 0, 9 + c] * scale, "k--", lw=1, label="target")
      ax.grid(alpha=0.3)
      if r == 0:
        ax.set_title(axis)
      if c == 0:
        ax.set_ylabel(label)
      if r == 2:
        ax.set_xlabel("t (s)")
  fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def evaluate(model_dir: pathlib.Path, task_names: list[str], config: EvaluateConfig,
             out_dir: pathlib.Path, devices: int = 1) -> dict:
  """Runs every variant of ``task_names`` with the model of ``model_dir`` (loaded once; see
  ``explore.load_model`` for the errors of a bad directory); returns the summary. ``devices``:
  split the trials over this many JAX devices (0 = all; ``config.trials`` must divide evenly),
  the same numbers as one device's up to float rounding."""
  device_list = sharding.resolve_devices(devices, config.trials, "trials")
  ensemble, model_state, meta = explore.load_model(model_dir)
  model_state = sharding.replicate(model_state, device_list)
  env_config = dataclasses.replace(meta["env_config"], num_envs=1, backend="auto")
  # A bad particle count fails here, before compiling.
  tracking_planner(ensemble, env_config, config.cem_preset, config.particles,
                   propagation=config.propagation)
  out_dir.mkdir(parents=True, exist_ok=True)
  summary = {"model": str(model_dir), "config": dataclasses.asdict(config),
             "jax_backend": jax.default_backend(), "devices": len(device_list), "variants": {}}
  key = jax.random.PRNGKey(config.seed)
  programs = {}
  for task in task_names:
    # The variants of a task differ only in cost weights, traced: one env and one compile
    task_env = tasks.TaskEnv(tasks.TaskConfig(task=task, env=env_config,
                                              duration=config.duration))
    for name, overrides in VARIANTS[task]:
      task_config = dataclasses.replace(task_env.config, **overrides)
      print(f"{name}: {config.trials} trials x {task_config.steps} steps "
            f"({config.cem_preset} CEM, {propagation_label(config)}) ...", flush=True)
      out, timing = run_variant(ensemble, model_state, task_env, config,
                                jax.random.fold_in(key, len(summary["variants"])), name,
                                cost_params=sharding.replicate(task_config.cost_params(),
                                                               device_list),
                                programs=programs, devices=device_list)
      result = {**summarise(out, task_config), **timing, "alpha_r": task_config.alpha_r}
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
      summary["variants"][name] = result
      if not sharding.is_primary():  # several hosts: process 0 writes the files
        continue
      dt = task_config.env.env_dt
      write_csv(out, dt, out_dir / f"{name}.csv")
      plot_variant(out, dt, f"task {name} (α_R = {task_config.alpha_r}), "
                   f"{config.trials} trials, mean ± std", out_dir / f"{name}.png",
                   moving_target=task in tasks.GOALS)
      robot = task_env.robot
      home = np.asarray(robot.home_qpos)[None]
      render.write_mp4_or_warn(robot.mj_model, np.concatenate([home, out["qpos"][:, 0]]),
                               out_dir / f"{name}.mp4")
  if "a_high" in summary["variants"] and "a_low" in summary["variants"]:
    summary["check_high_compliance_deviates_more"] = bool(
        summary["variants"]["a_high"]["deviation_mean_m"]
        > summary["variants"]["a_low"]["deviation_mean_m"])
  if sharding.is_primary():
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
  return summary


def parse_args(argv):
  defaults = EvaluateConfig.default_for(jax.default_backend())
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.evaluate",
                              description=__doc__.split("\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--model", required=True, help="run directory of `python -m mpvic_jax.explore`")
  p.add_argument("--task", default="all", choices=[*tasks.TASKS, "all"], help="task to run")
  p.add_argument("--trials", type=int, default=defaults.trials, help="episodes per variant")
  p.add_argument("--cem-preset", default=defaults.cem_preset, choices=list(explore.CEM_PRESETS),
                 help="planner's CEM settings")
  p.add_argument("--particles", type=int, default=defaults.particles,
                 help="TS-inf particles per sequence, with --propagation ts_inf (default by "
                      "backend: CPU 5, else 20)")
  p.add_argument("--propagation", default=defaults.propagation, choices=list(mpc.PROPAGATIONS),
                 help="the planner's model rollouts: the ensemble's mean, or TS-inf (the paper's)")
  p.add_argument("--seed", type=int, default=defaults.seed, help="the one seed of the evaluation")
  p.add_argument("--duration", type=float, default=defaults.duration, help="episode length, s")
  p.add_argument("--bound-handling", default=defaults.bound_handling,
                 help=f"CEM sampler at the stiffness bounds, one of {cem.BOUND_HANDLING}")
  p.add_argument("--devices", default="1",
                 help="devices to split the trials over: a count or 'all' (JAX devices of this "
                      "host, or of every host with --distributed; --trials must divide evenly)")
  p.add_argument("--distributed", action="store_true",
                 help="one process of a multi-host run (jax.distributed), as for "
                      "`python -m mpvic_jax.explore --distributed`")
  p.add_argument("--out", default=None, help="output directory (default: MODEL/eval)")
  return p.parse_args(argv)


def main(argv=None) -> int:
  args = sharding.parse_cli_args(parse_args, argv)
  enable_compilation_cache()
  try:
    config = EvaluateConfig(trials=args.trials, cem_preset=args.cem_preset,
                            particles=args.particles, seed=args.seed, duration=args.duration,
                            bound_handling=args.bound_handling,
                            propagation=args.propagation)
    devices = sharding.parse_devices(args.devices)
    sharding.resolve_devices(devices, config.trials, "trials")
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  model_dir = pathlib.Path(args.model)
  out_dir = pathlib.Path(args.out) if args.out else model_dir / "eval"
  task_names = list(tasks.TASKS) if args.task == "all" else [args.task]
  try:
    summary = evaluate(model_dir, task_names, config, out_dir, devices)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  print(json.dumps(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())
