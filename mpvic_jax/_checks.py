"""Argument checks shared by the configs: each raises ValueError naming the field and its range;
and ``changed_saved_settings``, which resumable jobs use to refuse a resume with other settings."""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Any

import numpy as np


def require_positive_int(name: str, value: Any) -> None:
  """``value`` must be an integer (not a bool) >= 1."""
  if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
    raise ValueError(f"{name}={value!r} must be an integer >= 1")


def require_nonnegative_int(name: str, value: Any) -> None:
  """``value`` must be an integer (not a bool) >= 0 (e.g. a seed)."""
  if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
    raise ValueError(f"{name}={value!r} must be an integer >= 0")


def require_float(name: str, value: Any, low: float = -math.inf, high: float = math.inf,
                  low_open: bool = False, unit: str = "", allow_inf: bool = False) -> None:
  """``value`` must be a finite real number (not a bool) with low <= value <= high (low < value
  with ``low_open``); with ``allow_inf`` +inf passes too (``unit`` then says what it means)."""
  ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
  if ok and allow_inf and value == math.inf:
    return
  ok = ok and math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
  if ok:
    return
  if high == math.inf:
    bound = f"{'>' if low_open else '>='} {low}"
  else:
    bound = f"in {'(' if low_open else '['}{low}, {high}]"
  raise ValueError(f"{name}={value!r} must be a finite number {bound}{unit}")


def require_writable_dir(path, flag: str) -> None:
  """Creates directory ``path`` (with its parents) and checks that a file can be written there;
  raises ``ValueError`` naming the command-line ``flag`` otherwise."""
  path = pathlib.Path(path)
  try:
    path.mkdir(parents=True, exist_ok=True)
    probe = path / f".write_test{os.getpid()}"  # one per process (several may share path)
    probe.write_text("")
    probe.unlink()
  except OSError as err:
    raise ValueError(f"{flag} {path} is not writable: {err}") from err


def with_legacy_default(saved: dict, dotted_key: str, value) -> dict:
  """``saved`` settings (read back from JSON) with ``dotted_key`` (e.g. ``"pets.bound_handling"``)
  set to ``value`` where a run saved before that setting existed lacks it: the value such runs
  had, so ``changed_settings`` lets them resume. Parents missing too are left alone."""
  *parents, last = dotted_key.split(".")
  node = saved
  for key in parents:
    node = node.get(key) if isinstance(node, dict) else None
  if isinstance(node, dict):
    node.setdefault(last, value)
  return saved


def changed_saved_settings(path, wanted: dict, legacy_defaults: dict | None = None) -> list[str]:
  """``changed_settings`` of the settings JSON at ``path`` against ``wanted``, after
  ``with_legacy_default`` for each ``{dotted_key: value}`` of ``legacy_defaults`` (settings added
  since older runs were saved, with the value those runs had)."""
  saved = json.loads(pathlib.Path(path).read_text())
  for dotted_key, value in (legacy_defaults or {}).items():
    saved = with_legacy_default(saved, dotted_key, value)
  return changed_settings(saved, wanted)


def changed_settings(saved: dict, wanted: dict, prefix: str = "") -> list[str]:
  """Dotted names of the entries of ``wanted`` (e.g. ``{"env": dataclasses.asdict(config)}``)
  whose value ``saved`` (the same, read back from JSON) lacks or holds differently; nested dicts
  are compared entry by entry, values as JSON (a tuple equals the list it was saved as)."""
  changed = []
  for key, value in wanted.items():
    old = saved.get(key) if isinstance(saved, dict) else None
    if isinstance(value, dict) and isinstance(old, dict):
      changed += changed_settings(old, value, f"{prefix}{key}.")
    elif json.dumps(old, default=str) != json.dumps(value, default=str):
      changed.append(prefix + key)
  return sorted(changed)
