"""XLA flags that mpvic_jax sets before JAX starts its backends.

Batched MJX on XLA's CPU backend is pathologically slow at the default LLVM optimisation level
(O3): a vmapped Panda step ran ~25x faster at level 2 (see docs/speed.md, "CPU speed"). We
therefore add ``--xla_backend_optimization_level=2`` to ``XLA_FLAGS`` unless the user already
chose a level.
Set ``MPVIC_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` untouched.
"""

from __future__ import annotations

import os
import sys
import warnings

OPT_LEVEL_FLAG = "--xla_backend_optimization_level"
DEFAULT_OPT_LEVEL = 2


def apply_default_xla_flags() -> None:
  """Adds the CPU optimisation-level fix to XLA_FLAGS (idempotent, respects user choices)."""
  if os.environ.get("MPVIC_KEEP_XLA_FLAGS", "0") == "1":
    return
  flags = os.environ.get("XLA_FLAGS", "")
  if OPT_LEVEL_FLAG in flags:
    return
  os.environ["XLA_FLAGS"] = f"{flags} {OPT_LEVEL_FLAG}={DEFAULT_OPT_LEVEL}".strip()
  jax_mod = sys.modules.get("jax")
  if jax_mod is not None and _backends_initialised(jax_mod):
    warnings.warn(
        "mpvic_jax was imported after JAX initialised its backends, so the CPU fix "
        f"{OPT_LEVEL_FLAG}={DEFAULT_OPT_LEVEL} cannot take effect; import mpvic_jax first or "
        "set XLA_FLAGS yourself.", RuntimeWarning, stacklevel=3)


def _backends_initialised(jax_mod) -> bool:
  try:
    from jax._src import xla_bridge  # pylint: disable=import-outside-toplevel
    return bool(getattr(xla_bridge, "_backends", {}))
  except Exception:  # pragma: no cover - private API moved; assume the worst is not true
    return False
