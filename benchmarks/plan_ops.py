"""How many XLA ops a single plan compiles to: a proxy for its GPU kernels, countable anywhere.

A single plan on a GPU costs about 3 µs of host launch per kernel on top of its GPU time
(docs/journal/speed.md, "Where the host time of a single plan goes"), so fewer ops is the lever; a
GPU is not always at hand to count kernels (``cem_latency.py --profile``). This compiles
``MPVICPlanner.plan`` for each preset on the default backend with the CEM iterations unrolled
(``CEMConfig(unroll=True)``, as on a GPU) and counts the ops of the compiled entry computation
by kind (on a CPU: fusions, copies, ...). ``--opaque-rollout`` replaces the TS-inf rollout by one
``jax.pure_callback`` (what the fused rollout kernel is on a GPU: one op), so that only the
CEM's and the cost's own ops remain; ``--fused`` plans as a 'bf16-fused' model does on a GPU
(``fused_mlp.rollout``: the kernel's padded layout, its input and output reshaping) with only the
Pallas call itself replaced by one such op. Counts of one backend compare only with the same
backend.

Prints a table, then one JSON line.
  python benchmarks/plan_ops.py                      # simulation and real-robot presets, P = 20
  python benchmarks/plan_ops.py --opaque-rollout
  python benchmarks/plan_ops.py --fused
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import re

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.model import fused_mlp
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.planning import cem, mpc

PRESETS = {"simulation P=20": cem.CEMConfig.simulation, "real-robot P=20": cem.CEMConfig.real_robot}


def entry_op_counts(hlo_text: str) -> collections.Counter:
  """Ops of the ENTRY computation of an HLO module's text, by opcode."""
  entry = hlo_text[hlo_text.index("\nENTRY"):]
  entry = entry[:entry.index("\n}")]
  counts = collections.Counter()
  for line in entry.splitlines()[1:]:
    match = re.search(r"= \S+ ([a-z][\w-]*)\(", line)
    if match:
      counts[match.group(1)] += 1
  return counts


def opaque_op(shape: tuple[int, ...], *operands) -> jax.Array:
  """One op XLA cannot look into (a ``jax.pure_callback``) that reads ``operands`` and returns
  float32 zeros of ``shape``: the stand-in for a kernel."""
  return jax.pure_callback(lambda *_: np.zeros(shape, np.float32),
                           jax.ShapeDtypeStruct(shape, jnp.float32), *operands)


def opaque_rollout(model_params, obs, stiffness, force, target, noise):
  """A stand-in for the TS-inf rollout as one op (zeros of the states' shape, (H, B, n, 6))."""
  del model_params, force, target
  return opaque_op(noise.shape, obs, stiffness, noise)


def opaque_kernel(params, normaliser, obs, inputs, noise, **settings):
  """A stand-in for ``fused_mlp._rollout_call`` (the Pallas call) as one op: zeros of its output
  shape, (B, H_p, n, W)."""
  del params, normaliser, settings
  return opaque_op(inputs.shape, obs, inputs, noise)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--opaque-rollout", action="store_true",
                      help="the rollout as one opaque op: count the CEM's and the cost's ops")
  parser.add_argument("--fused", action="store_true",
                      help="plan through fused_mlp.rollout as on a GPU, its Pallas call one op")
  args = parser.parse_args()
  if args.opaque_rollout and args.fused:
    parser.error("--opaque-rollout and --fused are two different stand-ins: choose one")
  if args.fused:
    fused_mlp.available = lambda: True
    fused_mlp._rollout_call = opaque_kernel
  ensemble = ProbabilisticEnsemble(EnsembleConfig(
      matmul_precision="bf16-fused" if args.fused else EnsembleConfig.matmul_precision))
  model_state = ensemble.init(jax.random.PRNGKey(1))
  rows = []
  for name, preset in PRESETS.items():
    config = mpc.PlannerConfig(cem=dataclasses.replace(preset(), unroll=True), particles=20)
    planner = mpc.MPVICPlanner(ensemble, mpc.tracking_cost, config)
    if args.opaque_rollout:
      planner.rollout_ts_inf = opaque_rollout
    zeros = jnp.zeros(3)
    compiled = jax.jit(planner.plan).lower(model_state, planner.init(), jnp.zeros(6), zeros, zeros,
                                           mpc.TrackingCostParams(),
                                           jax.random.PRNGKey(0)).compile()
    counts = entry_op_counts(compiled.as_text())
    rows.append({"what": name, "opaque_rollout": args.opaque_rollout, "fused": args.fused,
                 "ops": sum(counts.values()), "fusions": counts["fusion"],
                 "copies": counts["copy"], "by_kind": dict(counts.most_common())})
    print(rows[-1], flush=True)
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}")
  print_table(rows, [("what", "what", "s"), ("ops", "ops", "d"), ("fusions", "fusions", "d"),
                     ("copies", "copies", "d")])
  print(json.dumps({"benchmark": "plan_ops", **info, "rows": rows}))


if __name__ == "__main__":
  main()
