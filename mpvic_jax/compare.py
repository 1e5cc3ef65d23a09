"""Deep MPVIC against SAC and PETS trained on task a, on tasks a, b, ... (the paper's Fig. 8 idea).

  python -m mpvic_jax.compare --model runs/explore --out runs/compare [--tasks a b c d e]

Deep MPVIC plans with the exploration run's generalised model (never trained on a task). SAC
(brax's own) and PETS (the same PE model and CEM, learnt from task a's episodes with task a's
cost) are trained on task a only, then all three run the identical trials (same reset keys) of
task a (α_R = 0.1) and the other tasks asked (default b): the transfer test. Writes into ``--out``: ``compare.json`` (every
return, the training histories), ``compare.md`` (a table of mean ± std returns and each method's
return relative to deep MPVIC's: |R_MPVIC| / |R|, 1 = as good, < 1 worse) and ``compare.png`` (bars).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

import jax
import numpy as np

from mpvic_jax import baselines, evaluate, explore, tasks
from mpvic_jax._checks import require_positive_int
from mpvic_jax.checkpoint import CheckpointError

METHODS = ("MPVIC", "SAC", "PETS")
TASK_NAMES = ("a", "b")  # the default tasks


@dataclasses.dataclass(frozen=True)
class CompareConfig:
  """What the comparison runs (validated on construction).

  Attributes:
    tasks: the tasks every method runs on (``tasks.TASKS``; the baselines train on a).
    sac_steps: SAC training env steps on task a (the paper: 500 000).
    sac_envs: SAC's parallel training envs.
    pets_iterations, pets_trials: PETS rounds on task a and episodes per round.
    evaluate: the evaluation episodes (trials per method and task, duration, the one seed) and
      the planner settings of MPVIC and PETS (``evaluate.EvaluateConfig``).
  """
  tasks: tuple[str, ...] = TASK_NAMES
  sac_steps: int = 20_000
  sac_envs: int = 16
  pets_iterations: int = 3
  pets_trials: int = 10
  evaluate: evaluate.EvaluateConfig = evaluate.EvaluateConfig(trials=10)

  def __post_init__(self):
    for name in ("sac_steps", "sac_envs", "pets_iterations", "pets_trials"):
      require_positive_int(name, getattr(self, name))
    if (not self.tasks or len(set(self.tasks)) != len(self.tasks)
        or any(t not in tasks.TASKS for t in self.tasks)):
      raise ValueError(f"tasks={self.tasks} must be distinct names from {tasks.TASKS}")


def compare(model_dir: pathlib.Path, config: CompareConfig, out_dir: pathlib.Path,
            progress: bool = True) -> dict:
  """Trains the baselines on task a, runs all methods on ``config.tasks``; returns the results."""
  ensemble, model_state, meta = explore.load_model(model_dir)
  env_config = dataclasses.replace(meta["env_config"], num_envs=1, backend="auto")
  ev = config.evaluate
  task_configs = {t: tasks.TaskConfig(task=t, duration=ev.duration, env=env_config)
                  for t in dict.fromkeys(("a",) + config.tasks)}
  log = print if progress else (lambda *a, **k: None)
  timings = {}

  start = time.perf_counter()
  sac_config = baselines.SACConfig(
      num_timesteps=config.sac_steps, num_envs=config.sac_envs,
      batch_size=min(256, config.sac_envs * task_configs["a"].steps),
      min_replay_size=min(1_000, config.sac_steps // 2), max_replay_size=max(config.sac_steps, 1),
      num_evals=5, num_eval_envs=4, seed=ev.seed)
  policy, _, _ = baselines.train_sac(task_configs["a"], sac_config, lambda step, m: log(
      f"SAC step {step}: eval return {float(m.get('eval/episode_reward', np.nan)):.3f}",
      flush=True))
  timings["sac_train_s"] = time.perf_counter() - start

  start = time.perf_counter()
  pets_config = baselines.PETSConfig(
      iterations=config.pets_iterations, trials=config.pets_trials,
      ensemble=ensemble.config, cem_preset=ev.cem_preset, particles=ev.particles, seed=ev.seed)
  pets_ensemble, pets_model, _, pets_history = baselines.train_pets(
      task_configs["a"], pets_config, lambda row: log(f"PETS {row}", flush=True))
  timings["pets_train_s"] = time.perf_counter() - start

  key = jax.random.PRNGKey(ev.seed)
  returns = {}
  for index, task in enumerate(config.tasks):
    task_env = tasks.TaskEnv(task_configs[task])
    k = jax.random.fold_in(key, index)
    runs = {  # the same trials (reset keys) for every method
        "MPVIC": lambda: evaluate.run_variant(ensemble, model_state, task_env, ev, k,
                                              f"MPVIC {task}", progress)[0],
        "SAC": lambda: jax.jit(lambda: baselines.run_policy(task_env, policy, ev.trials, k))(),
        "PETS": lambda: evaluate.run_variant(pets_ensemble, pets_model, task_env, ev, k,
                                             f"PETS {task}", progress)[0]}
    for method, run in runs.items():
      start = time.perf_counter()
      out = jax.tree.map(np.asarray, run())
      returns[(method, task)] = out["reward"].sum(axis=0)
      timings[f"{method}_{task}_s"] = time.perf_counter() - start
      log(f"{method} on task {task}: return {returns[(method, task)].mean():.3f} ± "
          f"{returns[(method, task)].std():.3f} ({timings[f'{method}_{task}_s']:.0f} s)",
          flush=True)

  result = {"model": str(model_dir), "config": dataclasses.asdict(config),
            "returns": {f"{m}/{t}": r.tolist() for (m, t), r in returns.items()},
            "pets_history": pets_history, "timings_s": timings,
            "relative_to_mpvic": {f"{m}/{t}": float(abs(returns[("MPVIC", t)].mean())
                                                    / abs(returns[(m, t)].mean()))
                                  for (m, t) in returns}}
  out_dir.mkdir(parents=True, exist_ok=True)
  (out_dir / "compare.json").write_text(json.dumps(result, indent=2))
  (out_dir / "compare.md").write_text(_table(returns, result["relative_to_mpvic"], config.tasks))
  _plot(returns, config.tasks, out_dir / "compare.png")
  return result


def _table(returns, relative, task_names) -> str:
  lines = ["| method (trained on) | " + " | ".join(f"task {t} return" for t in task_names)
           + " | " + " | ".join(f"relative {t}" for t in task_names) + " |",
           "|---|" + "---:|" * (2 * len(task_names))]
  for method in METHODS:
    trained = "no task" if method == "MPVIC" else "task a"
    cells = [f"{returns[(method, t)].mean():.3f} ± {returns[(method, t)].std():.3f}"
             for t in task_names]
    rel = [f"{relative[f'{method}/{t}']:.2f}" for t in task_names]
    lines.append(f"| {method} ({trained}) | {' | '.join(cells)} | {' | '.join(rel)} |")
  return "\n".join(lines) + "\n"


def _plot(returns, task_names, path: pathlib.Path) -> None:
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  fig, ax = plt.subplots(figsize=(6, 3.5))
  width = 0.25
  for i, method in enumerate(METHODS):
    means = [returns[(method, t)].mean() for t in task_names]
    stds = [returns[(method, t)].std() for t in task_names]
    ax.bar(np.arange(len(task_names)) + (i - 1) * width, means, width, yerr=stds, label=method)
  ax.set_xticks(range(len(task_names)), [f"task {t}" for t in task_names])
  ax.set_ylabel("episode return (−eq. 7 cost)")
  ax.set_title("trained on task a (SAC, PETS) vs one generalised model (MPVIC)")
  ax.legend()
  ax.grid(alpha=0.3, axis="y")
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def main(argv=None) -> int:
  defaults = CompareConfig()
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.compare", description=__doc__.split("\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--model", required=True, help="run directory of `python -m mpvic_jax.explore`")
  p.add_argument("--tasks", nargs="+", default=list(defaults.tasks), choices=list(tasks.TASKS),
                 help="tasks every method runs on")
  p.add_argument("--trials", type=int, default=defaults.evaluate.trials,
                 help="episodes per method and task")
  p.add_argument("--duration", type=float, default=defaults.evaluate.duration,
                 help="episode length, s")
  p.add_argument("--sac-steps", type=int, default=defaults.sac_steps, help="SAC env steps on task a")
  p.add_argument("--sac-envs", type=int, default=defaults.sac_envs, help="SAC parallel envs")
  p.add_argument("--pets-iterations", type=int, default=defaults.pets_iterations,
                 help="PETS rounds on task a")
  p.add_argument("--pets-trials", type=int, default=defaults.pets_trials,
                 help="PETS episodes per round")
  p.add_argument("--cem-preset", default=defaults.evaluate.cem_preset,
                 choices=list(explore.CEM_PRESETS), help="MPVIC's and PETS's CEM settings")
  p.add_argument("--particles", type=int, default=defaults.evaluate.particles,
                 help="TS-inf particles")
  p.add_argument("--seed", type=int, default=defaults.evaluate.seed, help="the one seed")
  p.add_argument("--out", default="runs/compare", help="output directory")
  args = p.parse_args(sys.argv[1:] if argv is None else argv)
  try:
    config = CompareConfig(
        tasks=tuple(args.tasks), sac_steps=args.sac_steps, sac_envs=args.sac_envs,
        pets_iterations=args.pets_iterations, pets_trials=args.pets_trials,
        evaluate=evaluate.EvaluateConfig(trials=args.trials, cem_preset=args.cem_preset,
                                         particles=args.particles, duration=args.duration,
                                         seed=args.seed))
    result = compare(pathlib.Path(args.model), config, pathlib.Path(args.out))
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  print((pathlib.Path(args.out) / "compare.md").read_text())
  print(json.dumps({"relative_to_mpvic": result["relative_to_mpvic"]}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
