"""``python -m mpvic_jax.evaluate``: deep MPVIC on the tasks with an exploration run's model.

The command line of ``jobs.evaluate``; the model is never retrained.

  python -m mpvic_jax.evaluate --model runs/explore --task all

Writes per variant a Fig. 6-style PNG, the time series (CSV), trial 0 as MP4, and
``summary.json``; ``--help`` lists the flags.
"""

from __future__ import annotations

import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

# isort: split

from mpvic_jax import flags, platform, sharding, tasks
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.data.checkpoint import CheckpointError
from mpvic_jax.jobs.evaluate import EvaluateConfig, evaluate


def parse_args(argv):
  p = flags.parser("python -m mpvic_jax.evaluate", __doc__)
  flags.add_model(p)
  p.add_argument("--task", default="all", choices=[*tasks.SPECS, "all"], help="task to run")
  flags.add_task_runs(p, EvaluateConfig.default_for(platform.backend()), "the planner's")
  flags.add_devices(p, "trials", "--trials")
  p.add_argument("--out", default=None, help="output directory (default: MODEL/eval)")
  return p.parse_args(argv)


def main(argv=None) -> int:
  args = sharding.parse_cli_args(parse_args, argv)
  enable_compilation_cache()
  try:
    config = flags.evaluate_config(args, EvaluateConfig.default_for(platform.backend()))
    devices = sharding.parse_devices(args.devices)
    sharding.resolve_devices(devices, config.trials, "trials")
  except ValueError as err:
    return flags.fail(err)
  model_dir = pathlib.Path(args.model)
  out_dir = pathlib.Path(args.out) if args.out else model_dir / "eval"
  task_names = list(tasks.SPECS) if args.task == "all" else [args.task]
  try:
    summary = evaluate(model_dir, task_names, config, out_dir, devices)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    return flags.fail(err)
  print(json.dumps(summary))
  return 0

if __name__ == "__main__":
  sys.exit(main())
