"""Open-loop agreement of the simulation with the stand-in robot (franky-sim's FR3 under
franky's tracker): the same start state, stiffness schedule and push, one 0.2 s step each
(``jobs.agreement``). Scores the simulation of the robot (FR3, franky's law at 1 kHz, the push at
the hand) against the stand-in, and variants with one term put back as the paper's simulation
has it, down to the paper's simulation itself (the Panda under the VIC).

  python experiments/standin_agreement.py [--steps 200] [--seed 7] [--rate 5]

Prints a table (MSE of the position and velocity change over a step, m² and (m/s)²), then one
JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import numpy as np

from mpvic_jax.franka import standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm
from mpvic_jax.jobs import agreement
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.sim import robot
from mpvic_jax.sim.env import Arm, DomainRandomisation, EnvConfig, Excitation, ImpedanceEnv

FR3_HOME = tuple(robot.FR3_Q_HOME)
VARIANTS = {
    "FR3, franky's law (the robot prior)": {},
    "  push at the TCP": {"push_at": "tcp"},
    "  no gains filter (K at once)": {"gains_time_constant": 1e-4},  # a tracker setting
    "  no joint friction": {"randomisation": DomainRandomisation(friction=(0.0, 0.0))},
    "  Panda arm": {"arm": Arm("panda", FR3_HOME)},
}


def _variant(config: EnvConfig, overrides: dict) -> EnvConfig:
  """``config`` with ``overrides``: its own fields, or its tracker's (``FrankyTracker``)."""
  tracker_fields = {f.name for f in dataclasses.fields(config.tracker)}
  tracker = {k: v for k, v in overrides.items() if k in tracker_fields}
  rest = {k: v for k, v in overrides.items() if k not in tracker_fields}
  return dataclasses.replace(config, tracker=dataclasses.replace(config.tracker, **tracker),
                             **rest)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--steps", type=int, default=200, help="robot steps")
  p.add_argument("--seed", type=int, default=7, help="stiffness and excitation seed")
  p.add_argument("--rate", type=float, default=5.0, help="Hz, the steps' rate")
  p.add_argument("--force-range", type=float, default=20.0, help="N, the excitation's bound")
  p.add_argument("--host", default="127.0.0.71", help="the stand-in's loopback address")
  args = p.parse_args(argv)

  reader = standin.SceneReader()
  clock = time.perf_counter()
  with standin.running(args.host, standin.Scenario(), reader.address) as stand_in:
    arm = FrankaArm(ArmConfig(address=args.host), scene_reader=reader)
    with arm.impedance(np.full(3, 1500.0)) as session:
      arm.wait_until(arm.time() + 1.0)  # settled at the start stiffness
      record = agreement.collect(arm, session, stand_in, args.steps, args.rate, args.seed,
                                 args.force_range, (arm.config.stiffness_min,
                                                    arm.config.stiffness_max))
  reader.close()
  collect_s = time.perf_counter() - clock
  ticks = agreement.latency_ticks(record)
  latency = float(np.median(ticks)) * agreement.TICK
  env_dt = 1.0 / args.rate
  configs = {name: _variant(agreement.robot_config(env_dt, latency), overrides)
             for name, overrides in VARIANTS.items()}
  configs["Panda, the paper's VIC (today's prior)"] = EnvConfig(
      arm=Arm("panda", FR3_HOME), env_dt=env_dt,
      excitation=Excitation(enabled=False, target_range=0.0))
  rows, results = [], {}
  for name, config in configs.items():
    env = ImpedanceEnv(config)
    score = agreement.agreement(agreement.simulate(env, record),
                                agreement.robot_deltas(env, record))
    results[name.strip()] = score
    rows.append({"name": name, **score})
  scale = results[next(iter(results))]
  print(f"{args.steps} stand-in steps at {args.rate:g} Hz, random K in [0, 3000] N/m, "
        f"excitation +-{args.force_range:g} N (seed {args.seed}); collected in {collect_s:.0f} s; "
        f"stiffness reached the tracker {ticks.min():.0f}-{ticks.max():.0f} ticks into a step "
        f"(simulated at {latency * 1e3:g} ms). The robot's own mean square change: position "
        f"{scale['position_ms']:.3g} m², velocity {scale['velocity_ms']:.3g} (m/s)².")
  print_table(rows, [("name", "simulation", ""), ("position_mse", "position MSE (m²)", ".3g"),
                     ("velocity_mse", "velocity MSE ((m/s)²)", ".3g"),
                     ("invalid", "diverged", "d")])
  print(json.dumps({"steps": args.steps, "rate": args.rate, "seed": args.seed,
                    "latency_ticks": [int(ticks.min()), int(ticks.max())],
                    "collect_s": round(collect_s, 1), "results": results,
                    "device": device_info()}))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
