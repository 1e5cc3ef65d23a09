"""``python -m mpvic_jax.explore``: learn the generalised impedance model (the paper's Algorithm 1).

The command line of ``jobs.explore``: flags -> ``ExploreConfig`` and ``EnvConfig`` -> ``run``.
``--exploration both`` runs curiosity and random on the same budget and seed into
``OUT/curiosity`` and ``OUT/random`` and plots both curves in ``OUT/comparison.png``.
``--resume`` continues a killed run from its last complete stage. ``--robot-prior fr3`` explores
a prior for ``mpvic_jax.deploy``: the FR3 under franky's tracker, as the robot side runs it
(``env_config.robot_prior``; its settings are the defaults of the flags they set, which still
override them), its model reading K_prev, the state of franky's gains filter
(``--prev-stiffness-input``; docs/journal/robot.md, "K_prev as a model input"). ``--help`` lists
every flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

# isort: split

from mpvic_jax import flags, platform, sharding
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.data import rundir
from mpvic_jax.jobs import plots
from mpvic_jax.jobs.explore import EXPLORATIONS, ExploreConfig, check_out, run
from mpvic_jax.model.dataset import INPUT_DIM, PREV_STIFFNESS_INPUT_DIM
from mpvic_jax.model.ensemble import ProbabilisticEnsemble
from mpvic_jax.model.layers import PRECISIONS
from mpvic_jax.planning.presets import CURIOSITY_FIELDS
from mpvic_jax.sim import env_config as env_config_lib
from mpvic_jax.sim import robot
from mpvic_jax.sim.env import (
  Arm,
  DomainRandomisation,
  EnvConfig,
  Excitation,
  FrankyTracker,
  Physics,
)


def parse_args(argv):
  defaults = ExploreConfig.default_for(platform.backend())
  env_defaults = EnvConfig()
  p = flags.parser("python -m mpvic_jax.explore", __doc__)
  p.add_argument("--robot-prior", default=None, choices=list(env_config_lib.ROBOT_PRIORS),
                 help="explore a prior for that robot: the arm, controller, rate, push point, "
                      "targets, latency and rate limit of the robot side (flags still override)")
  p.add_argument("--num-envs", type=int, default=defaults.num_envs, help="parallel robots")
  p.add_argument("--initial-steps", type=int, default=defaults.initial_steps,
                 help="env steps of random-stiffness trials before the first fit")
  p.add_argument("--round-steps", type=int, default=defaults.round_steps,
                 help="env steps per exploration round")
  p.add_argument("--rounds", type=int, default=defaults.rounds, help="exploration rounds")
  p.add_argument("--exploration", default=defaults.exploration, choices=[*EXPLORATIONS, "both"],
                 help="curiosity: CEM maximising ensemble disagreement; random: uniform K")
  p.add_argument("--members", type=int, default=defaults.model.num_members, help="ensemble members")
  p.add_argument("--hidden", type=int, nargs="+", default=list(defaults.model.hidden_sizes),
                 help="hidden layer widths")
  p.add_argument("--max-epochs", type=int, default=defaults.model.max_epochs, help="per fit")
  p.add_argument("--batch-size", type=int, default=defaults.model.batch_size,
                 help="training minibatch")
  p.add_argument("--prev-stiffness-input", action=argparse.BooleanOptionalAction,
                 default=defaults.model.takes_prev_stiffness,
                 help="the model also takes the stiffness of the step before (K_prev), the "
                      "state of franky's gains filter (--controller franky; on with "
                      "--robot-prior)")
  flags.add_planner(p, defaults.planner, "the exploration planner's", CURIOSITY_FIELDS)
  p.add_argument("--position-bound", type=float, default=defaults.position_bound,
                 help="m: curiosity plans pay for predicted TCP positions beyond this from home "
                      "on any axis (default: none, the paper's cost)")
  p.add_argument("--planning-precision", default=defaults.planning_precision,
                 help=f"matmul precision of the curiosity planner, one of {PRECISIONS} (training "
                      f"stays full precision; bf16 is faster on recent GPUs)")
  p.add_argument("--heldout-envs", type=int, default=defaults.heldout_envs,
                 help="robots per held-out set")
  p.add_argument("--heldout-steps", type=int, default=defaults.heldout_steps,
                 help="env steps per held-out set")
  p.add_argument("--chunk-steps", type=int, default=defaults.chunk_steps,
                 help="env steps per jitted call (progress granularity)")
  p.add_argument("--seed", type=int, default=defaults.seed, help="the one seed of the run")
  p.add_argument("--backend", default=env_defaults.physics.backend, choices=["auto", "mjx", "c"],
                 help="physics: auto = MuJoCo's C engine on a CPU-only JAX, MJX otherwise")
  p.add_argument("--stiffness-max", type=float, default=env_defaults.stiffness_max, help="N/m")
  p.add_argument("--env-dt", type=float, default=env_defaults.env_dt,
                 help="s, the model's transition period (a multiple of the controller's "
                      "period): 0.1 is the paper's simulation rate, 0.2 its robot's 5 Hz (a "
                      "prior for mpvic_jax.franka)")
  p.add_argument("--rest-start", type=float, default=env_defaults.excitation.rest_start,
                 help="probability that an excited step is followed by a quiet one (no force, "
                      "target at home; see EnvConfig)")
  p.add_argument("--rest-stay", type=float, default=env_defaults.excitation.rest_stay,
                 help="probability that a quiet step is followed by another")
  arm = p.add_argument_group("the simulated arm and its controller (EnvConfig)")
  arm.add_argument("--arm", default=env_defaults.arm.name, choices=list(robot.ARMS),
                   help="panda: the paper's; fr3: the stand-in's (and franky-sim's) arm")
  arm.add_argument("--home", type=float, nargs=7, default=None, metavar="Q",
                   help="rad, the arm's home joints (default: the arm's own)")
  arm.add_argument("--controller", default=env_defaults.controller,
                   choices=list(env_config_lib.CONTROLLERS),
                   help="vic: the paper's VIC at 100 Hz; franky: franky's Cartesian impedance "
                        "tracker at 1 kHz, as the robot runs it")
  arm.add_argument("--push-at", default=env_defaults.push_at,
                   choices=list(env_config_lib.PUSH_POINTS),
                   help="where the excitation's force acts: the TCP, or the hand's centre of "
                        "mass (where the stand-in pushes)")
  arm.add_argument("--target-range", type=float, default=env_defaults.excitation.target_range,
                   help="m, the excitation's target bound around home (0: targets at home)")
  arm.add_argument("--stiffness-latency", type=float,
                   default=env_defaults.tracker.stiffness_latency,
                   help="s into each step at which the new stiffness and target act "
                        "(--controller franky)")
  arm.add_argument("--stiffness-rate", type=float, default=env_defaults.tracker.stiffness_rate,
                   help="N/m per s, the fastest the stiffness may change (--controller franky; "
                        "default: no limit)")
  dr = p.add_argument_group("domain randomisation of the arm, drawn per robot "
                            "(EnvConfig.randomisation)")
  dr_defaults = env_defaults.randomisation
  dr.add_argument("--dr-link-mass", type=float, default=dr_defaults.link_mass,
                  help="r: each link's mass x U[1-r, 1+r] (the VIC keeps the nominal masses)")
  dr.add_argument("--dr-damping", type=float, nargs=2, metavar=("LO", "HI"),
                  help="joint damping U[LO, HI] N m s/rad (default: the model's 0.1)")
  dr.add_argument("--dr-friction", type=float, nargs=2, metavar=("LO", "HI"),
                  help="dry joint friction U[LO, HI] N m (default: none)")
  dr.add_argument("--dr-delay", type=float, default=dr_defaults.delay,
                  help="s, the largest actuation delay (whole 2 ms physics steps, <= 0.01)")
  dr.add_argument("--dr-force-noise", type=float, default=dr_defaults.force_noise,
                  help="N, standard deviation of the noise on the recorded force")
  dr.add_argument("--dr-joint-scale", type=float, nargs=2, metavar=("LO", "HI"),
                  help="each joint's own damping and friction x U[LO, HI] (not with "
                       "--dr-damping / --dr-friction; default: none)")
  dr.add_argument("--dr-payload", type=float, default=dr_defaults.payload,
                  help="kg, an unknown payload at the hand, U[0, this]")
  dr.add_argument("--dr-force-bias", type=float, default=dr_defaults.force_bias,
                  help="N, a constant bias U[-b, b] per axis on the recorded force")
  flags.add_devices(p, "robots", "--num-envs")
  p.add_argument("--data-parallel-fit", action="store_true",
                 help="with --devices > 1: split each training minibatch over the devices "
                      "(gradients summed across them) instead of every device fitting all of it")
  p.add_argument("--out", default="runs/explore", help="run directory")
  p.add_argument("--resume", action="store_true",
                 help="continue the run in --out from its last complete stage")
  preset, _ = p.parse_known_args(argv)
  if preset.robot_prior:  # its settings become the defaults of the flags they set
    p.set_defaults(**_prior_flags(env_config_lib.robot_prior(preset.robot_prior)),
                   prev_stiffness_input=True)
  return p.parse_args(argv)


# The flags of the env's sub-configs: (sub-config, {its field: the flag's dest}); the physics'
# timestep follows --controller.
SUB_FLAGS = (("physics", {"backend": "backend"}), ("arm", {"name": "arm", "home": "home"}),
             ("excitation", {f: f for f in ("target_range", "rest_start", "rest_stay")}),
             ("tracker", {f: f for f in ("stiffness_latency", "stiffness_rate")}))


def _prior_flags(prior: dict) -> dict:
  """A robot prior's ``EnvConfig`` fields as the defaults of the flags that set them (the
  controller's 1 kHz periods follow --controller)."""
  flat = {k: v for k, v in prior.items()
          if k not in ("control_dt", *(name for name, _ in SUB_FLAGS))}
  for name, fields in SUB_FLAGS:
    if name in prior:
      flat.update({dest: getattr(prior[name], f) for f, dest in fields.items()})
  return flat


