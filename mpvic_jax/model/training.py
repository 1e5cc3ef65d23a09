"""Training of the PE model (``ensemble.ProbabilisticEnsemble`` inherits ``Trainer``).

Loss: Gaussian NLL (PETS form, ``(μ - y)² e^{-log σ²} + log σ²`` averaged over samples and outputs,
per member) + ``logvar_bound_weight · Σ(max_logvar - min_logvar)`` + ``weight_decay · Σ‖W‖²``,
minimised with the ensemble's optax transformation (``ProbabilisticEnsemble(optimizer=...)``,
default Adam at ``learning_rate``); each member draws minibatches from its own bootstrap resample;
one epoch (shuffle + all minibatches) is one loop in one jit. A minibatch whose loss or gradient
is not finite is skipped (parameters and optimiser state unchanged) and counted. ``fit`` splits
off a holdout set, refits the normaliser (unless told to keep it), and runs epochs until no
member's holdout MSE improved by ``improvement_threshold`` (relative) for ``patience`` epochs,
keeping each member's best parameters.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpvic_jax._checks import require_positive_int
from mpvic_jax.model.dataset import Dataset, Normaliser

if TYPE_CHECKING:
  from mpvic_jax.model.ensemble import EnsembleState


class Trainer:
  """The training methods of ``ProbabilisticEnsemble``: they read ``self.config`` (an
  ``EnsembleConfig``), ``self.optimizer``, ``self.predict_normalised``, ``self.evaluate`` and
  ``self._minibatch_sharding``, and jit ``_prepare_fit`` / ``_fit_epoch`` once per instance."""

  def _loss(self, params, normaliser: Normaliser, x, y):
    """x (B, m, in), y (B, m, out) physical. Returns (scalar loss, (per-member nll, mse))."""
    mean_n, logvar_n = self.predict_normalised(params, normaliser, x, differentiable=True)
    yn = (y - normaliser.target_mean) / normaliser.target_std
    sq = (mean_n - yn) ** 2
    nll_member = jnp.mean(sq * jnp.exp(-logvar_n) + logvar_n, axis=(1, 2))  # (B,)
    p = params["params"]
    bound = jnp.sum(p["max_logvar"]) - jnp.sum(p["min_logvar"])
    l2 = sum(jnp.sum(leaf ** 2) for path, leaf in jax.tree_util.tree_leaves_with_path(p)
             if path[-1].key == "kernel")
    loss = jnp.sum(nll_member) + self.config.logvar_bound_weight * bound
    loss = loss + self.config.weight_decay * l2
    return loss, (nll_member, jnp.mean(sq, axis=(1, 2)))

  def epoch_batches(self, bootstrap: jax.Array, key: jax.Array,
                    n: jax.Array | int | None = None) -> jax.Array:
    """(S, B, batch) int32 row indices of one epoch, S = rows // batch_size: every member
    shuffles the first ``n`` (default: all; may be traced) of its bootstrap indices (B, rows);
    the first ``n // batch_size`` minibatches hold only those. Padding entries past ``n`` never
    change the order of the first ``n`` (``_row_order``)."""
    c = self.config
    rows = bootstrap.shape[1]
    n = rows if n is None else n
    order = jax.vmap(lambda k: _row_order(k, rows, n))(jax.random.split(key, c.num_members))
    shuffled = jnp.take_along_axis(bootstrap, order, axis=1)
    steps = rows // c.batch_size
    batches = shuffled[:, :steps * c.batch_size].reshape(c.num_members, steps, c.batch_size)
    return jnp.swapaxes(batches, 0, 1)

  def train_steps(self, state: EnsembleState, data: Dataset, batches: jax.Array,
                  steps: jax.Array) -> tuple[EnsembleState, dict]:
    """Adam steps on the first ``steps`` minibatches of ``batches`` (S, B, batch) of ``data``
    (any rows past those indexed are ignored). ``steps`` may be traced, so one compile serves
    every data size up to ``data``'s: ``fit`` pads to a capacity. Returns (new state, metrics as
    ``train_epoch``)."""
    _require_optimiser_state(state)
    grad_fn = jax.value_and_grad(self._loss, has_aux=True)
    b = self.config.num_members

    def minibatch(i, carry):
      params, opt_state, skipped, sums = carry
      x, y = data.inputs[batches[i]], data.targets[batches[i]]  # (B, batch, in / out)
      if self._minibatch_sharding is not None:  # data-parallel: rows split over the devices
        x, y = (jax.lax.with_sharding_constraint(a, self._minibatch_sharding) for a in (x, y))
      (loss, (nll, mse)), grads = grad_fn(params, state.normaliser, x, y)
      updates, new_opt_state = self.optimizer.update(grads, opt_state, params)
      new_params = optax.apply_updates(params, updates)
      finite = jnp.isfinite(loss) & _all_finite(grads)
      keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
      sums = jax.tree.map(lambda total, value: total + jnp.where(finite, value, 0), sums,
                          (loss, nll, mse, jnp.ones((), jnp.int32)))
      return (keep(new_params, params), keep(new_opt_state, opt_state),
              skipped + (~finite).astype(jnp.int32), sums)

    zeros = (jnp.zeros(()), jnp.zeros(b), jnp.zeros(b), jnp.zeros((), jnp.int32))
    params, opt_state, skipped, (loss, nll, mse, used) = jax.lax.fori_loop(
        0, steps, minibatch, (state.params, state.opt_state, jnp.zeros((), jnp.int32), zeros))
    used = jnp.maximum(used, 1)
    metrics = {"loss": loss / used, "train_nll": nll / used, "train_mse": mse / used,
               "skipped": skipped}
    new_state = state.replace(params=params, opt_state=opt_state,
                              steps=state.steps + steps - skipped,
                              skipped_steps=state.skipped_steps + skipped, epochs=state.epochs + 1)
    return new_state, metrics

  def train_epoch(self, state: EnsembleState, data: Dataset, bootstrap: jax.Array,
                  key: jax.Array, n: jax.Array | int | None = None) -> tuple[EnsembleState, dict]:
    """One epoch: every member shuffles its bootstrap indices and takes all full minibatches
    (``epoch_batches`` then ``train_steps``, one loop in one jit).

    Args:
      state: current ``EnsembleState`` (its normaliser is used, not changed).
      data: training ``Dataset`` with rows >= n rows.
      bootstrap: (B, rows) int32 row indices of each member's resample (``bootstrap_indices``).
      key: PRNG key of this epoch's shuffles.
      n: how many leading bootstrap entries are real (default: all; may be traced).
    Returns:
      (new state, metrics): ``loss`` (mean over minibatches), ``train_nll``/``train_mse`` (B,)
      (normalised units, means over minibatches), ``skipped`` (minibatches skipped this epoch).
    """
    n = bootstrap.shape[1] if n is None else n
    batches = self.epoch_batches(bootstrap, key, n)
    return self.train_steps(state, data, batches, n // self.config.batch_size)

  def bootstrap_indices(self, key: jax.Array, n: jax.Array | int,
                        rows: int | None = None) -> jax.Array:
    """(B, rows) int32 (rows defaults to n): each member's resample of n rows with replacement;
    entries past n are padding. Entry i of member b depends only on (key, b, i), so the first n
    are the same for every rows >= n."""
    rows = n if rows is None else rows
    return jax.vmap(lambda k: jax.random.randint(k, (rows,), 0, n, dtype=jnp.int32))(
        jax.random.split(key, self.config.num_members))

  def check_data(self, data: Dataset, name: str = "data") -> None:
    """Raises ValueError (before any compile) for data the model cannot train on."""
    c = self.config
    inputs, targets = np.asarray(data.inputs), np.asarray(data.targets)
    if inputs.ndim != 2 or inputs.shape[1] != c.input_dim:
      raise ValueError(f"{name}.inputs has shape {inputs.shape}; expected (n, {c.input_dim})")
    if targets.ndim != 2 or targets.shape[1] != c.output_dim:
      raise ValueError(f"{name}.targets has shape {targets.shape}; expected (n, {c.output_dim})")
    if len(inputs) != len(targets):
      raise ValueError(f"{name}: {len(inputs)} inputs but {len(targets)} targets")
    if len(inputs) == 0:
      raise ValueError(f"{name} is empty (0 transitions)")
    for field, array in (("inputs", inputs), ("targets", targets)):
      bad = ~np.isfinite(array)
      if bad.any():
        rows = np.unique(np.nonzero(bad)[0])
        raise ValueError(f"{name}.{field} has {len(rows)} row(s) with non-finite values "
                         f"(first: row {rows[0]}); drop them before training")

  def split_holdout(self, data: Dataset, key: jax.Array, n: jax.Array | int | None = None,
                    n_hold: jax.Array | int | None = None) -> tuple[Dataset, Dataset]:
    """Random (train, holdout) split of the first ``n`` rows of ``data`` (default: all) with
    ``n_hold`` (default ``config.holdout_size(n)``) held out; both may be traced. Without ``n``:
    train has n - n_hold rows, holdout n_hold. With ``n``: train keeps ``data``'s row count
    (its first n - n_hold rows are the split) and holdout has ``config.holdout_size(rows)`` (its
    first n_hold). Padding rows past n never change the split of the first n."""
    rows = data.inputs.shape[0]
    take = lambda idx: Dataset(data.inputs[idx], data.targets[idx])
    if n is None:
      n_hold = self.config.holdout_size(rows) if n_hold is None else n_hold
      order = _row_order(key, rows, rows)
      return take(order[n_hold:]), take(order[:n_hold])
    order = _row_order(key, rows, n)
    return take(jnp.roll(order, -n_hold)), take(order[:self.config.holdout_size(rows)])

  def _prepare_fit(self, data: Dataset, n: jax.Array, n_hold: jax.Array, key_split: jax.Array,
                   key_boot: jax.Array):
    """The first n of ``data``'s rows split, normalised and resampled (``fit``, in one jit)."""
    train, hold = self.split_holdout(data, key_split, n, n_hold)
    normaliser = Normaliser.from_data(train, n - n_hold)
    bootstrap = self.bootstrap_indices(key_boot, n - n_hold, data.inputs.shape[0])
    return train, hold, normaliser, bootstrap

  def _fit_epoch(self, state, best, train, bootstrap, n_train, hold, n_hold, key):
    """One epoch of ``fit`` (one jit): train on the first ``n_train`` rows (0: no step, to
    score the starting parameters with the same program), score the holdout, and keep each
    member's best. ``best`` = (params, holdout mse (B,), holdout nll (B,))."""
    state, metrics = self.train_epoch(state, train, bootstrap, key, n_train)
    scores = self.evaluate(state, hold, n_hold)
    best_params, best_mse, improved = _keep_best(state.params, best[0], scores["mse"], best[1],
                                                 self.config.improvement_threshold)
    best = (best_params, best_mse, jnp.where(improved, scores["nll"], best[2]))
    row = {"loss": metrics["loss"], "train_mse": jnp.mean(metrics["train_mse"]),
           "holdout_mse": jnp.mean(scores["mse"]), "holdout_nll": jnp.mean(scores["nll"]),
           "skipped": metrics["skipped"], "improved": jnp.any(improved)}
    return state, best, row

  def fit(self, state: EnsembleState, data: Dataset, key: jax.Array,
          progress: Callable[[int, dict], None] | None = None,
          max_epochs: int | None = None,
          capacity: int | None = None,
          refit_normaliser: bool = True) -> tuple[EnsembleState, dict]:
    """Trains to early stop on a holdout split of ``data`` (see module doc).

    Args:
      state: starting ``EnsembleState`` (warm start: parameters and Adam moments are kept).
      data: all transitions; ``holdout_fraction`` of them are held out.
      key: PRNG key; same key and data give the same result.
      progress: optional ``progress(epoch, metrics)`` called after every epoch (host floats).
      max_epochs: overrides ``config.max_epochs`` for this call.
      capacity: the most transitions later fits will see (e.g. the buffer's): the data is
        padded to it on the host, so every fit up to it runs the same two compiled programs
        (split + normaliser + bootstrap, and one epoch); the padding is never trained on or
        scored. The split, bootstrap and shuffles do not depend on the padding; only the float
        sums' order does. None: exactly this data's size.
      refit_normaliser: fit the normaliser to this data's training split (the main job's rounds);
        False keeps ``state``'s, so a warm start is the same function of the physical inputs
        (fine-tuning a prior on data of other statistics).
    Returns:
      (state with each member's best parameters, summary dict: epochs, best holdout mse/nll per
      member, skipped minibatches, history of per-epoch means).
    """
    c = self.config
    max_epochs = c.max_epochs if max_epochs is None else max_epochs
    require_positive_int("max_epochs", max_epochs)
    _require_optimiser_state(state)  # before any compile (train_steps again, at trace time)
    self.check_data(data)
    n = len(data.inputs)
    n_hold = self.config.holdout_size(n)
    n_train = n - n_hold
    if n_train < c.batch_size:
      raise ValueError(f"batch_size={c.batch_size} is larger than the {n_train} training "
                       f"transitions left after holding out {c.holdout_fraction:.0%} of {n}")
    if capacity is not None and capacity < n:
      raise ValueError(f"capacity={capacity} is smaller than the {n} transitions given")
    rows = n if capacity is None else capacity
    padded = Dataset(*(jnp.asarray(np.pad(np.asarray(a, np.float32), ((0, rows - n), (0, 0))))
                       for a in data))
    key_split, key_boot, key_epochs = jax.random.split(key, 3)
    n_train, n_hold = jnp.int32(n_train), jnp.int32(n_hold)
    train, hold, normaliser, bootstrap = self._jit_prepare_fit(padded, jnp.int32(n), n_hold,
                                                               key_split, key_boot)
    if refit_normaliser:
      state = state.replace(normaliser=normaliser)
    inf = jnp.full(c.num_members, jnp.inf, jnp.float32)  # not weak-typed: one compile
    epoch_keys = jax.random.split(key_epochs, max_epochs)
    _, best, _ = self._jit_fit_epoch(state, (state.params, inf, inf), train, bootstrap,
                                     jnp.int32(0), hold, n_hold, epoch_keys[0])  # the start
    history, since_improved, skipped = [], 0, 0
    for epoch, epoch_key in enumerate(epoch_keys):
      state, best, row = self._jit_fit_epoch(state, best, train, bootstrap, n_train, hold,
                                             n_hold, epoch_key)
      row = jax.device_get(row)  # the one host sync of an epoch
      improved = bool(row.pop("improved"))
      row = {"epoch": epoch + 1, **{k: float(v) for k, v in row.items() if k != "skipped"},
             "skipped": int(row["skipped"])}
      skipped += row["skipped"]
      history.append(row)
      if progress is not None:
        progress(epoch + 1, row)
      since_improved = 0 if improved else since_improved + 1
      if since_improved >= c.patience:
        break
    state = state.replace(params=best[0])
    summary = {"epochs": len(history), "train_size": int(n_train), "holdout_size": int(n_hold),
               "holdout_mse": np.asarray(best[1]).tolist(),
               "holdout_nll": np.asarray(best[2]).tolist(),
               "skipped_minibatches": skipped, "history": history}
    return state, summary


