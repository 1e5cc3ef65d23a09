"""Wall-clock of the main job end to end (collection + training), compile time apart.

Runs ``explore.run`` twice with one ``Explorer`` (so the second run finds every function compiled:
the exploration chunks, and the training epoch and scoring for each data size) and reports the
second run's phases: random trials + exploration rounds (``collect_s``) and fitting (``fit_s``),
and the first run's extra time as compile. Budget and sizes follow ``ExploreConfig`` defaults for
the backend unless given.

Prints a table, then one JSON line.
  python benchmarks/explore_e2e.py                       # the CPU default (6 400 transitions)
  python benchmarks/explore_e2e.py --num-envs 4096 --initial-steps 5 --round-steps 5 --rounds 4
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import tempfile
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split


from mpvic_jax import platform, sharding
from mpvic_jax.jobs import explore
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.sim.env import EnvConfig


def main():
  defaults = explore.ExploreConfig.default_for(platform.backend())
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  for name in ("num_envs", "initial_steps", "round_steps", "rounds", "chunk_steps"):
    parser.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(defaults, name))
  parser.add_argument("--exploration", default="curiosity", choices=explore.EXPLORATIONS)
  parser.add_argument("--planning-precision", default=defaults.planning_precision,
                      help="matmul precision of the curiosity planner (ExploreConfig)")
  parser.add_argument("--devices", type=int, default=1,
                      help="devices to shard the robots over (0 = all)")
  args = parser.parse_args()
  try:
    config = dataclasses.replace(defaults, env=EnvConfig(num_envs=args.num_envs), **{
        k: getattr(args, k) for k in ("initial_steps", "round_steps", "rounds", "chunk_steps",
                                      "exploration", "planning_precision")})
    device_list = sharding.resolve_devices(args.devices, config.num_envs, "num_envs")
  except ValueError as err:
    parser.error(str(err))
  explorer = explore.Explorer(config, devices=device_list)
  devices = len(device_list)
  walls, summaries = [], []
  for attempt in range(2):
    with tempfile.TemporaryDirectory() as tmp:
      start = time.perf_counter()
      summaries.append(explore.run(config, pathlib.Path(tmp), resume=False,
                                   progress_bar=False, explorer=explorer, devices=devices))
      walls.append(time.perf_counter() - start)
  timed = summaries[1]
  row = {"transitions": timed["transitions"], "num_envs": config.num_envs, "devices": devices,
         "planning_precision": explorer.planning_precision,
         "collect_s": timed["wall_s"]["collect_s"], "fit_s": timed["wall_s"]["fit_s"],
         "total_s": walls[1], "compile_s": walls[0] - walls[1],
         "transitions_per_s": timed["transitions"] / walls[1]}
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}; "
        f"{config.exploration}, model {config.model.num_members} x {config.model.hidden_sizes}, "
        f"CEM {config.planner.cem_preset}")
  print_table([row], [("transitions", "transitions", "d"), ("num_envs", "robots", "d"),
                      ("devices", "devices", "d"), ("planning_precision", "planning", "s"),
                      ("collect_s", "collect s", ".1f"), ("fit_s", "fit s", ".1f"),
                      ("total_s", "total s", ".1f"), ("compile_s", "compile s", ".1f"),
                      ("transitions_per_s", "transitions/s", ",.0f")])
  print(json.dumps({"benchmark": "explore_e2e", **info, "config": dataclasses.asdict(config),
                    "row": row, "summary": timed}))


if __name__ == "__main__":
  main()
