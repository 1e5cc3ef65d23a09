"""The flag groups the command-line modules share (``explore``, ``evaluate``, ``compare``): one
definition, default and help text per flag, and the one way a command reports bad input."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from mpvic_jax.jobs.evaluate import EvaluateConfig
from mpvic_jax.planning import cem, mpc
from mpvic_jax.planning.presets import CEM_PRESETS, PlannerSettings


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


# The planner flags: one per ``PlannerSettings`` field (its name with dashes), with its help text;
# a job offers those its planner honours (``add_planner``'s ``fields``).
PLANNER_FIELDS = tuple(f.name for f in dataclasses.fields(PlannerSettings))


def add_planner(p: argparse.ArgumentParser, defaults: PlannerSettings, who: str,
                fields: tuple[str, ...] = PLANNER_FIELDS) -> None:
  """The flags of ``PlannerSettings``' ``fields`` at ``defaults``; ``who``: whose planner they
  set, for the help texts (e.g. "the planner's", "MPVIC's and PETS's")."""
  g = p.add_argument_group("planner", f"{who[:1].upper()}{who[1:]} settings: the CEM, its sampler "
                           "at the bounds, its warm start and the model's rollouts.")
  flag = {
      "cem_preset": dict(choices=list(CEM_PRESETS), help=f"{who} CEM settings (the paper's: "
                         "simulation 200/40/0.1/10/5, real robot 64/32/0.5/5/5)"),
      "particles": dict(type=int, help="TS-inf particles per sequence, with --propagation ts_inf "
                        "(PETS always)"),
      "propagation": dict(choices=list(mpc.PROPAGATIONS), help=f"{who} model rollouts: the "
                          "ensemble's mean, or TS-inf (the paper's)"),
      "bound_handling": dict(choices=list(cem.BOUND_HANDLING),
                             help=f"{who} CEM sampler at the stiffness bounds"),
      "shift_fill": dict(choices=list(cem.SHIFT_FILLS), help="what the warm start puts in its new "
                         "last step: the middle of the bounds, or the plan's last step"),
      "start_stiffness": dict(type=float, help="N/m: each episode's first plan starts from it "
                              "(None: the middle of the bounds)"),
      "apply": dict(choices=list(mpc.APPLY_MODES), help="a plan applies the refined CEM mean or "
                    "the best sampled sequence"),
      "initial_std": dict(type=float, help="N/m: the CEM's sigma at each plan's start (None: a "
                          "quarter of the bounds' range)"),
  }
  for name in fields:
    g.add_argument("--" + name.replace("_", "-"), default=getattr(defaults, name), **flag[name])
  p.set_defaults(**{_OFFERED: tuple(fields)})  # what planner_settings reads, and nothing else


_OFFERED = "planner_fields_offered"


def planner_settings(args: argparse.Namespace, defaults: PlannerSettings) -> PlannerSettings:
  """The ``PlannerSettings`` of ``add_planner``'s flags (fields not offered: ``defaults``';
  validated: ValueError names a field)."""
  offered = getattr(args, _OFFERED, None)
  if offered is None:
    raise ValueError("planner_settings reads the flags of add_planner: the parser has none")
  return dataclasses.replace(defaults, **{name: getattr(args, name) for name in offered})


def add_task_runs(p: argparse.ArgumentParser, defaults: EvaluateConfig, who: str) -> None:
  """The task episodes (``EvaluateConfig``'s fields) and their planner (``add_planner``)."""
  p.add_argument("--trials", type=int, default=defaults.trials,
                 help="episodes per variant (per method and task in a comparison)")
  p.add_argument("--duration", type=float, default=defaults.duration, help="episode length, s")
  p.add_argument("--seed", type=int, default=defaults.seed, help="the one seed")
  add_planner(p, defaults.planner, who)


def evaluate_config(args: argparse.Namespace, defaults: EvaluateConfig) -> EvaluateConfig:
  """The ``EvaluateConfig`` of ``add_task_runs``'s flags (validated: ValueError names a field)."""
  return EvaluateConfig(trials=args.trials, seed=args.seed, duration=args.duration,
                        planner=planner_settings(args, defaults.planner))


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
