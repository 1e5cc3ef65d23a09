"""Run checkpoints with orbax's ``CheckpointManager``: a pytree of arrays plus the config as JSON.

Each step's folder holds three items: ``state`` (any pytree of arrays, e.g. the ensemble state,
the transition buffer and counters, saved with ``StandardSave``), ``config`` (a JSON dict) and
``integrity`` (a JSON dict with a SHA-256 digest of every array). ``restore`` recomputes the digest,
so a truncated or corrupted step raises ``CheckpointError`` naming the step, while the other steps
stay restorable (``restore(template, step=...)``). orbax writes each step to a temporary folder and
renames it when complete, so a process killed while saving leaves no half-written step behind.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mpvic_jax import sharding
from mpvic_jax._checks import require_positive_int


class CheckpointError(RuntimeError):
  """A checkpoint step is missing, unreadable or does not match its recorded digest."""


def tree_digest(tree: Any) -> str:
  """SHA-256 over every leaf's dtype, shape and bytes, in tree order."""
  digest = hashlib.sha256()
  for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
    array = np.asarray(jax.device_get(leaf))
    digest.update(f"{jax.tree_util.keystr(path)}|{array.dtype}|{array.shape}|".encode())
    digest.update(np.ascontiguousarray(array).tobytes())
  return digest.hexdigest()


def _stored_leaves(tree: Any) -> dict[str, Any]:
  """The leaves orbax stores, keyed by their index in tree order. Zero-size arrays (e.g. an MJX
  ``Data``'s ``act`` for a model without actuator state) are left out: orbax refuses them, and
  the template restores them."""
  return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(tree)) if np.size(leaf)}


def _from_stored_leaves(template: Any, stored: dict[str, Any]) -> Any:
  """Inverse of ``_stored_leaves``: the template's structure, zero-size leaves from it."""
  leaves, treedef = jax.tree.flatten(template)
  return jax.tree.unflatten(treedef, [stored[f"{i:05d}"] if np.size(leaf) else
                                      np.zeros(np.shape(leaf), np.asarray(leaf).dtype)
                                      for i, leaf in enumerate(leaves)])


class Checkpointer:
  """Saves and restores numbered steps in ``directory``, keeping the last ``max_to_keep``."""

  def __init__(self, directory: str | os.PathLike, max_to_keep: int = 3):
    require_positive_int("max_to_keep", max_to_keep)
    self.directory = pathlib.Path(directory).absolute()
    self._manager = ocp.CheckpointManager(
        self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        item_names=("state", "config", "integrity"))

  def steps(self) -> list[int]:
    """Saved steps, oldest first."""
    self._manager.reload()
    return sorted(self._manager.all_steps())

  def latest_step(self) -> int | None:
    steps = self.steps()
    return steps[-1] if steps else None

  def save(self, step: int, state: Any, config: dict) -> None:
    """Writes ``state`` (pytree of arrays) and ``config`` (JSON-able dict) as ``step``; blocks
    until the step is complete on disk."""
    if not isinstance(step, (int, np.integer)) or step < 0:
      raise ValueError(f"step={step!r} must be an integer >= 0")
    state = sharding.to_host(state)  # also arrays spread over several hosts
    integrity = {"sha256": tree_digest(state), "leaves": len(jax.tree.leaves(state))}
    self._manager.save(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardSave(_stored_leaves(state)), config=ocp.args.JsonSave(config),
        integrity=ocp.args.JsonSave(integrity)), force=True)
    self._manager.wait_until_finished()

  def restore(self, template: Any, step: int | None = None) -> tuple[Any, dict]:
    """Restores ``step`` (default: the latest) into the structure of ``template``.

    Returns (state, config). Raises ``CheckpointError`` if there is no such step or it is damaged.
    """
    steps = self.steps()
    if not steps:
      raise CheckpointError(f"no checkpoints in {self.directory}")
    step = steps[-1] if step is None else int(step)
    if step not in steps:
      raise CheckpointError(f"no checkpoint step {step} in {self.directory}; saved steps: {steps}")
    others = [s for s in steps if s != step]
    hint = (f"; the other saved steps {others} are unaffected: restore one with step=N, or "
            f"delete {self.directory / str(step)} to make the previous one the latest"
            if others else "")
    template = jax.device_get(template)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _stored_leaves(template))
    try:
      restored = self._manager.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract), config=ocp.args.JsonRestore(),
          integrity=ocp.args.JsonRestore()))
    except Exception as err:  # orbax/tensorstore raise many types for damaged files
      raise CheckpointError(f"checkpoint step {step} in {self.directory} is unreadable "
                            f"({type(err).__name__}: {str(err)[:300]}){hint}") from err
    state = _from_stored_leaves(template, restored["state"])
    for path, want, got in zip(jax.tree_util.tree_leaves_with_path(template),
                               jax.tree.leaves(template), jax.tree.leaves(state)):
      if np.shape(got) != np.shape(want) or np.asarray(got).dtype != np.asarray(want).dtype:
        raise CheckpointError(
            f"checkpoint step {step} in {self.directory} is unreadable for this config: "
            f"{jax.tree_util.keystr(path[0])} is saved as {np.asarray(got).dtype}"
            f"{list(np.shape(got))}, expected {np.asarray(want).dtype}{list(np.shape(want))} "
            f"(was the config changed after saving?)")
    expected = (restored["integrity"] or {}).get("sha256")
    if expected != tree_digest(state):
      raise CheckpointError(f"checkpoint step {step} in {self.directory} does not match the "
                            f"digest recorded when it was saved (corrupted){hint}")
    return state, restored["config"]

  def close(self) -> None:
    self._manager.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
