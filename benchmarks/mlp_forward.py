"""Time of one forward pass of the PE model at planning shapes: XLA's bf16 path vs the fused kernel.

A CEM plan is a chain of dependent forward passes, so each shape is timed as 50 chained passes
inside one jitted, unrolled loop (each pass's input depends on the previous output, as in a
rollout); the table reports the median time of the chain / 50 after a warm-up (compile time
apart). Shapes, rows per member of the 5 x 3 x 256 model:
  * sim:     800 rows a member (simulation preset, P = 20: 200 sequences x 4 particles);
  * real:    256 rows a member (real-robot preset, P = 20);
  * batched: 204 800 rows seen by every member (exploration planning of 1 024 robots, 'mean'
             propagation).
``--rollout`` times the whole-horizon TS-inf kernel (``fused_mlp.rollout``, H = 5) instead, at
the single-plan shapes (sim, real and sim-p1: 40 rows a member), as a chain of 10 dependent
rollouts (one per CEM iteration), reported per model step, against XLA's bf16 step-by-step
rollout (``mpc.MPVICPlanner.rollout_ts_inf``); with ``--sweep`` over block rows, warps and stages.
``--sweep`` also times a grid of kernel settings (block rows, chunk, warps, stages) per shape;
the defaults of ``mpvic_jax.model.fused_mlp`` came from it. Each row's error is the largest |Δ mean|
of its first pass against XLA's bf16 (normalised units). Needs a GPU for the kernel (elsewhere the
interpreter would be timed, so the script refuses).

Prints a table, then one JSON line.
  python benchmarks/mlp_forward.py
  python benchmarks/mlp_forward.py --shapes sim real --sweep
  python benchmarks/mlp_forward.py --rollout --sweep
"""

from __future__ import annotations

import argparse
import itertools
import json

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp

from mpvic_jax.jobs.benchmarking import compile_timed, device_info, print_table, time_calls
from mpvic_jax.model import fused_mlp
from mpvic_jax.model.dataset import Normaliser
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.planning import mpc

SHAPES = {"sim": (5, 800, 15), "real": (5, 256, 15), "batched": (1, 204_800, 15)}
ROLLOUT_SHAPES = {"sim": (5, 800), "real": (5, 256), "sim-p1": (5, 40)}  # (members, rows each)
CHAIN = 50
ROLLOUT_CHAIN, HORIZON = 10, 5


def chained(forward):
  """jit of CHAIN dependent passes x -> x + 1e-3 mean-of-output (first 12 outputs, padded)."""
  def run(params, x):
    def body(_, x):
      out = forward(params, x)[..., :12]
      if x.shape[0] == 1:
        out = jnp.mean(out, axis=0, keepdims=True)
      return x + 1e-3 * jnp.pad(out, ((0, 0), (0, 0), (0, x.shape[-1] - 12)))
    return jax.lax.fori_loop(0, CHAIN, body, x, unroll=True)
  return run


def time_forward(forward, params, x, repeats):
  compiled, compile_s = compile_timed(chained(forward), params, x)
  timing = time_calls(compiled, (params, x), repeats)
  return {"us_per_forward": 1e6 * timing["median_s"] / CHAIN, "compile_s": compile_s}


def chained_rollout(rollout):
  """jit of ROLLOUT_CHAIN dependent rollouts: each starts from 1e-3 x the last one's end."""
  def run(state, obs, stiffness, force, target, noise):
    def body(_, obs):
      return obs + 1e-3 * rollout(state, obs, stiffness, force, target, noise)[-1]
    return jax.lax.fori_loop(0, ROLLOUT_CHAIN, body, obs, unroll=True)
  return run


