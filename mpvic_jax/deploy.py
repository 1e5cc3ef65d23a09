"""``python -m mpvic_jax.deploy``: deep MPVIC on a Franka, or on the stand-in robot.

  python -m mpvic_jax.deploy check --robot 172.16.0.2
  python -m mpvic_jax.deploy finetune --robot sim --prior runs/explore --steps 10000 --out runs/ft
  python -m mpvic_jax.deploy run --robot sim --model runs/ft --task a d e

``check`` checks the force sensor's sign and frame by a guided push (``jobs.robot_check``);
``finetune`` fine-tunes a simulation prior on the robot (``jobs.finetune``); ``run`` runs the
tasks on it with a model, never retrained (``jobs.robot_tasks``: Fig. 6-style PNG, CSV, MP4 and
a JSON summary per variant). ``--robot sim`` starts the stand-in robot (franky-sim behind the
libfranka protocol, with the task's force, tray or drawer); ``--robot HOST`` drives the Franka at
HOST through franky. Either way the force is the robot state's estimate ``O_F_ext_hat_K``. Bad
input is an error before the robot moves (exit 2); a robot fault, the force limit, the
workspace, a stalled state, planner or loop stop the arm compliantly, keep what was done and say
how to go on (exit 3; Ctrl-C the same, exit 130).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

# isort: split

from mpvic_jax import flags
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.data import rundir
from mpvic_jax.data.checkpoint import CheckpointError
from mpvic_jax.franka import runtime, standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm, prior_home
from mpvic_jax.franka.stops import ArmStop
from mpvic_jax.jobs import finetune, robot_check, robot_tasks

SIM_HOST = "127.0.0.2"


def _add_robot(p) -> None:
  p.add_argument("--robot", required=True,
                 help="'sim' (start the stand-in robot) or the robot's address")
  p.add_argument("--rate", type=float, default=finetune.FinetuneConfig.rate,
                 help="Hz of the robot's clock (the model's transition rate)")
  p.add_argument("--stiffness-min", type=float, default=ArmConfig.stiffness_min,
                 help="N/m per axis, the floor (at least 10: franky's damping is 2 sqrt(K))")
  p.add_argument("--stiffness-max", type=float, default=ArmConfig.stiffness_max,
                 help="N/m per axis, at most the robot's 3000")
  p.add_argument("--payload", type=float, default=None,
                 help=f"kg the hand carries (a tool, a tray), told to the robot (None: "
                      f"{ArmConfig.payload_mass:g}; with `run`, the tool the model's fine-tuning "
                      f"told)")
  p.add_argument("--payload-com", type=float, nargs=3, default=None,
                 help=f"m, the payload's centre of mass in the flange frame (None: "
                      f"{' '.join(f'{v:g}' for v in ArmConfig.payload_com)}, or the model's)")
  p.add_argument("--force-sign", type=float, default=ArmConfig.force_sign, choices=(1.0, -1.0),
                 help="the force on the hand is this times O_F_ext_hat_K (`deploy check` says)")
  p.add_argument("--realtime", action="store_true",
                 help="require a real-time kernel (franky's RealtimeConfig.Enforce; a real arm)")
  p.add_argument("--force-limit", type=float, default=ArmConfig.force_limit,
                 help="N: a larger wrist force stops the arm")
  p.add_argument("--collision-force", type=float, default=ArmConfig.collision_force,
                 help="N: the robot's own reflex threshold (at least --force-limit)")
  p.add_argument("--collision-torque", type=float, default=ArmConfig.collision_torque,
                 help="N m: the robot's own joint-torque reflex threshold")
  p.add_argument("--gains-time-constant", type=float, default=ArmConfig.gains_time_constant,
                 help="s: franky's tracker moves K to each new setting with this time constant")
  p.add_argument("--watchdog-periods", type=float, default=runtime.LoopConfig.watchdog_periods,
                 help="the loop sending no command for this many periods of --rate stops the arm "
                      "compliantly")
  p.add_argument("--sim-host", default=SIM_HOST, help="loopback address of the stand-in robot")
  p.add_argument("--standin-gap", default="none", choices=list(standin.GAPS),
                 help="with --robot sim: the stand-in's reality gap (standin.DEFAULT_GAP: a "
                      "payload, stickier joints, a biased and noisy force sensor)")
  p.add_argument("--out", help="run directory")


def parse_args(argv):
  p = flags.parser("python -m mpvic_jax.deploy", __doc__)
  commands = p.add_subparsers(dest="command", required=True)
  check = commands.add_parser("check", help="check the force sensor's sign by a guided push",
                              formatter_class=p.formatter_class)
  _add_robot(check)
  check.add_argument("--home", type=float, nargs=7, default=None,
                     help="rad, the home joints to check at (default: where the arm is)")
  ft = commands.add_parser("finetune", help="fine-tune a simulation prior on the robot",
                           formatter_class=p.formatter_class)
  defaults = finetune.FinetuneConfig()
  _add_robot(ft)
  ft.add_argument("--prior", required=True, help="run directory of `python -m mpvic_jax.explore`")
  ft.add_argument("--steps", type=int, default=defaults.steps, help="robot transitions")
  ft.add_argument("--round-steps", type=int, default=defaults.round_steps,
                  help="robot steps between fits")
  ft.add_argument("--exploration", default=defaults.exploration, choices=finetune.EXPLORATIONS,
                  help="the robot steps' stiffness: uniform random, or curiosity (CEM "
                       "maximising the ensemble's disagreement)")
  ft.add_argument("--seed", type=int, default=defaults.seed, help="the one seed")
  ft.add_argument("--resume", action="store_true", help="continue the run in --out")
  run = commands.add_parser("run", help="run deep MPVIC's tasks on the robot",
                            formatter_class=p.formatter_class)
  run_defaults = robot_tasks.RobotTaskConfig()
  _add_robot(run)
  flags.add_model(run)
  run.add_argument("--task", nargs="+", default=list(robot_tasks.ROBOT_TASKS),
                   help=f"tasks, of {tuple(robot_tasks.ROBOT_TASKS)}")
  run.add_argument("--trials", type=int, default=run_defaults.trials, help="episodes per variant")
  run.add_argument("--duration", type=float, default=run_defaults.duration,
                   help="episode length, s")
  run.add_argument("--seed", type=int, default=run_defaults.seed, help="the one seed")
  flags.add_planner(run, run_defaults.planner, "the robot's")
  run.add_argument("--resume", action="store_true",
                   help="run only the tasks --out's summary.json lacks (same settings)")
  args = p.parse_args(sys.argv[1:] if argv is None else argv)
  if args.out is None:
    if args.command == "finetune":
      p.error("finetune needs --out")
    if args.command == "run":
      args.out = str(pathlib.Path(args.model) / "robot")
  return args


@contextlib.contextmanager
def _connected(args, arm_config: ArmConfig, scenario: standin.Scenario, scene: str = "none"):
  """The arm of ``arm_config`` (``_arm_config``; with ``--robot sim``, the stand-in started for
  it) and the stand-in's handle (None on a real arm); the connection is dropped when the block
  ends, before the stand-in stops. Raises ``ConnectionError`` for an
  unreachable robot, ``ValueError`` for home joints outside its limits."""
  with contextlib.ExitStack() as stack:
    reader, robot = None, None
    if args.robot == "sim":
      reader = standin.SceneReader()
      stack.callback(reader.close)
      robot = stack.enter_context(standin.running(arm_config.address, scenario, reader.address,
                                                  scene=scene,
                                                  gap=standin.GAPS[args.standin_gap]))
    arm = FrankaArm(arm_config, scene_reader=reader)
    try:
      yield arm, robot
    finally:
      arm.close()


def _arm_config(args, env_config=None, told=None) -> ArmConfig:
  """The ``ArmConfig`` of the flags (validated: ValueError names a field), its home the prior's
  (``arm.prior_home`` of the model's ``env_config``); ``told``: (kg, centre of mass) of the tool
  a fine-tuned model's robot was told, the payload where the flags give none."""
  sim = args.robot == "sim"
  home = None if env_config is None else prior_home(env_config)
  mass, com = told or (ArmConfig.payload_mass, ArmConfig.payload_com)
  return ArmConfig(address=args.sim_host if sim else args.robot,
                   stiffness_min=args.stiffness_min, stiffness_max=args.stiffness_max,
                   payload_mass=mass if args.payload is None else args.payload,
                   payload_com=tuple(com if args.payload_com is None else args.payload_com),
                   force_sign=args.force_sign, realtime=args.realtime,
                   force_limit=args.force_limit, collision_force=args.collision_force,
                   collision_torque=args.collision_torque,
                   gains_time_constant=args.gains_time_constant,
                   home_joints=getattr(args, "home", None) or home)


def _ready(name: str, trial: int) -> None:
  """On a real arm: a person sets the scene up for the trial (task d: the tray empty; e: the
  drawer closed, the fingers behind its handle) while the arm holds home."""
  input(f"{name} trial {trial + 1}: set the scene up (tray empty, drawer closed), then Enter ")


def _clear_the_way(arm: FrankaArm) -> None:
  """On a real arm: a prompt before the first move home."""
  input(f"the arm moves to its home joints {[round(float(q), 3) for q in arm.home_joints]} at "
        f"10% speed; clear its way, then Enter ")


def _stopped(err: BaseException, out: pathlib.Path, how: str) -> int:
  """Says why the arm stopped, what is saved and the command that goes on; the exit code (3, or
  130 for Ctrl-C)."""
  cause = ("interrupted (Ctrl-C): the arm was stopped compliantly"
           if isinstance(err, KeyboardInterrupt) else f"{type(err).__name__}: {err}")
  print(f"error: the robot stopped ({cause}); what was done is saved in {out}; the next start "
        f"recovers the robot from its errors (after a reflex, unlock it if its lights say so); "
        f"to go on: {how}", file=sys.stderr)
  return 130 if isinstance(err, KeyboardInterrupt) else 3


def _command(argv, *extra: str) -> str:
  """The command line that runs again with ``extra`` flags (the resume command)."""
  args = list(sys.argv[1:] if argv is None else argv)
  return " ".join(["python -m mpvic_jax.deploy", *args, *[e for e in extra if e not in args]])


def main(argv=None) -> int:
  args = parse_args(argv)
  enable_compilation_cache()
  if args.command == "check":
    return _check(args)
  return _finetune(args, argv) if args.command == "finetune" else _run(args, argv)


def _check(args) -> int:
  try:
    arm_config = _arm_config(args)
  except ValueError as err:
    return flags.fail(err)
  push = standin.Scenario("constant", force=(2 * robot_check.MIN_FORCE, 0.0, 0.0))
  try:
    with _connected(args, arm_config, standin.Scenario()) as (arm, robot):
      if robot is None:
        input("the arm goes home and holds; then push its hand along the base frame's +x (away "
              "from the robot's base) for 2 s when asked. Enter to start ")
        start = lambda t0: print("push along +x now", flush=True)  # noqa: E731
      else:
        start = lambda t0: robot.episode(push, t0, 5.0)  # noqa: E731
      try:
        result = robot_check.check_force_sign(arm, start)
      except (ArmStop, KeyboardInterrupt) as err:
        print(f"error: the check stopped ({type(err).__name__}: {err})", file=sys.stderr)
        return 3
  except (ConnectionError, ValueError) as err:
    return flags.fail(err)
  print(json.dumps(result))
  return 0 if result["passed"] else 1


def _finetune(args, argv) -> int:
  out = pathlib.Path(args.out)
  try:  # everything that can be checked before the robot moves
    config = finetune.FinetuneConfig(steps=args.steps, round_steps=args.round_steps,
                                     rate=args.rate, exploration=args.exploration, seed=args.seed)
    runtime.LoopConfig(rate=args.rate, watchdog_periods=args.watchdog_periods)  # validates it
    prior = finetune.load_prior(pathlib.Path(args.prior), config)
    arm_config = _arm_config(args, prior[2]["env_config"])
    settings = {"finetune": dataclasses.asdict(config), "prior": str(pathlib.Path(args.prior)),
                "gains_time_constant": arm_config.gains_time_constant}
    resume = rundir.check_out(out, "finetune", settings, args.resume)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    return flags.fail(err)
  try:  # on the stand-in each round is an episode of its excitation (finetune.excitation)
    with _connected(args, arm_config, standin.Scenario()) as (arm, robot):
      if robot is None and sys.stdin.isatty():
        _clear_the_way(arm)
      try:
        summary = finetune.finetune(arm, pathlib.Path(args.prior), config, out, resume,
                                    loaded=prior, robot=robot,
                                    watchdog_periods=args.watchdog_periods)
      except (Exception, KeyboardInterrupt) as err:  # stops.ArmStop, or franky raised
        return _stopped(err, out, _command(argv, "--resume"))
  except (ConnectionError, ValueError) as err:  # unreachable, or its home outside its limits
    return flags.fail(err)
  print(json.dumps(summary))
  return 0


def _run(args, argv) -> int:
  out, model_dir = pathlib.Path(args.out), pathlib.Path(args.model)
  try:  # everything that can be checked before the robot moves
    config = robot_tasks.RobotTaskConfig(trials=args.trials, duration=args.duration,
                                         planner=flags.planner_settings(
                                             args, robot_tasks.ROBOT_PLANNER), seed=args.seed)
    runtime.LoopConfig(rate=args.rate, watchdog_periods=args.watchdog_periods)  # validates it
    loaded = rundir.load_model(model_dir)
    told = robot_tasks.told_tool(loaded[2])
    arm_config = _arm_config(args, loaded[2]["env_config"], told)
    if args.payload is None and told and told[0] > 0:
      print(f"telling the robot the {told[0]:g} kg tool the model was fine-tuned with "
            f"(--payload 0: none)", flush=True)
    if (note := robot_tasks.tool_note(loaded[2], arm_config.payload_mass)) is not None:
      print(note, flush=True)
    for task in args.task:
      robot_tasks.task_config(task, loaded[2]["env_config"], config, args.rate)
    summary = {"model": str(model_dir), "robot": args.robot, "rate": args.rate,
               "config": dataclasses.asdict(config), "tasks": {}}
    summary = robot_tasks.check_out(out, summary, args.resume)
  except (FileNotFoundError, ValueError, CheckpointError) as err:
    return flags.fail(err)
  left = [task for task in args.task if task not in summary["tasks"]]
  ready = _ready if args.robot != "sim" and sys.stdin.isatty() else lambda name, trial: None
  try:
    with contextlib.ExitStack() as stack:
      # One connection for all tasks on a real arm; the stand-in is started with each task's
      # scene (its objects are part of its MuJoCo model).
      shared = None if args.robot == "sim" else stack.enter_context(
          _connected(args, arm_config, standin.Scenario()))
      if shared is not None and left and sys.stdin.isatty():
        _clear_the_way(shared[0])
      for task in left:
        with contextlib.ExitStack() as per_task:
          arm, robot = shared or per_task.enter_context(_connected(
              args, arm_config, standin.Scenario(), robot_tasks.check_task(task).scene))
          try:
            summary["tasks"][task] = robot_tasks.run_task(
                arm, robot, model_dir, task, config, args.rate, out, loaded=loaded,
                before_trial=ready, watchdog_periods=args.watchdog_periods)
          except (Exception, KeyboardInterrupt) as err:  # stops.ArmStop, or franky raised
            rundir.write_settings(out / robot_tasks.SUMMARY_FILE, summary)
            return _stopped(err, out, _command(argv, "--resume"))
        rundir.write_settings(out / robot_tasks.SUMMARY_FILE, summary)
  except (ConnectionError, ValueError) as err:  # unreachable, or its home outside its limits
    return flags.fail(err)
  print(json.dumps({task: {name: {k: v for k, v in result.items() if k.startswith("check")
                                  or k in ("return_mean", "misses")}
                           for name, result in variants.items() if isinstance(result, dict)}
                    for task, variants in summary["tasks"].items()}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
