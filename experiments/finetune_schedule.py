"""Does the fine-tuning's stiffness schedule decide how well the fine-tuned model plans?

The robot prior learns mostly from curiosity plans, whose stiffness changes smoothly from step to
step; the fine-tuning (``deploy finetune``, ``--exploration random``) draws a new uniform K every
step. Under franky's gains filter the motion of a step depends on the last step's K too (a hidden
state, ``experiments/hidden_gains.py``), so a model fitted on K that jumps every step may learn a
weaker effect of K than the one the planner meets. This fine-tunes the prior
(``finetune.warm_start`` and one fit, as a fine-tuning round does) on ``--steps`` simulated robot
steps (the robot prior's own simulation, C engine) drawn under each schedule of ``--holds`` (1: a
new K every step, as today; H: each K held H steps), saves each model as a run directory under
``--out`` and runs task a on it in simulation with the given planner (``evaluate``'s), the prior
alone beside them.

  python experiments/finetune_schedule.py --prior RUN [--steps 10000] [--holds 1 5]
      [--out runs/finetune_schedule] [--trials 4] [--cem-preset simulation]
      [--bound-handling truncate] [--start-stiffness 300]

Prints a table (corr(K, |f|), K at rest / under force, return per variant), then one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import shutil

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import numpy as np

# isort: split

import hidden_gains  # this folder's: the robot prior's transitions with K_prev

from mpvic_jax import flags
from mpvic_jax._checks import require_positive_int
from mpvic_jax.data import rundir
from mpvic_jax.jobs import evaluate as evaluate_lib
from mpvic_jax.jobs.finetune import warm_start
from mpvic_jax.planning.presets import PlannerSettings
from mpvic_jax.sim.env import ImpedanceEnv


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--prior", type=pathlib.Path, required=True, help="a robot prior's run")
  parser.add_argument("--steps", type=int, default=10_000, help="simulated robot steps per fit")
  parser.add_argument("--holds", type=int, nargs="+", default=[1, 5],
                      help="schedules: steps each random K is held")
  parser.add_argument("--robots", type=int, default=50, help="robots simulated side by side")
  parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/finetune_schedule"))
  parser.add_argument("--trials", type=int, default=4)
  parser.add_argument("--seed", type=int, default=0)
  planner = PlannerSettings(cem_preset="simulation", start_stiffness=300.0)
  flags.add_planner(parser, planner, "the task planner's")
  args = parser.parse_args()
  try:  # before the prior is loaded or anything simulated
    for name in ("steps", "robots"):
      require_positive_int(name, getattr(args, name))
    for hold in args.holds:
      require_positive_int("holds[i]", hold)
    config = evaluate_lib.EvaluateConfig(trials=args.trials, seed=args.seed,
                                         planner=flags.planner_settings(args, planner))
  except ValueError as err:
    parser.error(str(err))
  ensemble, prior, meta = rundir.load_model(args.prior)
  env = ImpedanceEnv(meta["env_config"].with_backend("c"))
  saved = rundir.read_json(args.prior / rundir.CONFIG_FILE)
  runs = {"prior alone": args.prior}
  key = jax.random.PRNGKey(args.seed)
  for hold in args.holds:
    k_data, k_fit = jax.random.split(jax.random.fold_in(key, hold))
    data = hidden_gains.collect(env, k_data, args.robots, -(-args.steps // args.robots) + 1,
                                hold, task=False)
    model, metrics = ensemble.fit(warm_start(ensemble, prior),
                                  hidden_gains.dataset(data, prior.takes_prev_stiffness), k_fit)
    out = args.out / f"hold{hold}"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    rundir.write_json(out / rundir.CONFIG_FILE, saved)
    rundir.save_model(out, 0, model, {"fine-tuned on": f"{len(data['obs'])} steps, K held {hold}"})
    runs[f"fine-tuned, K held {hold}"] = out
    print(f"hold {hold}: {len(data['obs'])} transitions, {metrics['epochs']} epochs, holdout MSE "
          f"{float(np.mean(metrics['holdout_mse'])):.4g} (normalised)", flush=True)
  rows, out_json = [], {}
  for name, run in runs.items():
    summary = evaluate_lib.evaluate(run, ["a"], config, args.out / "eval" / run.name)
    for variant, s in summary["variants"].items():
      rows.append((name, variant, s["corr_stiffness_abs_force"], s["stiffness_at_rest_mean"],
                   s["stiffness_under_force_mean"], s["return_mean"]))
      out_json[f"{name}/{variant}"] = {k: s[k] for k in (
          "corr_stiffness_abs_force", "stiffness_at_rest_mean", "stiffness_under_force_mean",
          "return_mean")}
  print(f"\n{'model':26s} {'variant':8s} {'corr(K,|f|)':>11s} {'K rest':>7s} {'K force':>8s} "
        f"{'return':>8s}")
  for name, variant, corr, rest, force, ret in rows:
    print(f"{name:26s} {variant:8s} {corr:11.3f} {rest:7.0f} {force:8.0f} {ret:8.3f}")
  print(json.dumps({"experiment": "finetune_schedule", "steps": args.steps,
                    "planner": dataclasses.asdict(config.planner), "results": out_json}))


if __name__ == "__main__":
  main()
