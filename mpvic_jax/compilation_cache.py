"""JAX's persistent compilation cache for the command-line jobs.

On a GPU the main job at its default scale spends most of its time compiling
(docs/journal/main_job.md, "On GPUs"); with the cache a second run with the same shapes loads
the compiled programs instead. ``python -m mpvic_jax.explore``, ``.evaluate`` and ``.compare`` call
``enable_compilation_cache()`` first. The library itself and the benchmarks (which time
compilation) leave JAX's setting alone.

Where: ``JAX_COMPILATION_CACHE_DIR`` if set (JAX's own variable), else
``$XDG_CACHE_HOME/mpvic_jax/xla`` (``~/.cache/mpvic_jax/xla``). ``MPVIC_JAX_COMPILATION_CACHE=0``
turns it off. A cached program is the same executable, so results are unchanged. JAX does not
cache programs with host callbacks (the C-engine physics backend), so on a CPU only the model,
training and planning programs are cached.
"""

from __future__ import annotations

import os
import pathlib

import jax

OFF_VARIABLE = "MPVIC_JAX_COMPILATION_CACHE"
MIN_COMPILE_S = 0.5  # programs that compile faster are not worth a disk entry


def default_directory() -> pathlib.Path:
  base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
  return pathlib.Path(base) / "mpvic_jax" / "xla"


def enable_compilation_cache() -> pathlib.Path | None:
  """Turns the persistent cache on (see the module doc); returns its directory, or None when
  ``MPVIC_JAX_COMPILATION_CACHE=0``. A directory JAX already has (e.g. from
  ``JAX_COMPILATION_CACHE_DIR``) is kept."""
  if os.environ.get(OFF_VARIABLE, "1") == "0":
    return None
  current = jax.config.jax_compilation_cache_dir
  if current:
    return pathlib.Path(current)
  directory = default_directory()
  try:
    directory.mkdir(parents=True, exist_ok=True)
  except OSError:
    return None  # an unwritable home: run without the cache rather than fail
  jax.config.update("jax_compilation_cache_dir", str(directory))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
  return directory
