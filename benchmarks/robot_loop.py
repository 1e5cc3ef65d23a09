"""Deep MPVIC's loop on the stand-in robot: plan latency and deadline misses at the robot rates.

The stand-in robot (franky-sim's FR3 in its own process, task a's sinusoidal force on its hand)
runs beside the planner on the same CPU, as a robot PC would run it beside libfranka. For each
rate (``--rates``, Hz of the robot's clock) ``franka.runtime.run_loop`` runs ``--seconds`` of
robot time with the real-robot CEM preset (64 / 32 / 0.5 / 5 / 5; ``--propagation``: the
ensemble's mean, as ``deploy run`` plans, or TS-inf with ``--particles``)
on the ensemble (``--model RUN_DIR``, else a fresh 5 x 3 x 256 ensemble: planning cost does not
depend on the weights), planning from each reading on a thread while the last stiffness acts.
Reports per rate the plan latency (median, p99; wall clock), the deadline misses (plans not done
within the step, and steps skipped while one still ran), late readings, and the simulator's own
rate (robot seconds per wall second). The plan's compile is timed apart, before the loops.

Prints a table, then one JSON line.
  python benchmarks/robot_loop.py --rates 5 10 --seconds 60
"""

from __future__ import annotations

import argparse
import json
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import numpy as np

from mpvic_jax.data import rundir
from mpvic_jax.franka import runtime, standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.planning import cem, mpc
from mpvic_jax.planning.presets import TASK_PROPAGATION


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--rates", type=float, nargs="+", default=[5.0, 10.0], help="Hz")
  p.add_argument("--seconds", type=float, default=60.0, help="robot-clock seconds per rate")
  p.add_argument("--propagation", default=TASK_PROPAGATION, choices=mpc.PROPAGATIONS,
                 help="the model rollouts: the ensemble's mean (the tasks' default) or TS-inf")
  p.add_argument("--particles", type=int, default=20, help="TS-inf particles")
  p.add_argument("--model", default=None, help="an exploration run directory (default: fresh)")
  p.add_argument("--host", default="127.0.0.81", help="the stand-in's loopback address")
  args = p.parse_args()
  try:
    loops = [runtime.LoopConfig(rate=r, steps=max(1, round(r * args.seconds))) for r in args.rates]
    planner_config = mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), particles=args.particles,
                                       propagation=args.propagation)
  except ValueError as err:
    p.error(str(err))
  if args.model:
    ensemble, model, _ = rundir.load_model(args.model)
  else:
    ensemble = ProbabilisticEnsemble(EnsembleConfig())
    model = ensemble.init(jax.random.PRNGKey(0))
  model = jax.device_put(model.for_inference())
  planner = mpc.MPVICPlanner(ensemble, mpc.tracking_cost, planner_config)
  zeros = np.zeros(3)
  clock = time.perf_counter()
  choose = runtime.PlanChooser(planner, model, jax.device_put(mpc.TrackingCostParams(alpha_r=0.1)),
                               lambda k: zeros, jax.random.PRNGKey(1))
  compile_s = time.perf_counter() - clock

  reader = standin.SceneReader()
  rows = []
  with standin.running(args.host, standin.Scenario("sinusoid"), reader.address):
    arm = FrankaArm(ArmConfig(address=args.host), scene_reader=reader)
    for loop in loops:
      choose.reset(jax.random.PRNGKey(1))
      wall, robot_start = time.perf_counter(), arm.time()
      with arm.impedance([300.0] * 3) as session:
        out, stats = runtime.run_loop(arm, session, choose, lambda k: zeros, loop)
      ms = stats["plan_ms"]
      rows.append({"rate_hz": loop.rate, "steps": loop.steps, "period_ms": 1e3 * loop.period,
                   "plan_median_ms": float(np.median(ms)),
                   "plan_p99_ms": float(np.percentile(ms, 99)),
                   "misses": stats["misses"], "late_steps": stats["late_steps"],
                   "valid": int(out["valid"].sum()),
                   "sim_rate": (arm.time() - robot_start) / (time.perf_counter() - wall)})
  reader.close()
  print_table(rows, [("rate_hz", "rate Hz", ".0f"), ("steps", "steps", "d"),
                     ("plan_median_ms", "plan median ms", ".1f"), ("plan_p99_ms", "p99 ms", ".1f"),
                     ("misses", "misses", "d"), ("late_steps", "late", "d"),
                     ("valid", "valid", "d"), ("sim_rate", "robot s / wall s", ".2f")])
  print(f"compile {compile_s:.1f} s (apart)")
  print(json.dumps({"benchmark": "robot_loop", **device_info(), "compile_s": compile_s,
                    "propagation": args.propagation, "particles": args.particles,
                    "model": args.model, "rows": rows}))


if __name__ == "__main__":
  main()
