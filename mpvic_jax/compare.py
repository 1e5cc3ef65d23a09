"""Deep MPVIC against SAC and PETS trained on task a, on tasks a and b (the paper's Fig. 8 idea).

  python -m mpvic_jax.compare --model runs/explore --out runs/compare

Deep MPVIC plans with the exploration run's generalised model (never trained on a task). SAC
(brax's own) and PETS (the same PE model and CEM, learnt from task a's episodes with task a's
cost) are trained on task a only, then all three run the identical trials (same reset keys) of
task a (α_R = 0.1) and task b: the transfer test. Writes into ``--out``: ``compare.json`` (every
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
TASK_NAMES = ("a", "b")


@dataclasses.dataclass(frozen=True)
class CompareConfig:
  """What the comparison runs (validated on construction).

  Attributes:
    trials: evaluation episodes per method and task.
    duration: episode length, s.
    sac_steps: SAC training env steps on task a (the paper: 500 000).
    sac_envs: SAC's parallel training envs.
    pets_iterations, pets_trials: PETS rounds on task a and episodes per round.
    evaluate: the planner settings of MPVIC and PETS (``evaluate.EvaluateConfig``).
    seed: the one seed.
  """
  trials: int = 10
  duration: float = 10.0
  sac_steps: int = 20_000
  sac_envs: int = 16
  pets_iterations: int = 3
  pets_trials: int = 10
  evaluate: evaluate.EvaluateConfig = evaluate.EvaluateConfig()
  seed: int = 0

  def __post_init__(self):
    for name in ("trials", "sac_steps", "sac_envs", "pets_iterations", "pets_trials"):
      require_positive_int(name, getattr(self, name))
    tasks.TaskConfig(duration=self.duration)  # validates it


def compare(model_dir: pathlib.Path, config: CompareConfig, out_dir: pathlib.Path,
            progress: bool = True) -> dict:
  """Trains the baselines on task a, runs all methods on tasks a and b; returns the results."""
  ensemble, model_state, meta = explore.load_model(model_dir)
  env_config = dataclasses.replace(meta["env_config"], num_envs=1, backend="auto")
  task_configs = {t: tasks.TaskConfig(task=t, duration=config.duration, env=env_config)
                  for t in TASK_NAMES}
  log = print if progress else (lambda *a, **k: None)
  timings = {}

  start = time.perf_counter()
  sac_config = baselines.SACConfig(
      num_timesteps=config.sac_steps, num_envs=config.sac_envs,
      batch_size=min(256, config.sac_envs * task_configs["a"].steps),
      min_replay_size=min(1_000, config.sac_steps // 2), max_replay_size=max(config.sac_steps, 1),
      num_evals=5, num_eval_envs=4, seed=config.seed)
  policy, _, _ = baselines.train_sac(task_configs["a"], sac_config, lambda step, m: log(
      f"SAC step {step}: eval return {float(m.get('eval/episode_reward', np.nan)):.3f}",
      flush=True))
  timings["sac_train_s"] = time.perf_counter() - start

  start = time.perf_counter()
  pets_config = baselines.PETSConfig(
      iterations=config.pets_iterations, trials=config.pets_trials,
      ensemble=ensemble.config, cem_preset=config.evaluate.cem_preset,
      particles=config.evaluate.particles, seed=config.seed)
  _, pets_model, pets_planner, pets_history = baselines.train_pets(
      task_configs["a"], pets_config, lambda row: log(f"PETS {row}", flush=True))
  timings["pets_train_s"] = time.perf_counter() - start

  key = jax.random.PRNGKey(config.seed)
  returns = {}
  for task, task_config in task_configs.items():
    task_env = tasks.TaskEnv(task_config)
    planner = evaluate.make_planner(ensemble, task_env.robot.config, config.evaluate)
    params = task_config.cost_params()
    k = jax.random.fold_in(key, TASK_NAMES.index(task))
    runs = {
        "MPVIC": lambda: tasks.run_mpvic(task_env, planner, model_state, params, config.trials, k),
        "SAC": lambda: baselines.run_policy(task_env, policy, config.trials, k),
        "PETS": lambda: tasks.run_mpvic(task_env, pets_planner, pets_model, params,
                                        config.trials, k)}
    for method, run in runs.items():
      start = time.perf_counter()
      out = jax.tree.map(np.asarray, jax.jit(run)())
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
  (out_dir / "compare.md").write_text(_table(returns, result["relative_to_mpvic"]))
  _plot(returns, out_dir / "compare.png")
  return result


def _table(returns, relative) -> str:
  lines = ["| method (trained on) | task a return | task b return | relative a | relative b |",
           "|---|---:|---:|---:|---:|"]
  for method in METHODS:
    trained = "no task" if method == "MPVIC" else "task a"
    cells = [f"{returns[(method, t)].mean():.3f} ± {returns[(method, t)].std():.3f}"
             for t in TASK_NAMES]
    rel = [f"{relative[f'{method}/{t}']:.2f}" for t in TASK_NAMES]
    lines.append(f"| {method} ({trained}) | {' | '.join(cells)} | {' | '.join(rel)} |")
  return "\n".join(lines) + "\n"


def _plot(returns, path: pathlib.Path) -> None:
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  fig, ax = plt.subplots(figsize=(6, 3.5))
  width = 0.25
  for i, method in enumerate(METHODS):
    means = [returns[(method, t)].mean() for t in TASK_NAMES]
    stds = [returns[(method, t)].std() for t in TASK_NAMES]
    ax.bar(np.arange(len(TASK_NAMES)) + (i - 1) * width, means, width, yerr=stds, label=method)
  ax.set_xticks(range(len(TASK_NAMES)), [f"task {t}" for t in TASK_NAMES])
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
  p.add_argument("--trials", type=int, default=defaults.trials, help="episodes per method and task")
  p.add_argument("--duration", type=float, default=defaults.duration, help="episode length, s")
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
  p.add_argument("--seed", type=int, default=defaults.seed, help="the one seed")
  p.add_argument("--out", default="runs/compare", help="output directory")
  args = p.parse_args(sys.argv[1:] if argv is None else argv)
  try:
    config = CompareConfig(
        trials=args.trials, duration=args.duration, sac_steps=args.sac_steps,
        sac_envs=args.sac_envs, pets_iterations=args.pets_iterations,
        pets_trials=args.pets_trials, seed=args.seed,
        evaluate=evaluate.EvaluateConfig(cem_preset=args.cem_preset, particles=args.particles,
                                         duration=args.duration, seed=args.seed))
    result = compare(pathlib.Path(args.model), config, pathlib.Path(args.out))
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  print((pathlib.Path(args.out) / "compare.md").read_text())
  print(json.dumps({"relative_to_mpvic": result["relative_to_mpvic"]}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
