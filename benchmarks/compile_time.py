"""Compile time and run time of each jitted piece of the main job (``python -m mpvic_jax.explore``).

On a GPU the main job at its default scale is dominated by XLA compilation, so this reports, for
the backend's default ``ExploreConfig`` (or the sizes given), every program the job compiles:
the random-trial chunk (env rollout), the curiosity chunk (batched exploration plan + env step,
scanned), the batched exploration plan alone, the fit's two programs (split + normaliser +
bootstrap; one epoch + holdout scoring) at the first fit's size padded to the run's budget, and
one single tracking plan (the evaluation planner, simulation preset,
TS-inf P = 5). Compile = ``jit(...).lower(...).compile()`` wall time; run = median of
``--repeats`` calls after a warm-up. ``--unroll`` chooses how the CEM loops are compiled.
Run it twice with ``JAX_COMPILATION_CACHE_DIR`` set to see the persistent cache's effect.

Prints a table, then one JSON line.
  python benchmarks/compile_time.py
  python benchmarks/compile_time.py --unroll false --num-envs 4096
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import platform
from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.jobs import explore, heldout
from mpvic_jax.jobs.benchmarking import compile_timed, device_info, print_table, time_calls
from mpvic_jax.planning import cem, mpc, presets
from mpvic_jax.sim.env import EnvConfig

UNROLL = {"auto": None, "true": True, "false": False}


def main():
  defaults = explore.ExploreConfig.default_for(platform.backend())
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--num-envs", type=int, default=defaults.num_envs)
  parser.add_argument("--chunk-steps", type=int, default=defaults.chunk_steps)
  parser.add_argument("--unroll", default="auto", choices=list(UNROLL),
                      help="CEM iteration/horizon loops: auto (unrolled on accelerators)")
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  if args.repeats < 1:
    parser.error("--repeats must be >= 1")
  try:
    config = dataclasses.replace(defaults, env=EnvConfig(num_envs=args.num_envs),
                                 chunk_steps=args.chunk_steps, initial_steps=args.chunk_steps,
                                 round_steps=args.chunk_steps)
  except ValueError as err:
    parser.error(str(err))
  unroll = UNROLL[args.unroll]
  env_config = config.env
  explorer = explore.Explorer(config)
  explorer.planner = mpc.MPVICPlanner(  # before the chunk is first traced
      explorer.ensemble, mpc.exploration_cost,
      dataclasses.replace(explorer.planner.config, cem=dataclasses.replace(
          explorer.planner.config.cem, unroll=unroll)))
  env, ensemble, planner = explorer.env, explorer.ensemble, explorer.planner
  keys = jax.random.split(jax.random.PRNGKey(0), 9)
  model = ensemble.init(keys[0])
  env_state = env.reset_batch(keys[1], config.num_envs)
  plan_state = jax.tree.map(lambda a: jnp.broadcast_to(a, (config.num_envs, *a.shape)),
                            planner.init())
  buf = buffer_lib.create(4 * config.num_envs * config.chunk_steps)
  rows = []

  def measure(what, fn, *fargs):
    compiled, compile_s = compile_timed(fn, *fargs)
    timing = time_calls(compiled, fargs, args.repeats)
    rows.append({"what": what, "compile_s": compile_s, "run_ms": 1e3 * timing["median_s"]})
    print(rows[-1], flush=True)
    return compiled(*fargs)

  start = time.perf_counter()
  heldout.heldout_sets(config)
  rows.append({"what": "held-out sets (compile + run, all)", "compile_s": None,
               "run_ms": 1e3 * (time.perf_counter() - start)})
  print(rows[-1], flush=True)
  _, buf_filled, _ = measure("random-trial chunk (env rollout)", explorer.random_chunk,
                             env_state, buf, keys[2])
  measure("curiosity chunk (plan_batch + env step, scanned)", explorer.curious_chunk,
          model, env_state, plan_state, buf, keys[3])
  cost_params = mpc.ExplorationCostParams(output_scale=model.normaliser.target_std ** 2)
  measure("exploration plan_batch alone", planner.plan_batch, model, plan_state, env_state.obs,
          env_state.force, env_state.target, cost_params, keys[4])
  measure("env step_batch alone", env.step_batch, env_state,
          jnp.full((config.num_envs, 3), 500.0, jnp.float32))

  # The fit's two programs, at the data size of the first fit padded to the run's capacity
  # (``ProbabilisticEnsemble.fit(..., capacity=config.budget)`` compiles each once per run).
  data = buffer_lib.to_dataset(buf_filled)
  n = len(data.inputs)
  n_hold = jnp.int32(ensemble.config.holdout_size(n))
  padded = jax.tree.map(lambda a: jnp.asarray(np.pad(a, ((0, config.budget - n), (0, 0)))), data)
  train, hold, normaliser, bootstrap = measure(
      f"fit: split + normaliser + bootstrap ({config.budget} rows)", ensemble._prepare_fit,
      padded, jnp.int32(n), n_hold, keys[5], keys[6])
  model = model.replace(normaliser=normaliser)
  inf = jnp.full(ensemble.num_members, jnp.inf, jnp.float32)
  measure(f"fit: one epoch + holdout scoring ({n} of {config.budget} rows)",
          ensemble._fit_epoch, model, (model.params, inf, inf), train, bootstrap,
          jnp.int32(n) - n_hold, hold, n_hold, keys[7])

  tracking = mpc.MPVICPlanner(ensemble, mpc.tracking_cost, mpc.PlannerConfig(
      cem=dataclasses.replace(presets.PlannerSettings().cem_config(env_config), unroll=unroll),
      particles=5))
  measure("single tracking plan (simulation preset, P = 5)", tracking.plan, model,
          tracking.init(), env_state.obs[0], env_state.force[0], env_state.target[0],
          mpc.TrackingCostParams(), keys[8])

  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}; "
        f"{config.num_envs} robots, chunk {config.chunk_steps} steps, model "
        f"{config.model.num_members} x {config.model.hidden_sizes}, "
        f"CEM {config.planner.cem_preset}, unroll "
        f"{args.unroll} (-> {cem.CEMConfig(unroll=unroll).unroll_loops})")
  print_table(rows, [("what", "what", "s"), ("compile_s", "compile s", ".1f"),
                     ("run_ms", "run ms", ".1f")])
  total = sum(r["compile_s"] for r in rows if r["compile_s"] is not None)
  print(json.dumps({"benchmark": "compile_time", **info, "unroll": args.unroll,
                    "config": dataclasses.asdict(config), "rows": rows,
                    "compile_s_total": total}))


if __name__ == "__main__":
  main()
