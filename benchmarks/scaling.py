"""Multi-device scaling of exploration: transitions/s and CEM plans/s for 1, 2, 4, 8 devices.

For each device count D (``--devices``, those the host has): the robots (``--num-envs``, divisible
by every D) are sharded over D devices (``ExploreState.sharded``) and one jitted curiosity chunk
(``--chunk-steps`` env steps, each a batched exploration plan and an env step) is timed, median of
``--repeats`` calls after a warm-up call that compiles (compile time reported apart); so is the
batched exploration planner alone (``MPVICPlanner.plan_batch``, one plan per robot). Scaling
efficiency = rate(D) / (D x rate(1)), of the chunk's transitions/s. The model is a freshly
initialised ensemble of the default size for the backend (planning cost does not depend on its
weights).

Prints a table, then one JSON line.
  python benchmarks/scaling.py --num-envs 4096 --devices 1 2 4 8          # a multi-GPU host
  XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/scaling.py --num-envs 8 \\
      --devices 1 2 4 --chunk-steps 1 --repeats 2                          # CPU smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax

from mpvic_jax import platform, sharding
from mpvic_jax.jobs import explore
from mpvic_jax.jobs.benchmarking import compile_timed, device_info, print_table, time_calls
from mpvic_jax.planning import mpc
from mpvic_jax.sim.env import EnvConfig


def main():
  defaults = explore.ExploreConfig.default_for(platform.backend())
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--num-envs", type=int, default=defaults.num_envs)
  parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
  parser.add_argument("--chunk-steps", type=int, default=defaults.chunk_steps)
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  counts = [d for d in args.devices if d <= len(jax.devices())]
  if not counts or args.repeats < 1 or args.chunk_steps < 1:
    parser.error(f"need --repeats, --chunk-steps >= 1 and a device count <= {len(jax.devices())}")
  try:
    config = dataclasses.replace(defaults, env=EnvConfig(num_envs=args.num_envs),
                                 chunk_steps=args.chunk_steps, initial_steps=args.chunk_steps,
                                 round_steps=args.chunk_steps,
                                 model=dataclasses.replace(defaults.model, batch_size=1))
    for d in counts:
      sharding.resolve_devices(d, config.num_envs, "num_envs")
  except ValueError as err:
    parser.error(str(err))

  explorer = explore.Explorer(config)
  base = explore.initial_state(explorer)
  rows = []
  for d in counts:
    devices = sharding.resolve_devices(d, config.num_envs, "num_envs")
    explorer = explore.Explorer(config, devices=devices)
    state = base.sharded(devices)

    def plan_batch(model, plan_state, obs, force, target, key):  # the chunk's planner call
      cost_params = mpc.ExplorationCostParams(output_scale=model.normaliser.target_std ** 2)
      return explorer.planner.plan_batch(model, plan_state, obs, force, target, cost_params, key,
                                         devices=explorer.devices)

    fn = explorer._curious_chunk  # pylint: disable=protected-access
    call_args = (state.model, state.env, state.plan, state.buffer, state.key)
    compiled, compile_s = compile_timed(fn, *call_args)
    timing = time_calls(compiled, call_args, args.repeats)
    transitions = config.num_envs * config.chunk_steps
    plan_args = (state.model, state.plan, state.env.obs, state.env.force, state.env.target,
                 state.key)
    compiled_plan, _ = compile_timed(plan_batch, *plan_args)
    plan_timing = time_calls(compiled_plan, plan_args, args.repeats)
    rows.append({"devices": d, "num_envs": config.num_envs, "compile_s": compile_s,
                 "median_s": timing["median_s"],
                 "transitions_per_s": transitions / timing["median_s"],
                 "plans_per_s": config.num_envs / plan_timing["median_s"]})
    print(rows[-1], flush=True)
  single = rows[0]["transitions_per_s"] / rows[0]["devices"]
  for row in rows:
    row["efficiency"] = row["transitions_per_s"] / (row["devices"] * single)
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}) x {len(jax.devices())}, "
        f"jax {info['jax']}; "
        f"model {config.model.num_members} x {config.model.hidden_sizes}, "
        f"CEM {config.planner.cem_preset}, "
        f"planning {explorer.planning_precision}")
  print_table(rows, [("devices", "devices", "d"), ("num_envs", "robots", "d"),
                     ("compile_s", "compile s", ".1f"), ("median_s", "chunk s", ".3f"),
                     ("transitions_per_s", "transitions/s", ",.0f"),
                     ("plans_per_s", "plans/s (planner alone)", ",.0f"),
                     ("efficiency", "efficiency", ".2f")])
  print(json.dumps({"benchmark": "scaling", **info, "rows": rows,
                    "planning_precision": explorer.planning_precision,
                    "chunk_steps": config.chunk_steps}))


if __name__ == "__main__":
  main()
