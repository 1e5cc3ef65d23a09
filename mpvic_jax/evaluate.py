"""``python -m mpvic_jax.evaluate``: deep MPVIC on the evaluation tasks with an exploration run's
model, never retrained (``jobs.evaluate``).

  python -m mpvic_jax.evaluate --model runs/explore --task all

Writes per variant a Fig. 6-style PNG, the time series (CSV), trial 0 as MP4, and
``summary.json``; ``--help`` lists the flags.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

from mpvic_jax import platform, sharding, tasks
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.data.checkpoint import CheckpointError
from mpvic_jax.jobs.evaluate import EvaluateConfig, evaluate
from mpvic_jax.planning import cem, mpc
from mpvic_jax.planning.presets import CEM_PRESETS

def parse_args(argv):
  defaults = EvaluateConfig.default_for(platform.backend())
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.evaluate",
                              description=__doc__.split("\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--model", required=True, help="run directory of `python -m mpvic_jax.explore`")
  p.add_argument("--task", default="all", choices=[*tasks.SPECS, "all"], help="task to run")
  p.add_argument("--trials", type=int, default=defaults.trials, help="episodes per variant")
  p.add_argument("--cem-preset", default=defaults.cem_preset, choices=list(CEM_PRESETS),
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
  task_names = list(tasks.SPECS) if args.task == "all" else [args.task]
  try:
    summary = evaluate(model_dir, task_names, config, out_dir, devices)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  print(json.dumps(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())