def rollout_rows(state, args, repeats):
  """Rows of the ``--rollout`` table for one shape: XLA bf16, the kernel with its defaults and,
  with ``args.sweep``, a settings grid; µs per model step."""
  xla = mpc.MPVICPlanner(ProbabilisticEnsemble(EnsembleConfig(matmul_precision="bf16")),
                         mpc.tracking_cost)
  rows = []
  for shape in args.shapes:
    b, n = ROLLOUT_SHAPES[shape]
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    obs = 0.01 * jax.random.normal(keys[0], (b, n, 6))
    stiffness = jax.random.uniform(keys[1], (HORIZON, b, n, 3), maxval=3000.0)
    force, target = jnp.zeros((HORIZON, b, n, 3)), jnp.zeros((HORIZON, b, n, 3))
    noise = jax.random.normal(keys[2], (HORIZON, b, n, 6))
    inputs = (state, obs, stiffness, force, target, noise)
    settings = [("XLA bf16 (step by step)", xla.rollout_ts_inf),
                ("fused rollout (defaults)",
                 lambda st, *a: fused_mlp.rollout(st.params, st.normaliser, *a))]
    if args.sweep:
      for r, warps, stages in itertools.product((16, 32, 64, 128), (4, 8), (2, 3)):
        settings.append((f"rows {r} warps {warps} stages {stages}",
                         lambda st, *a, r=r, w=warps, s=stages: fused_mlp.rollout(
                             st.params, st.normaliser, *a, block_rows=r, num_warps=w,
                             num_stages=s)))
    reference = xla.rollout_ts_inf(*inputs)
    motion = jnp.max(jnp.abs(reference - obs))
    for name, rollout in settings:
      error = float(jnp.max(jnp.abs(rollout(*inputs) - reference)) / motion)
      compiled, compile_s = compile_timed(chained_rollout(rollout), *inputs)
      timing = time_calls(compiled, inputs, repeats)
      rows.append({"shape": shape, "path": name, "error": error, "compile_s": compile_s,
                   "us_per_forward": 1e6 * timing["median_s"] / (ROLLOUT_CHAIN * HORIZON)})
      print(rows[-1], flush=True)
  return rows


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--shapes", nargs="+", choices=sorted({*SHAPES, *ROLLOUT_SHAPES}),
                      help=f"default: {list(SHAPES)}; with --rollout {list(ROLLOUT_SHAPES)}")
  parser.add_argument("--rollout", action="store_true",
                      help="time the whole-horizon TS-inf kernel (fused_mlp.rollout)")
  parser.add_argument("--sweep", action="store_true", help="also time a grid of kernel settings")
  parser.add_argument("--repeats", type=int, default=30)
  args = parser.parse_args()
  if args.repeats < 1:
    parser.error("--repeats must be >= 1")
  if not fused_mlp.available():
    parser.error("the fused kernel needs a GPU backend (here it would run interpreted)")
  shapes = ROLLOUT_SHAPES if args.rollout else SHAPES
  args.shapes = args.shapes or list(shapes)
  if not set(args.shapes) <= set(shapes):
    parser.error(f"--shapes {args.shapes}: {'with' if args.rollout else 'without'} --rollout "
                 f"choose from {list(shapes)}")

  xla = ProbabilisticEnsemble(EnsembleConfig(matmul_precision="bf16"))
  params = xla.init(jax.random.PRNGKey(0)).params

  def xla_forward(params, x):
    x = jnp.broadcast_to(x, (xla.num_members, *x.shape[1:]))
    return jnp.concatenate(xla.network.apply(params, x), axis=-1)

  if args.rollout:  # inputs at the scale of the data: s ~ 1 cm, cm/s; K ~ 1 000 N/m; Δs ~ 1 mm
    scale = jnp.array([0.01] * 6 + [1000.0] * 3 + [1.0] * 3 + [0.01] * 3)
    state = xla.init(jax.random.PRNGKey(0)).replace(normaliser=Normaliser(
        jnp.zeros(15).at[6:9].set(1500.0), scale, jnp.zeros(6), jnp.full(6, 1e-3)))
    return report(rollout_rows(state, args, args.repeats),
                  f"{ROLLOUT_CHAIN} chained {HORIZON}-step rollouts, µs per step; error: max "
                  "|Δ state| / max |motion|")
  rows = []
  for shape in args.shapes:
    x = jax.random.normal(jax.random.PRNGKey(1), SHAPES[shape])
    repeats = max(3, args.repeats // 6) if shape == "batched" else args.repeats
    reference = xla_forward(params, x)[..., :6]
    rows.append({"shape": shape, "path": "XLA bf16", "error": 0.0,
                 **time_forward(xla_forward, params, x, repeats)})
    print(rows[-1], flush=True)
    settings = [("fused (defaults)", fused_mlp.forward)]
    if args.sweep:
      block_rows = (64, 128) if shape == "batched" else (16, 32, 64)
      for r, chunk, warps, stages in itertools.product(block_rows, (32, 64), (4, 8), (1, 3)):
        settings.append((f"rows {r} chunk {chunk} warps {warps} stages {stages}",
                         lambda p, x, r=r, c=chunk, w=warps, s=stages: fused_mlp.apply(
                             p, x, block_rows=r, chunk=c, num_warps=w, num_stages=s)))
    for name, forward in settings:
      error = float(jnp.max(jnp.abs(forward(params, x)[..., :6] - reference)))
      rows.append({"shape": shape, "path": name, "error": error,
                   **time_forward(forward, params, x, repeats)})
      print(rows[-1], flush=True)

  report(rows, f"{CHAIN} chained passes")


def report(rows, what):
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}; model 5 x 3 x 256, "
        f"{what}")
  print_table(rows, [("shape", "shape", "s"), ("path", "path", "s"),
                     ("us_per_forward", "µs / pass", ".1f"), ("compile_s", "compile s", ".1f"),
                     ("error", "max |Δ| vs XLA", ".2e")])
  print(json.dumps({"benchmark": "mlp_forward", **info, "what": what, "rows": rows}))


if __name__ == "__main__":
  main()
