"""Training speed of the PE model: time per epoch and samples/s against the device's FLOP floor.

For each data size n (transitions; 10% held out as ``fit`` does) it compiles one
``ProbabilisticEnsemble.train_epoch`` (compile time reported apart), runs a warm-up epoch, then
times ``--repeats`` epochs (median, ``block_until_ready`` inside). One epoch = every member takes
floor(0.9 n / batch) minibatches of ``batch`` rows from its bootstrap resample. Its FLOPs are
3x the forward pass (forward + backward) of every member's rows; the floor is those FLOPs divided
by the fastest matmul rate measured on the same device in the same run, before and after the
rows (``mpvic_jax.jobs.benchmarking.matmul_rate``, ``remeasure_floor``), times the device count for
accelerators (a host's CPU devices share the cores that one rate already measures). ``--fit``
also times a full ``fit`` to early stop on 100 000 transitions of the ideal-impedance system
with noise.
``--devices 1 2 4 8`` also times the epoch data-parallel over that many devices (each
minibatch's rows split over them, gradients summed by XLA;
``ProbabilisticEnsemble(batch_devices=...)``) against one device's, which is what every device
runs when the model is fitted replicated (the main job's default).

Prints a table, then one JSON line.
  python benchmarks/train_throughput.py                      # 10k, 100k, 1M; default model
  python benchmarks/train_throughput.py --sizes 10000 100000 --fit
  python benchmarks/train_throughput.py --sizes 100000 --devices 1 2 4 8   # a multi-GPU host
"""

from __future__ import annotations

import argparse
import json
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax

from mpvic_jax import sharding
from mpvic_jax._checks import require_writable_dir
from mpvic_jax.jobs.benchmarking import (
  compile_timed,
  device_info,
  device_profile,
  matmul_rate,
  print_table,
  remeasure_floor,
  time_calls,
)
from mpvic_jax.model import analytic
from mpvic_jax.model.dataset import Normaliser, dataset_from_transitions
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble

NOISE_STD = [1e-3] * 3 + [1e-2] * 3  # m, m/s


def make_data(n, seed):
  transitions = analytic.noisy_transitions(jax.random.PRNGKey(seed), n, NOISE_STD)
  return dataset_from_transitions(*transitions)


def epoch_inputs(ensemble, n):
  """(state, train, bootstrap, key): ``ensemble.train_epoch``'s arguments for ``n`` transitions
  (10% held out), a fresh init normalised on the training rows; the same for any ``n`` and seed
  (also ``experiments/flat_adam.py``'s)."""
  data = make_data(n, seed=n)
  train, _ = ensemble.split_holdout(data, jax.random.PRNGKey(0))
  state = ensemble.init(jax.random.PRNGKey(1))
  state = state.replace(normaliser=Normaliser.from_data(train))
  bootstrap = ensemble.bootstrap_indices(jax.random.PRNGKey(2), len(train.inputs))
  return state, train, bootstrap, jax.random.PRNGKey(3)


def too_few_rows(n, batch_size):
  """None, or why ``n`` transitions are too few for one minibatch of ``batch_size``:
  ``epoch_inputs`` trains on what ``split_holdout`` leaves, n less
  ``EnsembleConfig.holdout_size(n)``."""
  rows = n - EnsembleConfig(batch_size=batch_size).holdout_size(n)
  if rows < batch_size:
    return f"{n} transitions leave {rows} training rows, fewer than batch_size={batch_size}"
  return None


def bench_epoch(config, n, repeats, rate, devices, profile_dir=None):
  """One row: the epoch on ``n`` transitions, data-parallel over ``devices`` (a list)."""
  ensemble = ProbabilisticEnsemble(config, batch_devices=devices)
  state, train, bootstrap, key = sharding.replicate(epoch_inputs(ensemble, n), devices)
  compiled, compile_s = compile_timed(ensemble.train_epoch, state, train, bootstrap, key)
  timing = time_calls(compiled, (state, train, bootstrap, key), repeats)
  steps = len(train.inputs) // config.batch_size
  rows_per_epoch = steps * config.batch_size  # per member
  flops = 3 * config.forward_flops() * rows_per_epoch
  # Every accelerator at the measured matmul rate; a host's CPU devices share its cores, whose
  # rate the one-device matmul already measures (with every thread).
  parallel = 1 if devices[0].platform == "cpu" else len(devices)
  floor_s = flops / (rate * parallel)
  row = {"n": n, "devices": len(devices), "train_rows": len(train.inputs), "steps": steps,
         "compile_s": compile_s,
         "epoch_s": timing["median_s"], "epoch_p90_s": timing["p90_s"],
         "samples_per_s": rows_per_epoch / timing["median_s"],
         "gflop_per_epoch": flops / 1e9, "floor_s": floor_s,
         "x_floor": timing["median_s"] / floor_s,
         "achieved_tflops": flops / timing["median_s"] / 1e12}
  if profile_dir is not None:
    profile = device_profile(compiled, (state, train, bootstrap, key), 3,
                             f"{profile_dir}/epoch-{n}-{config.matmul_precision}-{len(devices)}")
    if "kernels" in profile:
      profile["kernels_per_step"] = profile["kernels"] / steps
      profile["busy_us_per_step"] = 1e3 * profile["busy_ms"] / steps
    row["profile"] = profile
  return row


