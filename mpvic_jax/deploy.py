"""``python -m mpvic_jax.deploy``: deep MPVIC on a Franka, or on the stand-in robot.

  python -m mpvic_jax.deploy finetune --robot sim --prior runs/explore --steps 10000 --out runs/ft

``finetune`` fine-tunes a simulation prior on the robot (``jobs.finetune``; ``--robot sim``
starts the stand-in robot, franky-sim behind the libfranka protocol, with its random
excitation; ``--robot HOST`` drives the Franka at HOST through franky, the force its own wrist
estimate). Bad input is an error before the robot moves; a robot fault stops the arm (franky's
controller), keeps what was saved and says how to resume.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

from mpvic_jax import flags
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.data.checkpoint import CheckpointError
from mpvic_jax.franka import standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm
from mpvic_jax.jobs import finetune

SIM_HOST = "127.0.0.2"


def parse_args(argv):
  p = flags.parser("python -m mpvic_jax.deploy", __doc__)
  commands = p.add_subparsers(dest="command", required=True)
  ft = commands.add_parser("finetune", help="fine-tune a simulation prior on the robot")
  defaults = finetune.FinetuneConfig()
  ft.add_argument("--robot", required=True,
                  help="'sim' (start the stand-in robot) or the robot's address")
  ft.add_argument("--prior", required=True, help="run directory of `python -m mpvic_jax.explore`")
  ft.add_argument("--steps", type=int, default=defaults.steps, help="robot transitions")
  ft.add_argument("--round-steps", type=int, default=defaults.round_steps,
                  help="robot steps between fits")
  ft.add_argument("--rate", type=float, default=defaults.rate,
                  help="Hz of the robot's clock (the prior's transition rate)")
  ft.add_argument("--exploration", default=defaults.exploration, choices=finetune.EXPLORATIONS)
  ft.add_argument("--stiffness-max", type=float, default=ArmConfig.stiffness_max,
                  help="N/m per axis, at most the robot's 3000")
  ft.add_argument("--seed", type=int, default=defaults.seed, help="the one seed")
  ft.add_argument("--sim-host", default=SIM_HOST, help="loopback address of the stand-in robot")
  ft.add_argument("--out", required=True, help="run directory")
  ft.add_argument("--resume", action="store_true", help="continue the run in --out")
  return p.parse_args(sys.argv[1:] if argv is None else argv)


def main(argv=None) -> int:
  args = parse_args(argv)
  enable_compilation_cache()
  sim = args.robot == "sim"
  out = pathlib.Path(args.out)
  try:  # everything that can be checked before the robot moves
    config = finetune.FinetuneConfig(steps=args.steps, round_steps=args.round_steps,
                                     rate=args.rate, exploration=args.exploration, seed=args.seed)
    arm_config = ArmConfig(address=args.sim_host if sim else args.robot,
                           stiffness_max=args.stiffness_max,
                           force_source="standin" if sim else "robot")
    prior = finetune.load_prior(pathlib.Path(args.prior), config)
    resume = finetune.check_out(out, {"finetune": dataclasses.asdict(config),
                                      "prior": str(pathlib.Path(args.prior))}, args.resume)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    return flags.fail(err)
  with contextlib.ExitStack() as stack:
    reader = None
    if sim:
      reader = standin.ForceReader()
      stack.callback(reader.close)
      stack.enter_context(standin.running(arm_config.address, standin.Scenario(
          "excitation", force=(20.0, 20.0, 20.0), hold=1.0 / config.rate, seed=config.seed),
          reader.address))
    try:
      arm = FrankaArm(arm_config, force_reader=reader)
    except ConnectionError as err:
      return flags.fail(err)
    try:
      summary = finetune.finetune(arm, pathlib.Path(args.prior), config, out, resume,
                                  loaded=prior)
    except Exception as err:  # a robot fault: franky's controller has stopped the arm
      print(f"error: the robot stopped ({type(err).__name__}: {err}); every finished round is "
            f"saved in {out}; after `robot.recover_from_errors()` (or the robot's unlock) "
            f"continue with the same command and --resume", file=sys.stderr)
      return 3
  print(json.dumps(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())
