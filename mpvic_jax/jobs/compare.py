"""Deep MPVIC against SAC and PETS trained on task a, on tasks a, b, ... (the paper's Fig. 8 idea).

(``python -m mpvic_jax.compare`` is its command line.)

Deep MPVIC plans with the exploration run's generalised model (never trained on a task). SAC
(brax's own) and PETS (the same PE model and CEM, learnt from task a's episodes with task a's
cost) are trained on task a only, then all three run the identical trials (same reset keys) of
task a (α_R = 0.1) and the other tasks asked (default b, c): the transfer test. With ``--table2``
SAC and PETS are also trained on each other task asked, and the training samples each needs to
reach deep MPVIC's mean return there are reported (the paper's Table 2; MPVIC's are the
exploration run's, the same for every task). Writes into ``--out``: ``compare.json`` (every
return, the training curves), ``compare.md`` (a table of mean ± std returns and each method's
return relative to deep MPVIC's: |R_MPVIC| / |R|, 1 = as good, < 1 worse; and the Table 2
analogue) and ``compare.png`` (bars).

Resume: ``--out`` also keeps ``settings.json``, ``progress.json`` (every evaluation's returns as
it finishes) and ``training/<task>/`` (SAC: brax's policy checkpoints and ``sac_done.json`` once
a training finished; PETS: a checkpoint per round). ``--resume`` continues a killed comparison
with the same settings: finished evaluations and trainings are reloaded, PETS continues after its
last complete round, and a SAC training that was cut short restarts (brax's checkpoints hold only
the policy, not the Q networks or the replay buffer), so the numbers equal an uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import time

import jax
import numpy as np

from mpvic_jax import baselines, tasks
from mpvic_jax._checks import require_positive_int
from mpvic_jax.data import rundir
from mpvic_jax.jobs import plots
from mpvic_jax.jobs.evaluate import EvaluateConfig, run_variant

METHODS = ("MPVIC", "SAC", "PETS")
TASK_NAMES = ("a", "b", "c")  # the default tasks: the paper trains on a and transfers to b and c


@dataclasses.dataclass(frozen=True)
class CompareConfig:
  """What the comparison runs (validated on construction).

  Attributes:
    tasks: the tasks every method runs on (``tasks.SPECS``; the baselines train on a).
    sac_steps: SAC training env steps on task a (the paper: 500 000).
    sac_envs: SAC's parallel training envs.
    sac_updates_per_step: SAC's gradient updates per training step of all ``sac_envs`` envs
      (brax's ``grad_updates_per_step``; updates per sample = this / sac_envs).
    sac_evals: SAC's evaluations during training (the points of its learning curve).
    pets_iterations, pets_trials: PETS rounds on task a and episodes per round.
    evaluate: the evaluation episodes (trials per method and task, duration, the one seed) and
      the planner settings of MPVIC and PETS (``EvaluateConfig``).
    table2: also train SAC and PETS on every task of ``tasks`` and report the samples each needs
      to match deep MPVIC's return there.
  """
  tasks: tuple[str, ...] = TASK_NAMES
  sac_steps: int = 20_000
  sac_envs: int = 16
  sac_updates_per_step: int = 1
  sac_evals: int = 5
  pets_iterations: int = 3
  pets_trials: int = 10
  evaluate: EvaluateConfig = EvaluateConfig(trials=10)
  table2: bool = False

  def __post_init__(self):
    for name in ("sac_steps", "sac_envs", "sac_updates_per_step", "sac_evals", "pets_iterations",
                 "pets_trials"):
      require_positive_int(name, getattr(self, name))
    if (not self.tasks or len(set(self.tasks)) != len(self.tasks)
        or any(t not in tasks.SPECS for t in self.tasks)):
      raise ValueError(f"tasks={self.tasks} must be distinct names from {tuple(tasks.SPECS)}")


def compare(model_dir: pathlib.Path, config: CompareConfig, out_dir: pathlib.Path,
            progress: bool = True, resume: bool = False) -> dict:
  """Trains the baselines on task a, runs all methods on ``config.tasks``; returns the results.

  ``resume``: continue the comparison in ``out_dir`` (see the module doc). Raises ``ValueError``
  if ``out_dir`` holds a comparison and ``resume`` is off, or one with other settings."""
  ensemble, model_state, meta = rundir.load_model(model_dir)
  done = prepare_out(out_dir, {"model": str(model_dir), "config": dataclasses.asdict(config)},
                      resume)
  env_config = meta["env_config"].with_backend("auto", num_envs=1)
  ev = config.evaluate
  task_configs = {t: tasks.TaskConfig(task=t, duration=ev.duration, env=env_config)
                  for t in dict.fromkeys(("a",) + config.tasks)}
  log = print if progress else (lambda *a, **k: None)
  timings = done["timings_s"]
  trained = {"a": _train_baselines(task_configs["a"], config, ensemble, timings, log,
                                   out_dir / "training" / "a")}
  policy = trained["a"]["sac_policy"]
  pets_ensemble, pets_model = trained["a"]["pets_ensemble"], trained["a"]["pets_model"]

  key = jax.random.PRNGKey(ev.seed)
  returns = {}
  for index, task in enumerate(config.tasks):
    task_env = tasks.make(task_configs[task])
    k = jax.random.fold_in(key, index)
    runs = {  # the same trials (reset keys) for every method
        "MPVIC": lambda: run_variant(ensemble, model_state, task_env, ev, k,
                                              f"MPVIC {task}", progress)[0],
        "SAC": lambda: jax.jit(lambda: tasks.run_policy(task_env, policy, ev.trials, k))(),
        "PETS": lambda: run_variant(pets_ensemble, pets_model, task_env, ev, k,
                                             f"PETS {task}", progress)[0]}
    for method, run in runs.items():
      if f"{method}/{task}" in done["returns"]:
        returns[(method, task)] = np.asarray(done["returns"][f"{method}/{task}"])
        log(f"{method} on task {task}: evaluated before, return "
            f"{returns[(method, task)].mean():.3f}", flush=True)
        continue
      start = time.perf_counter()
      out = jax.tree.map(np.asarray, run())
      returns[(method, task)] = out["reward"].sum(axis=0)
      timings[f"{method}_{task}_s"] = time.perf_counter() - start
      done["returns"][f"{method}/{task}"] = returns[(method, task)].tolist()
      rundir.write_json(out_dir / "progress.json", done)
      log(f"{method} on task {task}: return {returns[(method, task)].mean():.3f} ± "
          f"{returns[(method, task)].std():.3f} ({timings[f'{method}_{task}_s']:.0f} s)",
          flush=True)

  table2 = None
  if config.table2:
    explored = meta["explore"]
    mpvic_samples = explored["env"]["num_envs"] * (explored["initial_steps"]
                                            + explored["rounds"] * explored["round_steps"])
    table2 = {}
    for task in config.tasks:
      if task not in trained:
        trained[task] = _train_baselines(task_configs[task], config, ensemble, timings, log,
                                         out_dir / "training" / task)
      goal = float(returns[("MPVIC", task)].mean())
      table2[task] = {"mpvic_return": goal, "MPVIC": mpvic_samples,
                      "SAC": samples_to_match(trained[task]["sac_curve"], goal),
                      "PETS": samples_to_match(trained[task]["pets_curve"], goal),
                      "sac_curve": trained[task]["sac_curve"],
                      "pets_curve": trained[task]["pets_curve"]}
      log(f"table 2, task {task}: samples to reach MPVIC's {goal:.3f}: SAC "
          f"{table2[task]['SAC']}, PETS {table2[task]['PETS']}", flush=True)

  result = {"model": str(model_dir), "config": dataclasses.asdict(config),
            "returns": {f"{m}/{t}": r.tolist() for (m, t), r in returns.items()},
            "pets_history": trained["a"]["pets_history"],
            "sac_curve": trained["a"]["sac_curve"], "table2": table2, "timings_s": timings,
            "relative_to_mpvic": {f"{m}/{t}": float(abs(returns[("MPVIC", t)].mean())
                                                    / abs(returns[(m, t)].mean()))
                                  for (m, t) in returns}}
  rundir.write_json(out_dir / "compare.json", result)
  sac_rates = ", ".join(f"task {t} {timings[f'sac_steps_per_s_{t}']:,.0f}" for t in trained
                        if timings.get(f"sac_steps_per_s_{t}"))
  (out_dir / "compare.md").write_text(
      _table(returns, result["relative_to_mpvic"], config.tasks)
      + ("" if table2 is None else "\n" + _table2(table2))
      + f"\nSAC training throughput ({jax.devices()[0].device_kind}, {config.sac_envs} envs, "
        f"env steps/s, compile excluded): {sac_rates or 'not measured'}\n")
  plots.plot_returns(returns, METHODS, config.tasks, out_dir / "compare.png")
  return result


def prepare_out(out_dir: pathlib.Path, settings: dict, resume: bool) -> dict:
  """Creates ``out_dir`` for a new comparison, or checks a resumed one's settings; returns what
  was done before: {"returns": {"METHOD/task": [...]}, "timings_s": {...}}."""
  if rundir.check_out(out_dir, "compare", settings, resume, rundir.SETTINGS_FILE):
    progress = out_dir / "progress.json"
    return json.loads(progress.read_text()) if progress.exists() else {"returns": {},
                                                                        "timings_s": {}}
  rundir.write_settings(out_dir / rundir.SETTINGS_FILE, settings)
  return {"returns": {}, "timings_s": {}}


def _train_baselines(task_config: tasks.TaskConfig, config: CompareConfig, ensemble,
                     timings: dict, log, directory: pathlib.Path) -> dict:
  """SAC and PETS trained on one task: the SAC policy, PETS's ensemble and model, and each
  one's learning curve as [(training samples, mean episode return)]: SAC's at its evaluations,
  PETS's per round (the return of round i's episodes, planned with the model fitted on the
  transitions of the rounds before; round 0, random stiffness, is left out). Checkpoints go to
  ``directory``; what finished there before is reloaded (see the module doc)."""
  ev, task = config.evaluate, task_config.task
  sac_dir, sac_done = directory / "sac", directory / "sac_done.json"
  start = time.perf_counter()
  sac_config = baselines.SACConfig(
      num_timesteps=config.sac_steps, num_envs=config.sac_envs,
      batch_size=min(256, config.sac_envs * task_config.steps),
      min_replay_size=min(1_000, config.sac_steps // 2), max_replay_size=max(config.sac_steps, 1),
      grad_updates_per_step=config.sac_updates_per_step, num_evals=config.sac_evals,
      num_eval_envs=4, seed=ev.seed)
  sac_curve, sac_sps = [], []

  def sac_progress(step, metrics):
    value = float(metrics.get("eval/episode_reward", np.nan))
    sac_curve.append((int(step), value))
    if "training/sps" in metrics:  # brax's env steps/s over the training epoch before this eval
      sac_sps.append(float(metrics["training/sps"]))
    log(f"SAC on {task}, step {step}: eval return {value:.3f}", flush=True)

  if sac_done.exists():
    record = json.loads(sac_done.read_text())
    policy, sac_curve = baselines.load_sac_policy(sac_dir), [tuple(p) for p in record["curve"]]
    timings[f"sac_train_{task}_s"] = record["train_s"]
    timings[f"sac_steps_per_s_{task}"] = record.get("steps_per_s")
    log(f"SAC on {task}: trained before ({sac_curve[-1][0]} steps), reloaded", flush=True)
  else:
    if sac_dir.exists():  # cut short: brax cannot continue it, so it starts again
      shutil.rmtree(sac_dir)
    policy, _, _ = baselines.train_sac(task_config, sac_config, sac_progress, sac_dir)
    timings[f"sac_train_{task}_s"] = time.perf_counter() - start
    # Training throughput without compile: the first epoch's rate includes it, so it is left
    # out whenever there are later ones.
    timings[f"sac_steps_per_s_{task}"] = (float(np.median(sac_sps[1:] or sac_sps))
                                          if sac_sps else None)
    rundir.write_json(sac_done, {"curve": sac_curve, "train_s": timings[f"sac_train_{task}_s"],
                           "steps_per_s": timings[f"sac_steps_per_s_{task}"]})
    log(f"SAC on {task}: {config.sac_steps} steps in {timings[f'sac_train_{task}_s']:.0f} s "
        f"(compile included), {timings[f'sac_steps_per_s_{task}'] or float('nan'):,.0f} env "
        f"steps/s without it", flush=True)
  pets_config = baselines.PETSConfig(
      iterations=config.pets_iterations, trials=config.pets_trials,
      ensemble=ensemble.config, planner=dataclasses.replace(ev.planner, propagation="ts_inf"),
      seed=ev.seed)
  pets_ensemble, pets_model, _, history = baselines.train_pets(
      task_config, pets_config, lambda row: log(f"PETS on {task}: {row}", flush=True),
      directory / "pets")
  timings[f"pets_train_{task}_s"] = sum(row["wall_s"] for row in history)
  pets_curve = [(history[i - 1]["transitions"], history[i]["return_mean"])
                for i in range(1, len(history))]
  return {"sac_policy": policy, "sac_curve": sac_curve, "pets_ensemble": pets_ensemble,
          "pets_model": pets_model, "pets_history": history, "pets_curve": pets_curve}


def samples_to_match(curve: list[tuple[int, float]], goal: float) -> int | None:
  """The fewest training samples in ``curve`` [(samples, return)] whose return reaches ``goal``
  (returns are negative costs: higher is better), or None when none does."""
  reached = [samples for samples, value in curve if np.isfinite(value) and value >= goal]
  return min(reached) if reached else None


def _table2(table2: dict) -> str:
  lines = ["| task | MPVIC (exploration, any task) | SAC to match MPVIC | PETS to match MPVIC |",
           "|---|---:|---:|---:|"]
  for task, row in table2.items():
    curves = {m: max(s for s, _ in row[f"{m.lower()}_curve"]) if row[f"{m.lower()}_curve"]
              else 0 for m in ("SAC", "PETS")}
    cells = [f"{row[m]:,}" if row[m] is not None else f"> {curves[m]:,} (not reached)"
             for m in ("SAC", "PETS")]
    lines.append(f"| {task} | {row['MPVIC']:,} | {' | '.join(cells)} |")
  return "\n".join(lines) + "\n"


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
