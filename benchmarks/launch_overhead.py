"""The launch floor of a single plan: a chain of K tiny dependent kernels, timed as a plan is.

A single CEM plan on a GPU is ~75-135 small kernels in one XLA program (``cem_latency.py
--profile`` counts them). This times programs of K dependent [200, 16] x [16, 16] matmul +
tanh steps (each its own kernel: an optimisation barrier keeps XLA from fusing them), for each
K in ``--kernels``: a call waited for one by one (median), the time until the call returns
(the host's share: argument handling, kernel or CUDA-graph launch), and a call's time when
calls are dispatched back to back (the device's). Its GPU work is negligible, so what a plan of K
kernels cannot beat on this machine is the ``median ms`` of the same K here. Run it beside
``cem_latency.py`` with the same XLA_FLAGS to compare.

Prints a table, then one JSON line.
  python benchmarks/launch_overhead.py                        # K in {1, 10, 75, 135}
  python benchmarks/launch_overhead.py --loop                 # the same as a while loop
  XLA_FLAGS=--xla_gpu_enable_command_buffer= python benchmarks/launch_overhead.py   # no CUDA graphs
"""

from __future__ import annotations

import argparse
import json

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp

from mpvic_jax.jobs.benchmarking import (
  compile_timed,
  device_info,
  print_table,
  time_calls,
  time_pipelined,
)


def chain(k, loop=False):
  """K dependent kernels: straight-line code, or (``loop``) a ``lax.fori_loop`` of K iterations
  of one kernel (an XLA while loop: on the host each iteration, or a CUDA-graph conditional
  node with ``XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL``)."""
  step = lambda x, w: jax.lax.optimization_barrier(jnp.tanh(x @ w))

  def run(x, w):
    if loop:
      return jax.lax.fori_loop(0, k, lambda _, x: step(x, w), x)
    for _ in range(k):
      x = step(x, w)
    return x
  return run


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--kernels", nargs="+", type=int, default=[1, 10, 75, 135])
  parser.add_argument("--repeats", type=int, default=100)
  parser.add_argument("--loop", action="store_true",
                      help="the K kernels as a while loop of one (lax.fori_loop), not unrolled")
  args = parser.parse_args()
  if args.repeats < 1 or min(args.kernels) < 1:
    parser.error("--repeats and --kernels must be >= 1")
  x = jax.device_put(jnp.ones((200, 16), jnp.float32))
  w = jax.device_put(jax.random.normal(jax.random.PRNGKey(0), (16, 16)) * 0.1)
  rows = []
  for k in args.kernels:
    compiled, compile_s = compile_timed(chain(k, args.loop), x, w)
    timing = time_calls(compiled, (x, w), args.repeats)
    pipelined = time_pipelined(compiled, (x, w), max(2, args.repeats // 2))
    rows.append({"kernels": k, "loop": args.loop, "compile_s": compile_s,
                 "median_ms": 1e3 * timing["median_s"],
                 "p90_ms": 1e3 * timing["p90_s"], "dispatch_ms": 1e3 * timing["dispatch_median_s"],
                 "pipelined_ms": 1e3 * pipelined,
                 "median_us_per_kernel": 1e6 * timing["median_s"] / k})
    print(rows[-1], flush=True)
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}; "
        f"XLA_FLAGS={info['xla_flags']!r}")
  print_table(rows, [("kernels", "kernels", "d"), ("compile_s", "compile s", ".2f"),
                     ("median_ms", "median ms", ".3f"), ("p90_ms", "p90 ms", ".3f"),
                     ("dispatch_ms", "dispatch ms", ".3f"), ("pipelined_ms", "pipelined ms", ".3f"),
                     ("median_us_per_kernel", "us/kernel", ".2f")])
  print(json.dumps({"benchmark": "launch_overhead", **info, "rows": rows}))


if __name__ == "__main__":
  main()
