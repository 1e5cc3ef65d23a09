"""Argument checks shared by the configs: each raises ValueError naming the field and its range."""

from __future__ import annotations

import math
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
                  low_open: bool = False, unit: str = "") -> None:
  """``value`` must be a finite real number (not a bool) with low <= value <= high (low < value
  with ``low_open``)."""
  ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
  ok = ok and math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
  if ok:
    return
  if high == math.inf:
    bound = f"{'>' if low_open else '>='} {low}"
  else:
    bound = f"in {'(' if low_open else '['}{low}, {high}]"
  raise ValueError(f"{name}={value!r} must be a finite number {bound}{unit}")