def _row_order(key: jax.Array, rows: int, n: jax.Array | int) -> jax.Array:
  """(rows,) int32: a random order of the rows 0..n-1, then the rows n..rows-1 (any order).
  Row i's random draw depends only on (key, i) (threefry is counter-based), and ties fall to the
  lower index, so the first n entries are the same for every rows >= n."""
  index = jnp.arange(rows, dtype=jnp.int32)
  bits = jax.random.bits(key, (rows,), jnp.uint32)
  return jnp.lexsort((index, bits, index >= n)).astype(jnp.int32)


def _keep_best(params, best_params, mse, best_mse, threshold):
  """Per member: take ``params`` where its holdout mse improved by ``threshold`` (relative)."""
  improved = (best_mse - mse) > threshold * jnp.abs(best_mse)
  improved = improved | ~jnp.isfinite(best_mse) & jnp.isfinite(mse)

  def select(new, old):  # every parameter has the member axis first
    return jnp.where(improved.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)

  return jax.tree.map(select, params, best_params), jnp.where(improved, mse, best_mse), improved


def _require_optimiser_state(state: EnsembleState) -> None:
  """Training needs ``state.opt_state``; a ``for_inference()`` state has none."""
  if state.opt_state is None:
    raise ValueError("state.opt_state is None (EnsembleState.for_inference()): training needs "
                     "the optimiser state of init, fit or a checkpoint")


def _all_finite(tree) -> jax.Array:
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(tree)]))

