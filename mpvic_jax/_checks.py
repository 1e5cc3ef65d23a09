"""Argument checks shared by the configs: each raises ValueError naming the field and its range;
``as_config`` turns a nested config read back from a settings file into its class."""

from __future__ import annotations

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


def as_config(name: str, value: Any, cls: type) -> Any:
  """``value`` as a ``cls`` config: itself, or built from a dict (a settings file read back);
  ``ValueError`` naming ``name`` for anything else, or for fields ``cls`` does not have."""
  if isinstance(value, dict):
    try:
      value = cls(**value)
    except TypeError as err:  # a field the config does not have
      raise ValueError(f"{name}={value!r}: {err}") from None
  if not isinstance(value, cls):
    raise ValueError(f"{name}={value!r} must be a {cls.__name__}")
  return value
