"""The one place where the JAX backend decides how programs are built.

Several choices depend on the device a program runs on: whether CEM loops are unrolled, how the
ensemble's dense layers lay out their outputs, whether MJX robots are vmapped or mapped one after
another, which physics engine ``backend='auto'`` means, and whether the fused Pallas kernels
compile or run in Pallas's interpreter. Each config that makes such a choice has a ``platform``
setting (``None``: JAX's default backend, ``backend()``); pass ``platform='gpu'`` on a CPU to
build the accelerator's structure (tests do), with the numbers of that structure.
"""

from __future__ import annotations

import jax

PLATFORMS = ("cpu", "gpu", "tpu")


def backend() -> str:
  """JAX's default backend: 'cpu', 'gpu' or 'tpu'."""
  return jax.default_backend()


def check_platform(platform: str | None, name: str = "platform") -> None:
  """``platform`` must be None or one of ``PLATFORMS`` (checked without starting JAX)."""
  if platform is not None and platform not in PLATFORMS:
    raise ValueError(f"{name}={platform!r} must be None (JAX's default backend) or one of "
                     f"{PLATFORMS}")


def resolve(platform: str | None = None) -> str:
  """``platform``, or JAX's default backend where it is None."""
  check_platform(platform)
  return backend() if platform is None else platform


def is_cpu(platform: str | None = None) -> bool:
  return resolve(platform) == "cpu"


def kernels_compile() -> bool:
  """Whether the Pallas (Triton) kernels of ``model.fused_mlp`` compile here (a GPU backend);
  elsewhere they run in Pallas's interpreter."""
  return backend() == "gpu"
