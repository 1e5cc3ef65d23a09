"""Latency of one deep-MPVIC plan and throughput of batched exploration planning, vs the FLOP floor.

Model: the default PE ensemble (5 x 3 x 256), briefly fitted on ideal-impedance data so its cost
landscape is a real one. For each matmul precision (``--precision``):
  * latency (median / p90 over ``--repeats`` calls after a warm-up; compile time apart) of one
    ``MPVICPlanner.plan`` for the simulation preset with P = 20 and P = 1 (TS-inf) and the
    real-robot preset with P = 20, tracking cost (eq. (7));
  * throughput (plans/s) of ``plan_batch`` for the exploration planner (simulation preset, mean
    propagation over all members, epistemic cost) for N robots (``--batch-sizes``).
The floor of each row is its model FLOPs divided by the fastest matmul rate measured on the same
device in the same run at that precision (measured before and after the rows; the faster counts).
For reduced precisions it also reports how far the chosen stiffness moves from full precision's
(same states and keys) next to how far it moves between two keys at full precision (sampling noise),
and the relative change of sequence costs, for the simulation P = 20 planner and the exploration
planner. ``--profile DIR`` traces the calls and prints the GPU's kernels and busy time per call, and
the host's own activities (where a call's time goes while the GPU idles). Each latency row also
gives the host's share of a call (``dispatch ms``: until the call returns) and ``pipelined ms``, a
call's time when plans are dispatched back to back (the device-bound rate; far below the median
means the host limits). On a CPU each plan's particles are split over one JAX device per core
(``--plan-devices auto``, ``MPVICPlanner(particle_devices=...)``; ``--plan-devices 1``: one device
and XLA's threads).

Prints a table, then one JSON line.
  python benchmarks/cem_latency.py                                   # CPU: N in {1, 64}
  python benchmarks/cem_latency.py --precision highest tf32 bf16 --batch-sizes 1 64 1024 4096
  python benchmarks/cem_latency.py --precision bf16 bf16-fused      # a GPU: XLA vs fused kernel
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import platform, sharding
from mpvic_jax._checks import require_writable_dir
from mpvic_jax.jobs.benchmarking import (
  compile_timed,
  device_info,
  device_profile,
  matmul_rate,
  print_table,
  remeasure_floor,
  time_calls,
  time_pipelined,
)
from mpvic_jax.model import analytic
from mpvic_jax.model.dataset import dataset_from_transitions
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.model.layers import PRECISIONS
from mpvic_jax.planning import cem, mpc

PRESETS = {
    "simulation P=20": mpc.PlannerConfig(cem=cem.CEMConfig.simulation(), particles=20),
    "simulation P=1": mpc.PlannerConfig(cem=cem.CEMConfig.simulation(), particles=1),
    "real-robot P=20": mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), particles=20),
}
PRESET_FLAGS = {"sim-p20": "simulation P=20", "sim-p1": "simulation P=1",
                "real-p20": "real-robot P=20"}
EXPLORATION = mpc.PlannerConfig(cem=cem.CEMConfig.simulation(), propagation="mean")
UNROLL = {"auto": None, "on": True, "off": False}  # --unroll: CEMConfig.unroll


def with_unroll(config, unroll):
  """``config`` (a ``mpc.PlannerConfig``) with ``CEMConfig.unroll = unroll``."""
  return dataclasses.replace(config, cem=dataclasses.replace(config.cem, unroll=unroll))


def fitted_model(epochs):
  ensemble = ProbabilisticEnsemble(EnsembleConfig())
  data = dataset_from_transitions(*analytic.noisy_transitions(
      jax.random.PRNGKey(0), 20_000, [1e-3] * 3 + [1e-2] * 3))
  state, _ = ensemble.fit(ensemble.init(jax.random.PRNGKey(1)), data, jax.random.PRNGKey(2),
                          max_epochs=epochs)
  return state


def random_situations(n, key):
  """n (obs, force, target) triples like the excitation."""
  obs, _, force, target = analytic.random_inputs(key, n)
  return obs, force, target


def split_devices(devices, precision):
  """The devices a plan at ``precision`` is split over: all of ``devices``, or the first alone
  for 'bf16-fused' (XLA cannot partition its kernel)."""
  return devices[:1] if precision == "bf16-fused" else devices


def latency_row(name, config, precision, model_state, repeats, rate, devices,
                profile_dir=None):
  ensemble = ProbabilisticEnsemble(EnsembleConfig(matmul_precision=precision))
  devices = split_devices(devices, precision)
  planner = mpc.MPVICPlanner(ensemble, mpc.tracking_cost, config, particle_devices=devices)
  obs, force, target = random_situations(1, jax.random.PRNGKey(3))
  args = sharding.replicate((model_state.for_inference(), planner.init(), obs[0], force[0],
                             target[0], mpc.TrackingCostParams(), jax.random.PRNGKey(4)), devices)
  compiled, compile_s = compile_timed(planner.plan, *args)
  timing = time_calls(compiled, args, repeats)
  flops = planner.flops_per_plan(ensemble.config.forward_flops())
  floor_s = flops / rate
  row = {"what": name, "precision": precision, "n": 1, "devices": len(devices),
         "unrolled": config.cem.unroll_loops, "compile_s": compile_s,
         "median_ms": 1e3 * timing["median_s"], "p90_ms": 1e3 * timing["p90_s"],
         "dispatch_ms": 1e3 * timing["dispatch_median_s"],
         "pipelined_ms": 1e3 * time_pipelined(compiled, args, max(2, repeats // 2)),
         "plans_per_s": 1.0 / timing["median_s"], "gflop_per_plan": flops / 1e9,
         "floor_ms": 1e3 * floor_s, "x_floor": timing["median_s"] / floor_s}
  if profile_dir is not None:
    row["profile"] = device_profile(compiled, args, 10, f"{profile_dir}/{name}-{precision}")
  return row


def exploration_row(n, precision, model_state, repeats, rate, devices, profile_dir=None):
  ensemble = ProbabilisticEnsemble(EnsembleConfig(matmul_precision=precision))
  devices = split_devices(devices, precision)
  planner = mpc.MPVICPlanner(ensemble, mpc.exploration_cost, EXPLORATION,
                             particle_devices=devices)
  obs, force, target = random_situations(n, jax.random.PRNGKey(5))
  states = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), planner.init())
  cost_params = mpc.ExplorationCostParams(output_scale=model_state.normaliser.target_std ** 2)
  args = sharding.replicate((model_state.for_inference(), states, obs, force, target, cost_params,
                             jax.random.PRNGKey(6)), devices)  # the cost's floats too: no copies
  compiled, compile_s = compile_timed(planner.plan_batch, *args)
  timing = time_calls(compiled, args, repeats)
  flops = n * planner.flops_per_plan(ensemble.config.forward_flops())
  floor_s = flops / rate
  row = {"what": "exploration (mean, all members)", "precision": precision, "n": n,
         "devices": len(devices),
         "compile_s": compile_s, "median_ms": 1e3 * timing["median_s"],
         "p90_ms": 1e3 * timing["p90_s"], "plans_per_s": n / timing["median_s"],
         "gflop_per_plan": flops / n / 1e9, "floor_ms": 1e3 * floor_s,
         "x_floor": timing["median_s"] / floor_s}
  if profile_dir is not None:
    row["profile"] = device_profile(compiled, args, 3, f"{profile_dir}/exploration-{n}-{precision}")
  return row


def precision_agreement(what, config, cost, cost_params, precision, model_state, situations=64):
  """Mean |K(precision) - K(highest)| over situations with the same keys, vs the mean
  |K(highest, key a) - K(highest, key b)| (sampling noise); and the relative cost change, for
  the planner of ``config`` with ``cost`` (tracking or exploration)."""
  obs, force, target = random_situations(situations, jax.random.PRNGKey(8))

  def chosen(prec, key):
    planner = mpc.MPVICPlanner(ProbabilisticEnsemble(EnsembleConfig(matmul_precision=prec)),
                               cost, config)
    states = jax.tree.map(lambda a: jnp.broadcast_to(a, (situations, *a.shape)), planner.init())
    k, _, _ = jax.jit(planner.plan_batch)(model_state, states, obs, force, target, cost_params,
                                          key)
    actions = cem.sample(config.cem, cem.init(config.cem), jax.random.PRNGKey(9))
    costs = jax.jit(planner.sequence_costs)(model_state, obs[0], force[0], target[0],
                                            cost_params, actions, jax.random.PRNGKey(10))
    return np.asarray(k), np.asarray(costs)

  k_full, cost_full = chosen("highest", jax.random.PRNGKey(11))
  k_other_key, _ = chosen("highest", jax.random.PRNGKey(12))
  k_reduced, cost_reduced = chosen(precision, jax.random.PRNGKey(11))
  return {"what": what, "precision": precision,
          "mean_abs_dK_vs_highest": float(np.mean(np.abs(k_reduced - k_full))),
          "mean_abs_dK_between_keys": float(np.mean(np.abs(k_other_key - k_full))),
          "max_rel_cost_change": float(np.max(np.abs(cost_reduced - cost_full) /
                                              np.maximum(np.abs(cost_full), 1e-12)))}


def plan_devices(text):
  """--plan-devices: 'auto', or a count as ``sharding.parse_devices`` reads it (0 = all)."""
  try:
    return text if text == "auto" else sharding.parse_devices(text, "--plan-devices")
  except ValueError as err:
    raise argparse.ArgumentTypeError(str(err)) from err


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--precision", nargs="+", default=["highest"],
                      choices=list(PRECISIONS),
                      help="matmul precisions ('bf16-fused': bf16 with the model's forward pass "
                           "as one Pallas kernel on GPUs, mpvic_jax.model.fused_mlp)")
  parser.add_argument("--batch-sizes", nargs="+", type=int,
                      help="robots of the exploration rows (default: CPU 1 64, else 1 64 1024 "
                           "4096)")
  parser.add_argument("--presets", nargs="+", default=list(PRESET_FLAGS),
                      choices=list(PRESET_FLAGS),
                      help="single-plan latency rows to time (default: all)")
  parser.add_argument("--plan-devices", type=plan_devices, default="auto",
                      help="devices each plan's particles are split over "
                           "(MPVICPlanner(particle_devices=...)): a count or 'all'; 'auto': on "
                           "a CPU one JAX device per core (all of them), elsewhere 1")
  parser.add_argument("--unroll", choices=list(UNROLL), default="auto",
                      help="the latency rows' CEM and horizon loops: 'on' unrolled into "
                           "straight-line code, 'off' rolled (XLA while loops), 'auto' "
                           "CEMConfig's choice (unrolled on accelerators, rolled on CPUs)")
  parser.add_argument("--repeats", type=int, help="timed calls a row (default: CPU 10, else 50)")
  parser.add_argument("--fit-epochs", type=int, default=3,
                      help="epochs of the model fit before timing (0: random model)")
  parser.add_argument("--profile", metavar="DIR",
                      help="also trace 10 plans of each latency row (3 calls of each batched "
                           "row) into DIR and report kernels per call and the device's busy time "
                           "(jax.profiler)")
  parser.add_argument("--no-agreement", action="store_true",
                      help="skip the reduced-vs-full precision stiffness comparison")
  args = parser.parse_args()
  if args.plan_devices != 1:  # before JAX starts: 'auto' and 0 ('all') one per core
    sharding.start_cpu_devices(0 if args.plan_devices == "auto" else args.plan_devices)
  on_cpu = platform.is_cpu()
  args.batch_sizes = args.batch_sizes or ([1, 64] if on_cpu else [1, 64, 1024, 4096])
  args.repeats = args.repeats or (10 if on_cpu else 50)
  if args.plan_devices == "auto":
    devices = jax.devices() if on_cpu else jax.devices()[:1]
  else:
    try:
      devices = sharding.resolve_devices(args.plan_devices, 0, "")  # the planner checks its rows
    except ValueError as err:
      parser.error(str(err))
  try:  # rows that do not split over the devices: refused before any fit or compile
    for config in [PRESETS[PRESET_FLAGS[flag]] for flag in args.presets] + [EXPLORATION]:
      mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost, config,
                       particle_devices=devices)
  except ValueError as err:
    parser.error(f"--plan-devices: {err}")
  if args.repeats < 1 or min(args.batch_sizes) < 1 or args.fit_epochs < 0:
    parser.error("--repeats and --batch-sizes must be >= 1, --fit-epochs >= 0")
  if args.profile:  # before any fit or compile: a bad path must not cost the whole run
    try:
      require_writable_dir(args.profile, "--profile")
    except ValueError as err:
      parser.error(str(err))

  model_state = (fitted_model(args.fit_epochs) if args.fit_epochs else
                 ProbabilisticEnsemble(EnsembleConfig()).init(jax.random.PRNGKey(1)))
  rows, agreement, rates = [], [], {}
  for precision in args.precision:
    rates[precision] = matmul_rate(precision)
    rate = rates[precision]["flops_per_s"]
    print(f"matmul floor rate [{precision}]: {rate / 1e12:.3f} TFLOP/s at shape "
          f"{rates[precision]['shape']}", flush=True)
    for flag in args.presets:
      name = PRESET_FLAGS[flag]
      rows.append(latency_row(name, with_unroll(PRESETS[name], UNROLL[args.unroll]), precision,
                              model_state, args.repeats, rate, devices, args.profile))
      print(rows[-1], flush=True)
    for n in args.batch_sizes:
      rows.append(exploration_row(n, precision, model_state, max(3, args.repeats // 5), rate,
                                  devices, args.profile))
      print(rows[-1], flush=True)
    if precision != "highest" and not args.no_agreement:
      exploration_params = mpc.ExplorationCostParams(
          output_scale=model_state.normaliser.target_std ** 2)
      for what, config, cost, params in (
          ("simulation P=20", PRESETS["simulation P=20"], mpc.tracking_cost,
           mpc.TrackingCostParams()),
          ("exploration", EXPLORATION, mpc.exploration_cost, exploration_params)):
        agreement.append(precision_agreement(what, config, cost, params, precision, model_state))
        print(agreement[-1], flush=True)

  remeasure_floor(rows, rates, "floor_ms")
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}; model 5 x 3 x 256")
  print_table(rows, [("what", "what", "s"), ("precision", "precision", "s"), ("n", "N", "d"),
                     ("devices", "devices", "d"), ("unrolled", "unrolled", ""),
                     ("compile_s", "compile s", ".1f"), ("median_ms", "median ms", ".3f"),
                     ("p90_ms", "p90 ms", ".3f"), ("dispatch_ms", "dispatch ms", ".3f"),
                     ("pipelined_ms", "pipelined ms", ".3f"), ("plans_per_s", "plans/s", ",.0f"),
                     ("gflop_per_plan", "GFLOP/plan", ".2f"), ("floor_ms", "floor ms", ".3f"),
                     ("x_floor", "x floor", ".2f")])
  for row in rows:
    prof = row.get("profile", {})
    if "kernels" in prof:
      print(f"\n{row['what']} [{row['precision']}, N = {row['n']}]: {prof['kernels']:.0f} device "
            f"activities a call, busy {prof['busy_ms']:.3f} ms of {row['median_ms']:.3f} ms "
            f"(device span {prof['span_ms']:.3f} ms)")
      for kernel, ms, count in prof["top"]:
        print(f"  {ms:8.4f} ms  {count:6.1f}x  {kernel}")
    if "host_top" in prof:
      print(f"\n{row['what']} [{row['precision']}, N = {row['n']}], {row['median_ms']:.3f} ms: "
            "host activities a call (nested ones each counted):")
      for name, ms, count in prof["host_top"]:
        print(f"  {ms:8.4f} ms  {count:6.1f}x  {name}")
  if agreement:
    print()
    print_table(agreement, [("what", "planner", "s"), ("precision", "precision", "s"),
                            ("mean_abs_dK_vs_highest", "|dK| vs highest", ".1f"),
                            ("mean_abs_dK_between_keys", "|dK| 2 keys", ".1f"),
                            ("max_rel_cost_change", "max rel dcost", ".2e")])
  print(json.dumps({"benchmark": "cem_latency", **info, "matmul_rates": rates, "rows": rows,
                    "precision_agreement": agreement}))


if __name__ == "__main__":
  main()
