"""Simulation throughput of the impedance env, against MuJoCo's C engine.

For each backend, env count N and ``--envs`` setting (``default``: the Panda under the VIC, one
env step = 10 VIC updates x 5 physics steps of 2 ms; ``vic-5hz``: the same at the robot's 5 Hz,
today's ``--env-dt 0.2`` prior; ``robot-fr3``: ``env_config.robot_prior('fr3')``, the FR3 under
franky's law, one 5 Hz env step = 200 ticks of 1 ms) it times ``jit(env.rollout)`` over
``--steps`` env steps with random stiffness and the random force/target excitation: compile time
apart, a warm-up call, then the median of ``--repeats`` calls with ``block_until_ready`` inside the
timed region. In the same run it times the peer, ``mujoco.rollout`` on all cores (open loop,
constant control) on the same scene, and optionally plain ``vmap(mjx.step)`` without the VIC (the
MJX floor).

Prints a table, then one JSON line with every figure.
  python benchmarks/env_throughput.py --backend c --sizes 1 64 1024
  python benchmarks/env_throughput.py --backend mjx --sizes 1 64 1024 4096 16384 --open-loop
  python benchmarks/env_throughput.py --backend c --sizes 64 200 --envs vic-5hz robot-fr3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
from mujoco import mjx

from mpvic_jax import platform as platform_lib
from mpvic_jax.jobs.benchmarking import time_calls
from mpvic_jax.sim import robot
from mpvic_jax.sim.env import EnvConfig, ImpedanceEnv, Physics
from mpvic_jax.sim.env_config import robot_prior

ENVS = {"default": {}, "vic-5hz": {"env_dt": 0.2}, "robot-fr3": robot_prior("fr3")}


def bench_env(backend, num_envs, steps, repeats, solver, seed=0, envs="default"):
  config = EnvConfig(num_envs=num_envs, **ENVS[envs])
  env = ImpedanceEnv(dataclasses.replace(config, physics=dataclasses.replace(
      config.physics, backend=backend, solver_iterations=solver[0], ls_iterations=solver[1])))
  key_reset, key_k = jax.random.split(jax.random.PRNGKey(seed))
  state = env.reset_batch(key_reset)
  stiffness = jax.random.uniform(key_k, (steps, num_envs, 3), minval=0.0, maxval=3000.0)
  start = time.perf_counter()
  compiled = jax.jit(env.rollout).lower(state, stiffness).compile()
  compile_s = time.perf_counter() - start
  median = time_calls(compiled, (state, stiffness), repeats)["median_s"]
  physics_steps = num_envs * steps * env.config.control_steps * env.config.substeps
  return dict(kind=f"env[{env.backend}] {envs} solver {solver[0]}/{solver[1]}",
              num_envs=num_envs, compile_s=compile_s,
              median_s=median, physics_steps_per_s=physics_steps / median,
              env_steps_per_s=num_envs * steps / median)


def bench_mjx_open_loop(num_envs, physics_steps, repeats, solver):
  model = robot.load_model(solver_iterations=solver[0], ls_iterations=solver[1])
  mx = mjx.put_model(model)
  qpos = jnp.tile(jnp.asarray(robot.home_qpos(model), jnp.float32), (num_envs, 1))
  data = jax.vmap(lambda q: mjx.make_data(model).replace(qpos=q))(qpos)
  step = lambda d: jax.lax.fori_loop(0, physics_steps, lambda _, x: mjx.step(mx, x), d)
  start = time.perf_counter()
  compiled = jax.jit(jax.vmap(step)).lower(data).compile()
  compile_s = time.perf_counter() - start
  median = time_calls(compiled, (data,), repeats)["median_s"]
  return dict(kind=f"mjx open loop (no VIC) solver {solver[0]}/{solver[1]}", num_envs=num_envs,
              compile_s=compile_s,
              median_s=median, physics_steps_per_s=num_envs * physics_steps / median,
              env_steps_per_s=num_envs * physics_steps / 50 / median)


def bench_c_peer(num_envs, physics_steps, repeats, threads):
  model = robot.load_model()
  data = mujoco.MjData(model)
  data.qpos[:] = robot.home_qpos(model)
  mujoco.mj_forward(model, data)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
  state0 = np.empty(mujoco.mj_stateSize(model, spec))
  mujoco.mj_getState(model, data, state0, spec)
  initial = np.tile(state0, (num_envs, 1))
  control = np.tile(data.qfrc_bias[:model.nu], (num_envs, physics_steps, 1))  # gravity hold
  datas = [mujoco.MjData(model) for _ in range(threads)]
  out = np.empty((num_envs, physics_steps, state0.size))
  with mujoco.rollout.Rollout(nthread=threads) as roller:
    roller.rollout(model, datas, initial, control, state=out)  # warm-up
    times = []
    for _ in range(repeats):
      start = time.perf_counter()
      roller.rollout(model, datas, initial, control, state=out)
      times.append(time.perf_counter() - start)
  median = statistics.median(times)
  return dict(kind=f"C engine rollout ({threads} threads, open loop)", num_envs=num_envs,
              compile_s=0.0, median_s=median,
              physics_steps_per_s=num_envs * physics_steps / median,
              env_steps_per_s=num_envs * physics_steps / 50 / median)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--backend", nargs="+", default=["auto"], choices=["auto", "mjx", "c"])
  parser.add_argument("--sizes", nargs="+", type=int, default=[1, 64, 1024])
  parser.add_argument("--envs", nargs="+", default=["default"], choices=list(ENVS),
                      help="env settings timed side by side (see the module doc)")
  parser.add_argument("--mjx-max-envs-on-cpu", type=int, default=16,
                      help="skip larger MJX sizes on a CPU-only JAX (MJX is pathologically slow "
                           "there; see docs/journal/speed.md)")
  parser.add_argument("--steps", type=int, default=5, help="env steps per timed call")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--open-loop", action="store_true", help="also time vmap(mjx.step)")
  parser.add_argument("--solver-iterations", type=int, default=Physics.solver_iterations,
                      help="MuJoCo solver iterations (default: EnvConfig's)")
  parser.add_argument("--ls-iterations", type=int, default=Physics.ls_iterations,
                      help="MuJoCo line-search iterations (default: EnvConfig's)")
  parser.add_argument("--no-peer", action="store_true", help="skip the C-engine peer")
  parser.add_argument("--peer-steps", type=int, default=200,
                      help="physics steps per env in the C-engine peer call")
  args = parser.parse_args()
  for name in ("steps", "repeats", "peer_steps", "solver_iterations", "ls_iterations"):
    if getattr(args, name) < 1:
      parser.error(f"--{name.replace('_', '-')} must be >= 1")
  if min(args.sizes) < 1:
    parser.error("--sizes must all be >= 1")

  on_cpu = platform_lib.is_cpu()
  threads = os.cpu_count() or 1
  solver = (args.solver_iterations, args.ls_iterations)
  rows = []
  for n in args.sizes:
    for backend in args.backend:
      resolved = ("c" if on_cpu else "mjx") if backend == "auto" else backend
      if resolved == "mjx" and on_cpu and n > args.mjx_max_envs_on_cpu:
        continue
      steps = 1 if (resolved == "mjx" and on_cpu) else args.steps
      for envs in args.envs:
        rows.append(bench_env(resolved, n, steps, args.repeats if steps > 1 else 2, solver,
                              envs=envs))
        print(rows[-1], flush=True)
    if args.open_loop and not (on_cpu and n > args.mjx_max_envs_on_cpu):
      rows.append(bench_mjx_open_loop(n, 50, args.repeats, solver))
      print(rows[-1], flush=True)
    if not args.no_peer:
      rows.append(bench_c_peer(n, args.peer_steps, args.repeats, threads))
      print(rows[-1], flush=True)

  device = jax.devices()[0]
  print(f"\nDevice: {device.device_kind} ({platform_lib.backend()}), {threads} CPU threads, "
        f"jax {jax.__version__}, mujoco {mujoco.__version__}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS')}")
  header = (f"{'what':62s} {'N':>6s} {'compile s':>10s} {'physics steps/s':>16s} "
            f"{'env steps/s':>12s}")
  print(header)
  print("-" * len(header))
  for r in rows:
    print(f"{r['kind']:62s} {r['num_envs']:6d} {r['compile_s']:10.1f} "
          f"{r['physics_steps_per_s']:16,.0f} {r['env_steps_per_s']:12,.0f}")
  print(json.dumps({"benchmark": "env_throughput", "device": device.device_kind,
                    "platform": platform_lib.backend(), "cpu_threads": threads,
                    "host": platform.node(), "rows": rows}))


if __name__ == "__main__":
  main()
