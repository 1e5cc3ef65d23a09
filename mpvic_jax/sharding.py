"""Spreading a batch of robots (exploration envs, evaluation trials) over JAX devices.

One 1-D mesh over the chosen devices, axis ``"batch"``: per-robot state is split along its
leading axis, everything else (model, buffer, keys) replicated; jit then partitions every call
the same way (GSPMD), so the numbers equal one device's up to float rounding. One device gets
plain committed arrays (so that the first call of a jitted chunk, on fresh arrays, and later
ones, on its outputs, share one compiled program). Used by ``python -m mpvic_jax.explore
--devices`` and ``python -m mpvic_jax.evaluate --devices``.

  devices = resolve_devices(parse_devices("all"), num_envs, "num_envs")
  env_state = split_batch(env_state, devices)      # (num_envs, ...) leaves, split
  model_state = replicate(model_state, devices)    # whole on every device

``ProbabilisticEnsemble(config, batch_devices=devices)`` trains data-parallel instead: each
minibatch's rows split over the devices, the gradients summed across them by XLA.

Several hosts (``--distributed``): every process runs the same program on the same seed;
``initialize_distributed`` joins them (``jax.distributed``), after which ``jax.devices()`` lists
every host's devices and the mesh spans them. Host copies then go through ``to_host`` (a
collective: every process calls it), and only the primary process writes files.
"""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

from mpvic_jax._checks import require_nonnegative_int

AXIS = "batch"


def parse_devices(text: str, flag: str = "--devices") -> int:
  """A command-line device count: 'all' -> 0 (every device), 'N' -> N >= 1."""
  if text != "all" and not (text.isdigit() and int(text) >= 1):
    raise ValueError(f"{flag}={text!r} must be a count >= 1 or 'all'")
  return 0 if text == "all" else int(text)


def resolve_devices(devices: int, batch: int, batch_name: str) -> list:
  """The first ``devices`` JAX devices (0 = all of them), checked against the ``batch`` size
  (named ``batch_name`` in the error) that is split over them."""
  available = jax.devices()
  if not isinstance(devices, int) or isinstance(devices, bool) or devices < 0:
    raise ValueError(f"devices={devices!r} must be an integer >= 0 (0 = all {len(available)})")
  count = devices or len(available)
  if count > len(available):
    raise ValueError(f"devices={devices} but only {len(available)} "
                     f"{available[0].platform} device(s) are visible")
  check_divisible(batch, count, batch_name)
  return available[:count]


def check_divisible(batch: int, count: int, batch_name: str) -> None:
  """Raises ``ValueError`` unless ``batch`` (named ``batch_name``) splits over ``count`` devices."""
  if batch % count:
    raise ValueError(f"{batch_name}={batch} must be divisible by the {count} devices it is "
                     f"sharded over")


def start_cpu_devices(count: int = 0) -> None:
  """Before JAX starts its backends: ``count`` JAX CPU devices (0: one per core this process may
  run on), for ``MPVICPlanner(particle_devices=jax.devices())`` on a CPU. A no-op where XLA_FLAGS
  already forces a host device count; JAX raises if its backends have started."""
  require_nonnegative_int("count", count)
  if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
    return
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  jax.config.update("jax_num_cpu_devices", count or cores)


def _mesh(devices: list) -> jax.sharding.Mesh:
  return jax.sharding.Mesh(np.asarray(devices), (AXIS,))


def _place(tree, devices: list, spec: jax.sharding.PartitionSpec):
  """``tree`` on ``devices`` as ``spec`` says; one device: plainly committed to it."""
  if len(devices) == 1:
    return jax.device_put(tree, devices[0])
  return jax.device_put(tree, jax.sharding.NamedSharding(_mesh(devices), spec))


def split_batch(tree, devices: list):
  """``tree`` with every leaf split along its leading (batch) axis over ``devices``."""
  return _place(tree, devices, jax.sharding.PartitionSpec(AXIS))


def axis_sharding(devices: list, axis: int | None, ndim: int) -> jax.sharding.NamedSharding:
  """The sharding that splits ``axis`` of an ``ndim``-d array over ``devices`` (e.g. a
  minibatch's rows, for ``jax.lax.with_sharding_constraint`` inside a jitted function); ``axis``
  None: the whole array on every device."""
  spec = [None] * ndim
  if axis is not None:
    spec[axis] = AXIS
  return jax.sharding.NamedSharding(_mesh(devices), jax.sharding.PartitionSpec(*spec))


def map_batch(fn, devices: list, batched: tuple[bool, ...]):
  """``fn`` run by every device of ``devices`` on its own share of the batch (``jax.shard_map``):
  positional arguments marked True in ``batched`` are split along their leading axis, the others
  replicated, and every output is split along its leading axis. For work that XLA does not
  partition itself (a Pallas kernel would run the whole batch on every device). One device:
  ``fn`` itself."""
  if len(devices) == 1:
    return fn
  spec = jax.sharding.PartitionSpec
  return jax.shard_map(fn, mesh=_mesh(devices), in_specs=tuple(spec(AXIS) if b else spec()
                                                               for b in batched),
                       out_specs=spec(AXIS), check_vma=False)


def replicate(tree, devices: list):
  """``tree`` whole on every device of ``devices``."""
  return _place(tree, devices, jax.sharding.PartitionSpec())


def initialize_distributed() -> None:
  """Joins this process to a multi-host run (``jax.distributed.initialize``) before any JAX
  computation: the coordinator, process count and index from ``JAX_COORDINATOR_ADDRESS``
  (host:port), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` where set, else from the cluster's
  own environment (SLURM, Open MPI, ...). CPU processes exchange data through gloo."""
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  count, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
  jax.distributed.initialize(num_processes=None if count is None else int(count),
                             process_id=None if index is None else int(index))


def parse_cli_args(parse_args, argv: list[str] | None = None):
  """``parse_args(argv)`` for a CLI's ``main`` (argv None: the process's arguments), with
  ``initialize_distributed`` first when ``--distributed`` is among them: the parser's defaults
  start JAX's backends, after which a process can no longer join a multi-host run."""
  argv = sys.argv[1:] if argv is None else argv
  if "--distributed" in argv:
    initialize_distributed()
  return parse_args(argv)


def is_primary() -> bool:
  """Whether this process writes the run's files (process 0; always true on one host)."""
  return jax.process_index() == 0


def barrier(name: str) -> None:
  """Waits for every process (a no-op on one host)."""
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
    multihost_utils.sync_global_devices(name)


def to_host(tree):
  """``tree`` with every ``jax.Array`` leaf as a NumPy array on this host, also where the array
  spans other hosts' devices (gathered: a collective that every process must call)."""
  def one(leaf):
    if not isinstance(leaf, jax.Array):
      return leaf
    if leaf.is_fully_addressable:
      return np.asarray(leaf)
    if leaf.is_fully_replicated:
      return np.asarray(leaf.addressable_data(0))
    from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
    return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
  return jax.tree.map(one, tree)
