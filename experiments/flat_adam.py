"""Issue 3's open question: is a training epoch faster with Adam on one flat parameter vector?

``ProbabilisticEnsemble.train_steps`` keeps the parameters as flax's tree (13 leaves for
5 x 3 x 256), so every Adam step runs Adam's moment updates, the finite check of the gradient and
the roll-back ``where`` once per leaf. ``FlatAdamEnsemble`` below is the same step on one vector
(``jax.flatten_util.ravel_pytree``): one op each for those, and the weight decay as one masked
sum of squares. Same loss, same minibatches, same Adam; only float rounding differs. The GPU step
is kernel-bound (docs/journal/speed.md, "GPUs: training": ~60 kernels, 146 us an Adam step on one
H100, ~60 us of it in six 256 x 256 matmuls), so this can only trim the other ~86 us, and it is only
worth moving into the package if it wins there. Its ``train_steps`` and loss are copies of the
package's with those changes (the only way to A/B them on one commit); if it wins, it replaces
``ProbabilisticEnsemble.train_steps``' body (keeping its ``batch_devices`` constraint) and this
file goes.

Times ``--pairs`` alternating (tree, flat) medians of ``--repeats`` epochs on ``--n``
ideal-impedance transitions (as ``benchmarks/train_throughput.py``, 10% held out), after a
compile and 3 untimed epochs from the same init, whose parameters it compares (max |tree - flat|).
Prints a line per timed epoch set, then one JSON line.

  python experiments/flat_adam.py                       # 100 000 transitions, 2 pairs
  python experiments/flat_adam.py --n 10000 --repeats 3 --pairs 1
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from mpvic_jax.jobs.benchmarking import compile_timed, device_info, time_calls
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from train_throughput import epoch_inputs, too_few_rows  # noqa: E402  (the benchmark's setup)


class FlatAdamEnsemble(ProbabilisticEnsemble):
  """``ProbabilisticEnsemble`` whose ``train_steps`` runs Adam on the raveled parameters (the
  state going in and out keeps the tree layout, so ``fit``, ``evaluate`` and checkpoints are
  unchanged). Single-device only (no ``batch_devices`` constraint)."""

  def train_steps(self, state, data, batches, steps):
    config = self.config
    flat_params, unravel = ravel_pytree(state.params)
    leaves = jax.tree_util.tree_leaves_with_path(state.params)
    is_kernel = jnp.concatenate([jnp.full(leaf.size, path[-1].key == "kernel", leaf.dtype)
                                 for path, leaf in leaves])

    def loss(flat, x, y):  # ProbabilisticEnsemble._loss with the L2 term as one masked sum
      params = unravel(flat)
      mean_n, logvar_n = self.predict_normalised(params, state.normaliser, x, differentiable=True)
      yn = (y - state.normaliser.target_mean) / state.normaliser.target_std
      sq = (mean_n - yn) ** 2
      nll_member = jnp.mean(sq * jnp.exp(-logvar_n) + logvar_n, axis=(1, 2))
      p = params["params"]
      bound = jnp.sum(p["max_logvar"]) - jnp.sum(p["min_logvar"])
      total = (jnp.sum(nll_member) + config.logvar_bound_weight * bound
               + config.weight_decay * jnp.sum(is_kernel * flat ** 2))
      return total, (nll_member, jnp.mean(sq, axis=(1, 2)))

    grad_fn = jax.value_and_grad(loss, has_aux=True)

    def minibatch(i, carry):
      flat, opt_state, skipped, sums = carry
      x, y = data.inputs[batches[i]], data.targets[batches[i]]
      (value, (nll, mse)), grad = grad_fn(flat, x, y)
      updates, new_opt_state = self.optimizer.update(grad, opt_state, flat)
      finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
      keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
      sums = jax.tree.map(lambda total, v: total + jnp.where(finite, v, 0), sums,
                          (value, nll, mse, jnp.ones((), jnp.int32)))
      return (keep(flat + updates, flat), keep(new_opt_state, opt_state),
              skipped + (~finite).astype(jnp.int32), sums)

    adam, rest = state.opt_state  # optax.adam = chain(scale_by_adam, scale_by_learning_rate)
    flat_opt = (adam._replace(mu=ravel_pytree(adam.mu)[0], nu=ravel_pytree(adam.nu)[0]), rest)
    b = config.num_members
    zeros = (jnp.zeros(()), jnp.zeros(b), jnp.zeros(b), jnp.zeros((), jnp.int32))
    flat, (adam_out, rest), skipped, (total, nll, mse, used) = jax.lax.fori_loop(
        0, steps, minibatch, (flat_params, flat_opt, jnp.zeros((), jnp.int32), zeros))
    used = jnp.maximum(used, 1)
    opt_state = (adam_out._replace(mu=unravel(adam_out.mu), nu=unravel(adam_out.nu)), rest)
    metrics = {"loss": total / used, "train_nll": nll / used, "train_mse": mse / used,
               "skipped": skipped}
    return state.replace(params=unravel(flat), opt_state=opt_state,
                         steps=state.steps + steps - skipped,
                         skipped_steps=state.skipped_steps + skipped,
                         epochs=state.epochs + 1), metrics


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--n", type=int, default=100_000, help="transitions (10%% held out)")
  parser.add_argument("--repeats", type=int, default=10, help="timed epochs a median")
  parser.add_argument("--pairs", type=int, default=2, help="alternating (tree, flat) medians")
  args = parser.parse_args()
  if min(args.n, args.repeats, args.pairs) < 1:
    parser.error("--n, --repeats and --pairs must be >= 1")
  reason = too_few_rows(args.n, EnsembleConfig().batch_size)
  if reason:
    parser.error(f"--n: {reason}")
  print(device_info(), flush=True)
  variants = {}
  for name, cls in (("tree", ProbabilisticEnsemble), ("flat", FlatAdamEnsemble)):
    ensemble = cls(EnsembleConfig())
    state, train, bootstrap, key = epoch_inputs(ensemble, args.n)
    compiled, compile_s = compile_timed(ensemble.train_epoch, state, train, bootstrap, key)
    trained = state
    for epoch in range(3):
      trained, metrics = compiled(trained, train, bootstrap, jax.random.fold_in(key, epoch))
    variants[name] = {"fn": compiled, "args": (state, train, bootstrap, key),
                      "compile_s": compile_s, "params": trained.params,
                      "loss": float(metrics["loss"]),
                      "steps": len(train.inputs) // ensemble.config.batch_size}
  result = {"n": args.n, "steps_per_epoch": variants["tree"]["steps"],
            "max_param_diff_after_3_epochs": max(
                float(jnp.max(jnp.abs(a - b))) for a, b in
                zip(jax.tree.leaves(variants["tree"]["params"]),
                    jax.tree.leaves(variants["flat"]["params"]))),
            **{f"loss_{name}": v["loss"] for name, v in variants.items()},
            **{f"compile_s_{name}": v["compile_s"] for name, v in variants.items()}}
  for pair in range(args.pairs):
    for name, v in variants.items():
      ms = 1e3 * time_calls(v["fn"], v["args"], args.repeats)["median_s"]
      print(f"pair {pair} {name}: epoch {ms:.2f} ms, {1e3 * ms / v['steps']:.1f} us an Adam step",
            flush=True)
      result.setdefault(f"epoch_ms_{name}", []).append(ms)
  print(json.dumps(result))


if __name__ == "__main__":
  main()
