"""Model-learning data: the model's inputs and targets, and the normaliser fitted to them.

A transition ``(s, K, f, s_r, s')`` becomes the input ``x = [s (6), K (3), f (3), s_r (3)]``
(15) and the target ``Δs = s' - s`` (6): TCP position m and velocity m/s relative to home,
stiffness N/m, sensed force N, target m. A model of a controller that filters its gains (franky's
tracker: K moves to each new setting with a time constant) also takes the stiffness commanded in
the step before, ``K_prev`` (3): ``x = [s, K, f, s_r, K_prev]`` (18), the filter's hidden state
(``PREV_STIFFNESS_INPUT_DIM``; docs/journal/robot.md, "The filtered stiffness, a hidden state").
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp


class Dataset(NamedTuple):
  """Model-learning data. inputs: (n, input_dim); targets: (n, output_dim) state changes Δs."""
  inputs: jax.Array
  targets: jax.Array


INPUT_DIM = 15  # [s, K, f, s_r]
PREV_STIFFNESS_INPUT_DIM = 18  # [s, K, f, s_r, K_prev]


def model_inputs(obs, stiffness, force, target, xp=jnp, prev_stiffness=None) -> jax.Array:
  """Concatenates (..., 6), (..., 3), (..., 3), (..., 3) into the model input (..., 15), and
  ``prev_stiffness`` (..., 3) N/m where given into (..., 18). ``xp``: the array module
  (``numpy`` builds it on the host, compiling nothing)."""
  parts = [obs, stiffness, force, target]
  return xp.concatenate(parts if prev_stiffness is None else parts + [prev_stiffness], axis=-1)


def dataset_from_transitions(obs, stiffness, force, target, next_obs, xp=jnp,
                             prev_stiffness=None) -> Dataset:
  """A ``Dataset`` from transition arrays of shape (n, ...) (e.g. ``env.Transition`` fields);
  ``xp`` and ``prev_stiffness`` as in ``model_inputs``."""
  obs, stiffness, force, target, next_obs = (xp.asarray(a, xp.float32) for a in
                                             (obs, stiffness, force, target, next_obs))
  if prev_stiffness is not None:
    prev_stiffness = xp.asarray(prev_stiffness, xp.float32)
  return Dataset(model_inputs(obs, stiffness, force, target, xp, prev_stiffness), next_obs - obs)


def dataset_from_fields(fields, prev_stiffness: bool = False, xp=jnp) -> Dataset:
  """``dataset_from_transitions`` of a mapping with the transition fields obs, stiffness, force,
  target, next_obs (n, ...) and, with ``prev_stiffness`` (a model of ``PREV_STIFFNESS_INPUT_DIM``
  inputs), prev_stiffness (n, 3); a mapping without it (a file from before it was kept) is a
  ``ValueError``."""
  if prev_stiffness and "prev_stiffness" not in fields:
    raise ValueError("these transitions have no prev_stiffness (kept since schema version 8), "
                     "which a model of 18 inputs needs; collect them again")
  return dataset_from_transitions(*(fields[f] for f in
                                    ("obs", "stiffness", "force", "target", "next_obs")),
                                  xp=xp, prev_stiffness=fields["prev_stiffness"]
                                  if prev_stiffness else None)


@flax.struct.dataclass
class Normaliser:
  """Per-feature statistics (training data): inputs (input_dim,), targets (output_dim,)."""
  input_mean: jax.Array
  input_std: jax.Array
  target_mean: jax.Array
  target_std: jax.Array

  @classmethod
  def identity(cls, input_dim: int, output_dim: int) -> "Normaliser":
    return cls(jnp.zeros(input_dim), jnp.ones(input_dim), jnp.zeros(output_dim),
               jnp.ones(output_dim))

  @classmethod
  def from_data(cls, data: Dataset, n: jax.Array | int | None = None) -> "Normaliser":
    """Mean and std of each feature over the first ``n`` rows (default: all; may be traced);
    a (near-)constant feature gets std 1."""
    def stats(a):
      mean = leading_rows_mean(a, n, axis=0)
      std = jnp.sqrt(leading_rows_mean((a - mean) ** 2, n, axis=0))
      return mean, jnp.where(std < 1e-6, 1.0, std)
    return cls(*stats(data.inputs), *stats(data.targets))


def leading_rows_mean(a: jax.Array, n: jax.Array | int | None, axis, row_axis: int = 0):
  """Mean of ``a`` over ``axis`` counting only the first ``n`` entries along ``row_axis``
  (default: all; ``n`` may be traced): the padding rows past n are ignored."""
  rows = a.shape[row_axis]
  shape = [1] * a.ndim
  shape[row_axis] = rows
  valid = jnp.broadcast_to((jnp.arange(rows) < (rows if n is None else n)).reshape(shape), a.shape)
  return jnp.sum(jnp.where(valid, a, 0.0), axis=axis) / jnp.sum(valid, axis=axis)

