"""Fit quality against minibatch size: does a larger batch (fewer, larger Adam steps; faster
epochs on a GPU) fit the PE model as well as the default 256?

Fits one ensemble per (batch size, learning rate) to early stop on the same transitions (a run's
``transitions.npz``), same seed, and scores every fit on held-out sets simulated apart (the main
job's ``heldout.heldout_sets``: free space, task a, task c; MuJoCo's C engine). Prints a table
(epochs, Adam steps, fit wall time, held-out position MSE and NLL per set), then one JSON line.

  python experiments/batch_size_fit.py --data runs/X/random/transitions.npz
  python experiments/batch_size_fit.py --data D --runs 256:1e-3 1024:1e-3 1024:2e-3 2048:2e-3
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import numpy as np

from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.jobs import explore, heldout
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.model.dataset import dataset_from_transitions
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.sim.env import EnvConfig


def parse_run(text: str) -> tuple[int, float]:
  batch, _, rate = text.partition(":")
  try:
    return int(batch), float(rate or 1e-3)
  except ValueError:
    raise argparse.ArgumentTypeError(f"{text!r} is not BATCH[:LEARNING_RATE]") from None


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--data", required=True, help="a run's transitions.npz")
  parser.add_argument("--runs", nargs="+", type=parse_run,
                      default=[(256, 1e-3), (1024, 1e-3), (1024, 2e-3), (2048, 2e-3)],
                      help="BATCH[:LEARNING_RATE] per fit")
  parser.add_argument("--hidden", nargs="+", type=int, default=[256, 256, 256])
  parser.add_argument("--max-epochs", type=int, default=100)
  parser.add_argument("--heldout-envs", type=int, default=256)
  parser.add_argument("--heldout-steps", type=int, default=20)
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  if not pathlib.Path(args.data).is_file():
    parser.error(f"--data {args.data} is not a file (a run's transitions.npz)")
  with np.load(args.data) as f:
    missing = set(buffer_lib.FIELDS) - set(f.files)
    if missing:
      parser.error(f"--data {args.data} lacks {sorted(missing)}")
    data = dataset_from_transitions(*(f[name] for name in buffer_lib.FIELDS))
  try:
    configs = [EnsembleConfig(hidden_sizes=tuple(args.hidden), batch_size=b, learning_rate=lr,
                              max_epochs=args.max_epochs) for b, lr in args.runs]
    heldout_config = explore.ExploreConfig(env=EnvConfig(), heldout_envs=args.heldout_envs,
                                           heldout_steps=args.heldout_steps, seed=args.seed + 1)
  except ValueError as err:
    parser.error(str(err))
  heldout_data = heldout.heldout_sets(heldout_config)

  rows = []
  for config in configs:
    ensemble = ProbabilisticEnsemble(config)
    predict = jax.jit(ensemble.predict)
    key_init, key_fit = jax.random.split(jax.random.PRNGKey(args.seed))
    start = time.perf_counter()
    state, fit = ensemble.fit(ensemble.init(key_init), data, key_fit)
    row = {"batch_size": config.batch_size, "learning_rate": config.learning_rate,
           "epochs": fit["epochs"], "adam_steps": int(state.steps),
           "fit_s": time.perf_counter() - start}
    row.update(heldout.score_sets(predict, state, heldout_data))
    rows.append(row)
    print(f"batch {config.batch_size}, lr {config.learning_rate:g}: {row['epochs']} epochs, "
          f"{row['fit_s']:.0f} s, free-space pos MSE {row['free_space_mse_pos']:.3e}", flush=True)

  info = device_info()
  print(f"\n{len(data.inputs)} transitions from {args.data}; model 5 x {tuple(args.hidden)}; "
        f"device {info['device']}")
  columns = [("batch_size", "batch", "d"), ("learning_rate", "lr", "g"), ("epochs", "epochs", "d"),
             ("adam_steps", "Adam steps", ",d"), ("fit_s", "fit s (compile incl.)", ".0f")]
  for name in heldout.HELDOUT_SETS:
    columns += [(f"{name}_mse_pos", f"{name} pos MSE", ".3e"),
                (f"{name}_nll", f"{name} NLL", ".2f")]
  print_table(rows, columns)
  print(json.dumps({"experiment": "batch_size_fit", **info, "data": args.data,
                    "transitions": len(data.inputs), "rows": rows}))


if __name__ == "__main__":
  main()
