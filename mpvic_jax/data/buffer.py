"""Fixed-capacity transition buffer: pure arrays plus counters, appended to inside jit.

The exploration appends the transitions of N parallel robots after every step (``append`` takes
any leading batch shape, e.g. (T, N) from ``ImpedanceEnv.rollout``). Only ``valid`` transitions
are stored (a diverged robot's is dropped and counted). When full, the oldest rows are overwritten
(ring buffer). The buffer is a pytree, so it is checkpointed with the rest of the run state.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import sharding
from mpvic_jax._checks import require_positive_int
from mpvic_jax.model.dataset import Dataset, dataset_from_fields

FIELDS = {"obs": 6, "stiffness": 3, "force": 3, "target": 3, "next_obs": 6}
PREV = "prev_stiffness"  # (3,) N/m, kept only for a model that takes it (``create``)
ALL_FIELDS = (*FIELDS, PREV)  # every field of a transition that data files keep


@flax.struct.dataclass
class TransitionBuffer:
  """Rows 0..size-1 of each (capacity, d) field hold stored transitions (in ring order).

  Attributes:
    obs, next_obs: (capacity, 6) TCP position (m) and velocity (m/s) relative to home.
    stiffness, force, target: (capacity, 3) N/m, N, m.
    prev_stiffness: (capacity, 3) N/m, the stiffness commanded in the step before; None for a
      model without that input (a checkpoint then holds what it held before the field existed).
    size: int32, rows filled (<= capacity).
    cursor: int32, next row to write.
    added: int32, valid transitions appended so far (including overwritten ones).
    rejected: int32, invalid (diverged) transitions dropped so far.
  """
  obs: jax.Array
  stiffness: jax.Array
  force: jax.Array
  target: jax.Array
  next_obs: jax.Array
  size: jax.Array
  cursor: jax.Array
  added: jax.Array
  rejected: jax.Array
  prev_stiffness: jax.Array | None = None

  @property
  def capacity(self) -> int:
    return self.obs.shape[0]

  @property
  def fields(self) -> tuple[str, ...]:
    """The transition fields it keeps: ``FIELDS``, and ``PREV`` where it keeps that."""
    return ALL_FIELDS if self.prev_stiffness is not None else tuple(FIELDS)


def create(capacity: int, prev_stiffness: bool = False) -> TransitionBuffer:
  """An empty buffer of ``capacity`` rows; ``prev_stiffness``: keep each transition's
  ``prev_stiffness`` too (for a model that takes it)."""
  require_positive_int("capacity", capacity)
  zero = jnp.zeros((), jnp.int32)
  fields = {name: jnp.zeros((capacity, dim), jnp.float32) for name, dim in FIELDS.items()}
  prev = jnp.zeros((capacity, 3), jnp.float32) if prev_stiffness else None
  return TransitionBuffer(**fields, size=zero, cursor=zero, added=zero, rejected=zero,
                          prev_stiffness=prev)


def append(buffer: TransitionBuffer, transitions) -> TransitionBuffer:
  """Stores the valid rows of ``transitions`` (an ``env.Transition`` with any leading shape).

  Jittable. At most ``capacity`` transitions may be appended in one call.
  """
  valid = jnp.asarray(transitions.valid, bool).reshape(-1)
  count = valid.shape[0]
  if count > buffer.capacity:
    raise ValueError(f"cannot append {count} transitions at once to a buffer of capacity "
                     f"{buffer.capacity}")
  rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
  rows = jnp.where(valid, (buffer.cursor + rank) % buffer.capacity, buffer.capacity)  # OOB = drop
  updates = {}
  for name in buffer.fields:
    dim = getattr(buffer, name).shape[1]
    values = jnp.asarray(getattr(transitions, name), jnp.float32).reshape(count, dim)
    updates[name] = getattr(buffer, name).at[rows].set(values, mode="drop")
  stored = jnp.sum(valid.astype(jnp.int32))
  return buffer.replace(**updates, size=jnp.minimum(buffer.size + stored, buffer.capacity),
                        cursor=(buffer.cursor + stored) % buffer.capacity,
                        added=buffer.added + stored, rejected=buffer.rejected + count - stored)


def to_dataset(buffer: TransitionBuffer) -> Dataset:
  """The stored rows as a model ``Dataset`` of host (numpy) arrays (with ``prev_stiffness`` among
  the inputs where the buffer keeps it): built on the host so that a new size compiles nothing
  (``ProbabilisticEnsemble.fit`` pads it to a capacity)."""
  data = as_numpy(buffer)
  if len(data["obs"]) == 0:
    raise ValueError("the buffer is empty (size 0)")
  return dataset_from_fields(data, PREV in data, xp=np)


def as_numpy(buffer: TransitionBuffer) -> dict[str, np.ndarray]:
  """The stored rows of each kept field (``TransitionBuffer.fields``) as numpy arrays (e.g. for
  ``np.savez``)."""
  names = buffer.fields
  host = sharding.to_host({"size": buffer.size, **{name: getattr(buffer, name) for name in names}})
  return {name: host[name][:int(host["size"])] for name in names}  # sliced on the host