def build_configs(args, exploration: str) -> ExploreConfig:
  """The one place the flags become the job's config (its env and model nested)."""
  defaults = ExploreConfig.default_for(platform.backend())
  model = dataclasses.replace(defaults.model, num_members=args.members,
                              hidden_sizes=tuple(args.hidden), max_epochs=args.max_epochs,
                              batch_size=args.batch_size,
                              input_dim=PREV_STIFFNESS_INPUT_DIM if args.prev_stiffness_input
                              else INPUT_DIM)
  return ExploreConfig(env=env_config(args), model=model, initial_steps=args.initial_steps,
                       round_steps=args.round_steps, rounds=args.rounds, exploration=exploration,
                       planner=flags.planner_settings(args, defaults.planner),
                       position_bound=args.position_bound,
                       planning_precision=args.planning_precision,
                       heldout_envs=args.heldout_envs, heldout_steps=args.heldout_steps,
                       chunk_steps=args.chunk_steps, seed=args.seed)


def env_config(args) -> EnvConfig:
  """The robots' ``EnvConfig`` of the flags."""
  tick = env_config_lib.TICK if args.controller == "franky" else None  # franky: 1 kHz
  return EnvConfig(num_envs=args.num_envs,
                   physics=Physics(backend=args.backend, **({"dt": tick} if tick else {})),
                   stiffness_max=args.stiffness_max, env_dt=args.env_dt,
                   arm=Arm(args.arm, args.home and tuple(args.home)),
                   controller=args.controller, push_at=args.push_at,
                   excitation=Excitation(target_range=args.target_range,
                                         rest_start=args.rest_start, rest_stay=args.rest_stay),
                   tracker=FrankyTracker(stiffness_latency=args.stiffness_latency,
                                         stiffness_rate=args.stiffness_rate),
                   **({"control_dt": tick} if tick else {}),
                   randomisation=DomainRandomisation(
                       link_mass=args.dr_link_mass,
                       damping=args.dr_damping and tuple(args.dr_damping),
                       friction=args.dr_friction and tuple(args.dr_friction),
                       delay=args.dr_delay, force_noise=args.dr_force_noise,
                       joint_scale=args.dr_joint_scale and tuple(args.dr_joint_scale),
                       payload=args.dr_payload, force_bias=args.dr_force_bias))


