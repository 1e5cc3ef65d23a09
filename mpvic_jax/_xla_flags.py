"""XLA flags that mpvic_jax sets before JAX starts its backends.

Two CPU-backend defaults, each added to ``XLA_FLAGS`` unless the user already set that flag:

* ``--xla_backend_optimization_level=2``: batched MJX on XLA's CPU backend is pathologically slow
  at the default LLVM optimisation level (O3), far faster at level 2 (docs/journal/speed.md, "CPU
  speed").
* ``--xla_cpu_experimental_ynn_fusion_type=`` (empty: no YNNPACK fusions): with them, XLA fused
  the ensemble's whole forward pass and the mean over its members into one YNNPACK subgraph,
  which ran a vmapped ensemble-mean plan (the task planner over its trials) slower; without
  them every planning preset, the batched exploration plans and a training epoch were as fast or
  faster (docs/journal/speed.md, "YNNPACK fusions off").

Both only change how the CPU backend compiles; a GPU's programs are untouched. Set
``MPVIC_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` untouched.
"""

from __future__ import annotations

import os
import sys
import warnings

OPT_LEVEL_FLAG = "--xla_backend_optimization_level"
DEFAULT_OPT_LEVEL = 2
YNN_FUSION_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
# (flag, value) in the order they are appended
DEFAULT_FLAGS = ((OPT_LEVEL_FLAG, str(DEFAULT_OPT_LEVEL)), (YNN_FUSION_FLAG, ""))


def missing_default_flags(flags: str) -> list[str]:
  """The ``flag=value`` words of ``DEFAULT_FLAGS`` that ``flags`` (an ``XLA_FLAGS`` value) does
  not set (any value the user chose wins)."""
  chosen = {word.split("=", 1)[0] for word in flags.split()}
  return [f"{flag}={value}" for flag, value in DEFAULT_FLAGS if flag not in chosen]


def with_default_flags(flags: str) -> str:
  """``flags`` with ``missing_default_flags(flags)`` appended."""
  return " ".join([flags.strip(), *missing_default_flags(flags)]).strip()


def apply_default_xla_flags() -> None:
  """Adds ``DEFAULT_FLAGS`` to XLA_FLAGS (idempotent, respects user choices)."""
  if os.environ.get("MPVIC_KEEP_XLA_FLAGS", "0") == "1":
    return
  flags = os.environ.get("XLA_FLAGS", "")
  added = missing_default_flags(flags)
  if not added:
    return
  os.environ["XLA_FLAGS"] = with_default_flags(flags)
  jax_mod = sys.modules.get("jax")
  if jax_mod is not None and _backends_initialised(jax_mod):
    warnings.warn(
        "mpvic_jax was imported after JAX initialised its backends, so its CPU flags "
        f"({' '.join(added)}) cannot take effect; import mpvic_jax first or set XLA_FLAGS "
        "yourself.", RuntimeWarning, stacklevel=3)


def _backends_initialised(jax_mod) -> bool:
  try:
    from jax._src import xla_bridge  # pylint: disable=import-outside-toplevel
    return bool(getattr(xla_bridge, "_backends", {}))
  except Exception:  # pragma: no cover - private API moved; assume the worst is not true
    return False
