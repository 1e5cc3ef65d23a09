"""Argument checks shared by the configs: each raises ValueError naming the field and its range."""

from __future__ import annotations

from typing import Any

import numpy as np


def require_positive_int(name: str, value: Any) -> None:
  """``value`` must be an integer (not a bool) >= 1."""
  if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
    raise ValueError(f"{name}={value!r} must be an integer >= 1")
