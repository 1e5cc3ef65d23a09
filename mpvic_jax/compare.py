"""``python -m mpvic_jax.compare``: deep MPVIC against SAC and PETS trained on task a.

The command line of ``jobs.compare``: all three run on tasks a, b, ... (the transfer test).

  python -m mpvic_jax.compare --model runs/explore --out runs/compare [--tasks a b c d e]

Writes ``compare.json``, ``compare.md`` and ``compare.png`` into ``--out``; ``--table2`` adds the
paper's Table 2 (samples to match deep MPVIC), ``--resume`` continues a killed comparison.
"""

from __future__ import annotations

import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

# isort: split

from mpvic_jax import flags, tasks
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.data.checkpoint import CheckpointError
from mpvic_jax.jobs.compare import CompareConfig, compare


def parse_args(argv):
  defaults = CompareConfig()
  p = flags.parser("python -m mpvic_jax.compare", __doc__)
  flags.add_model(p)
  p.add_argument("--tasks", nargs="+", default=list(defaults.tasks), choices=list(tasks.SPECS),
                 help="tasks every method runs on")
  flags.add_task_runs(p, defaults.evaluate, "MPVIC's and PETS's")
  p.add_argument("--sac-steps", type=int, default=defaults.sac_steps,
                 help="SAC env steps on task a")
  p.add_argument("--sac-envs", type=int, default=defaults.sac_envs, help="SAC parallel envs")
  p.add_argument("--sac-updates-per-step", type=int, default=defaults.sac_updates_per_step,
                 help="SAC gradient updates per training step of all --sac-envs envs")
  p.add_argument("--sac-evals", type=int, default=defaults.sac_evals,
                 help="SAC evaluations during training (its learning curve's points)")
  p.add_argument("--pets-iterations", type=int, default=defaults.pets_iterations,
                 help="PETS rounds on task a")
  p.add_argument("--pets-trials", type=int, default=defaults.pets_trials,
                 help="PETS episodes per round")
  p.add_argument("--table2", action="store_true",
                 help="also train SAC and PETS on each task and report the samples they need to "
                      "match deep MPVIC there (the paper's Table 2)")
  p.add_argument("--out", default="runs/compare", help="output directory")
  p.add_argument("--resume", action="store_true",
                 help="continue the comparison in --out (same settings) after a kill")
  return p.parse_args(sys.argv[1:] if argv is None else argv)


def main(argv=None) -> int:
  args = parse_args(argv)
  enable_compilation_cache()
  try:
    config = CompareConfig(
        tasks=tuple(args.tasks), sac_steps=args.sac_steps, sac_envs=args.sac_envs,
        sac_updates_per_step=args.sac_updates_per_step, sac_evals=args.sac_evals,
        pets_iterations=args.pets_iterations, pets_trials=args.pets_trials,
        table2=args.table2, evaluate=flags.evaluate_config(args, CompareConfig().evaluate))
    result = compare(pathlib.Path(args.model), config, pathlib.Path(args.out),
                     resume=args.resume)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    return flags.fail(err)
  print((pathlib.Path(args.out) / "compare.md").read_text())
  print(json.dumps({"relative_to_mpvic": result["relative_to_mpvic"]}))
  return 0

if __name__ == "__main__":
  sys.exit(main())
