"""The flag groups the command-line modules share (``explore``, ``evaluate``, ``compare``): one
definition, default and help text per flag, and the one way a command reports bad input."""

from __future__ import annotations

import argparse
import sys

from mpvic_jax.jobs.evaluate import EvaluateConfig
from mpvic_jax.planning import cem, mpc
from mpvic_jax.planning.presets import CEM_PRESETS


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
  """A command's parser: its docstring's first line as description, defaults in ``--help``."""
  return argparse.ArgumentParser(prog=prog, description=doc.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)


def fail(err: Exception) -> int:
  """Reports bad input (``error: ...`` on stderr); returns the commands' exit code for it, 2."""
  print(f"error: {err}", file=sys.stderr)
  return 2


def add_model(p: argparse.ArgumentParser) -> None:
  p.add_argument("--model", required=True, help="run directory of `python -m mpvic_jax.explore`")


def add_task_runs(p: argparse.ArgumentParser, defaults: EvaluateConfig, who: str) -> None:
  """The task episodes and their planner (``EvaluateConfig``'s fields); ``who``: whose planner
  the flags set, for the help texts (e.g. "the planner's", "MPVIC's and PETS's")."""
  p.add_argument("--trials", type=int, default=defaults.trials,
                 help="episodes per variant (per method and task in a comparison)")
  p.add_argument("--duration", type=float, default=defaults.duration, help="episode length, s")
  p.add_argument("--cem-preset", default=defaults.cem_preset, choices=list(CEM_PRESETS),
                 help=f"{who} CEM settings")
  p.add_argument("--particles", type=int, default=defaults.particles,
                 help="TS-inf particles per sequence, with --propagation ts_inf (PETS always); "
                      "default by backend: CPU 5, else 20")
  p.add_argument("--propagation", default=defaults.propagation, choices=list(mpc.PROPAGATIONS),
                 help="deep MPVIC's model rollouts: the ensemble's mean, or TS-inf (the paper's)")
  p.add_argument("--seed", type=int, default=defaults.seed, help="the one seed")
  p.add_argument("--bound-handling", default=defaults.bound_handling,
                 help=f"{who} CEM sampler at the stiffness bounds, one of {cem.BOUND_HANDLING}")
  p.add_argument("--start-stiffness", type=float, default=defaults.start_stiffness,
                 help="N/m: each episode's first plan starts from it; None: the middle of the "
                      "bounds")


def evaluate_config(args: argparse.Namespace) -> EvaluateConfig:
  """The ``EvaluateConfig`` of ``add_task_runs``'s flags (validated: ValueError names a field)."""
  return EvaluateConfig(trials=args.trials, cem_preset=args.cem_preset, particles=args.particles,
                        seed=args.seed, duration=args.duration,
                        bound_handling=args.bound_handling, propagation=args.propagation,
                        start_stiffness=args.start_stiffness)


def add_devices(p: argparse.ArgumentParser, what: str, count_flag: str) -> None:
  """``--devices`` (splitting ``what``, counted by the flag ``count_flag``, over JAX devices)
  and ``--distributed``."""
  p.add_argument("--devices", default="1",
                 help=f"devices to split the {what} over: a count or 'all' (JAX devices of this "
                      f"host, or of every host with --distributed; {count_flag} must divide "
                      f"evenly)")
  p.add_argument("--distributed", action="store_true",
                 help="one process of a multi-host run (jax.distributed): set JAX_COORDINATOR_"
                      "ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID or run under SLURM / MPI; "
                      "--devices then counts every host's devices; process 0 writes the files")