def main(argv=None) -> int:
  args = sharding.parse_cli_args(parse_args, argv)
  enable_compilation_cache()
  explorations = list(EXPLORATIONS) if args.exploration == "both" else [args.exploration]
  try:
    configs = {name: build_configs(args, name) for name in explorations}
    args.devices = sharding.parse_devices(args.devices)
    device_list = sharding.resolve_devices(args.devices, args.num_envs, "num_envs")
    if args.data_parallel_fit:  # checks that the minibatch splits over the devices
      ProbabilisticEnsemble(configs[explorations[0]].model, device_list)
  except ValueError as err:
    return flags.fail(err)
  root = pathlib.Path(args.out)
  outs = {name: (root / name if len(explorations) > 1 else root) for name in explorations}
  resumes = {}  # read before any process writes: the same answer on every host
  try:
    for name, out in outs.items():
      resumes[name] = check_out(out, configs[name], args.resume)
  except ValueError as err:
    return flags.fail(err)
  sharding.barrier("explore: --out checked")  # before any process writes into it

  summaries, curves = {}, {}
  for name in explorations:
    config = configs[name]
    print(f"{name} exploration: {config.budget} transitions from {config.num_envs} robots on "
          f"{platform.backend()} into {outs[name]}")
    summaries[name] = run(config, outs[name],
                          resume=resumes[name], devices=args.devices,
                          data_parallel_fit=args.data_parallel_fit)
    if sharding.is_primary():
      curves[name] = rundir.read_csv(outs[name] / "metrics.csv")
      print(json.dumps(summaries[name]))
  if len(explorations) > 1 and sharding.is_primary():
    plots.plot_learning_curves(curves, root / "comparison.png")
    (root / "comparison.json").write_text(json.dumps(summaries, indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