def bench_fit(config, n):
  ensemble = ProbabilisticEnsemble(config)
  data = make_data(n, seed=7)
  state = ensemble.init(jax.random.PRNGKey(0))
  start = time.perf_counter()  # compiles train_epoch and evaluate for these shapes
  ensemble.fit(state, data, jax.random.PRNGKey(1), max_epochs=1)
  first_s = time.perf_counter() - start
  start = time.perf_counter()
  state, summary = ensemble.fit(state, data, jax.random.PRNGKey(1))
  jax.block_until_ready(state.params)
  wall = time.perf_counter() - start
  return {"n": n, "fit_s": wall, "epochs": summary["epochs"],
          "first_epoch_with_compile_s": first_s,
          "holdout_mse": sum(summary["holdout_mse"]) / len(summary["holdout_mse"])}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--sizes", nargs="+", type=int, default=[10_000, 100_000, 1_000_000])
  parser.add_argument("--repeats", type=int, default=5, help="timed epochs per size")
  parser.add_argument("--batch-size", type=int, default=EnsembleConfig.batch_size)
  parser.add_argument("--precision", nargs="+", default=["highest"],
                      choices=["highest", "tf32", "bf16"])
  parser.add_argument("--devices", nargs="+", type=int, default=[1],
                      help="device counts to time the epoch data-parallel over (1: one device)")
  parser.add_argument("--fit", action="store_true", help="also time fit() to early stop on 100k")
  parser.add_argument("--profile", default=None, metavar="DIR",
                      help="also trace 3 epochs per row into DIR and print the device's kernels "
                           "and busy time per Adam step (GPU)")
  args = parser.parse_args()
  if args.repeats < 1 or args.batch_size < 1 or min(args.sizes) < 1:
    parser.error("--repeats, --batch-size and --sizes must be >= 1")
  device_lists = []
  for d in args.devices:
    if d < 1:
      parser.error(f"--devices {d} must be >= 1")
    try:
      device_lists.append(sharding.resolve_devices(d, args.batch_size, "--batch-size"))
    except ValueError as error:
      parser.error(str(error))
  if args.profile is not None:
    try:
      require_writable_dir(args.profile, "--profile")
    except ValueError as error:
      parser.error(str(error))
  reason = too_few_rows(min(args.sizes), args.batch_size)
  if reason:
    parser.error(f"--sizes: {reason} (--batch-size)")

  rows, fits, rates = [], [], {}
  for precision in args.precision:
    rates[precision] = matmul_rate(precision)
    print(f"matmul floor rate [{precision}]: {rates[precision]['flops_per_s'] / 1e12:.3f} TFLOP/s "
          f"at shape {rates[precision]['shape']}", flush=True)
    config = EnsembleConfig(batch_size=args.batch_size, matmul_precision=precision)
    for n in args.sizes:
      for devices in device_lists:
        rows.append({"precision": precision, **bench_epoch(config, n, args.repeats,
                                                           rates[precision]["flops_per_s"],
                                                           devices, args.profile)})
        print(rows[-1], flush=True)
    if args.fit:
      fits.append({"precision": precision, **bench_fit(config, 100_000)})
      print(fits[-1], flush=True)

  remeasure_floor(rows, rates, "floor_s")
  info = device_info()
  print(f"\nDevice: {info['device']} ({info['platform']}), jax {info['jax']}; model "
        f"{EnsembleConfig.num_members} x {EnsembleConfig.hidden_sizes}, batch {args.batch_size}")
  print_table(rows, [("precision", "precision", "s"), ("n", "transitions", "d"),
                     ("devices", "devices", "d"),
                     ("steps", "steps/epoch", "d"), ("compile_s", "compile s", ".1f"),
                     ("epoch_s", "epoch s", ".4f"), ("samples_per_s", "samples/s", ",.0f"),
                     ("floor_s", "floor s", ".4f"), ("x_floor", "x floor", ".2f"),
                     ("achieved_tflops", "TFLOP/s", ".3f")])
  for row in rows:
    profile = row.get("profile", {})
    if "kernels" in profile:
      print(f"\n{row['precision']} n={row['n']} devices={row['devices']}: "
            f"{profile['kernels_per_step']:.1f} device activities and "
            f"{profile['busy_us_per_step']:.1f} us busy per Adam step "
            f"({1e6 * row['epoch_s'] / row['steps']:.1f} us measured); costliest per epoch:")
      for name, ms, count in profile["top"]:
        print(f"  {ms:8.3f} ms {count:7.1f}x  {name}")
  if fits:
    print()
    print_table(fits, [("precision", "precision", "s"), ("n", "transitions", "d"),
                       ("epochs", "epochs", "d"), ("fit_s", "fit s", ".1f"),
                       ("holdout_mse", "holdout mse", ".4f")])
  print(json.dumps({"benchmark": "train_throughput", **info, "matmul_rates": rates,
                    "batch_size": args.batch_size, "rows": rows, "fits": fits}))


if __name__ == "__main__":
  main()
