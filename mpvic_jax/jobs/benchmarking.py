"""Timing helpers shared by ``benchmarks/``: warm-up excluded, ``block_until_ready`` inside the
timed region, medians over repeats; and the measured matmul rate that the FLOP floors use."""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import platform as platform_lib
from mpvic_jax.model.layers import dot_settings


def compile_timed(fn: Callable, *args) -> tuple[Callable, float]:
  """``jax.jit(fn)`` lowered and compiled for ``args``; returns (compiled, compile seconds)."""
  start = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  return compiled, time.perf_counter() - start


def time_calls(fn: Callable, args: Sequence, repeats: int, warmup: int = 1) -> dict:
  """Calls ``fn(*args)`` ``warmup`` times untimed, then ``repeats`` times timed, each call
  waited for (``block_until_ready``) before the next.

  Returns median, p90, min (s), the list of times, and ``dispatch_median_s``: the median time
  until ``fn`` returned (JAX dispatches asynchronously: the host's share of a call, argument
  handling and kernel or graph launch, the rest waits on the device).
  """
  for _ in range(warmup):
    jax.block_until_ready(fn(*args))
  times, dispatch = [], []
  for _ in range(repeats):
    start = time.perf_counter()
    out = fn(*args)
    dispatch.append(time.perf_counter() - start)
    jax.block_until_ready(out)
    times.append(time.perf_counter() - start)
    del out
  return {"median_s": statistics.median(times), "p90_s": float(np.percentile(times, 90)),
          "min_s": min(times), "times_s": times, "dispatch_median_s": statistics.median(dispatch)}


def time_pipelined(fn: Callable, args: Sequence, calls: int, repeats: int = 5) -> float:
  """Seconds a call when ``calls`` independent calls of ``fn(*args)`` are dispatched back to
  back and waited for once (median over ``repeats`` such batches, after one untimed): the
  device-bound rate, as the host launches a call while the device runs the one before. Far
  below ``time_calls``' median means a single call waits on its host."""
  jax.block_until_ready(fn(*args))
  per_call = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready([fn(*args) for _ in range(calls)])
    per_call.append((time.perf_counter() - start) / calls)
  return statistics.median(per_call)


def matmul_rate(precision: str = "highest", repeats: int = 10) -> dict:
  """The fastest float32-in/out matmul rate (FLOP/s) measured on the default device.

  Tries square matmuls and the ensemble's own layer shape ([5, rows, 256] x [5, 256, 256]) at
  ``precision`` ('highest', 'tf32' or 'bf16' as in ``EnsembleConfig``) and returns the best, with
  the shape that reached it. This is the rate the benchmarks' FLOP floors divide by.
  """
  dot_precision, operand_dtype = dot_settings(precision)
  on_cpu = platform_lib.is_cpu()
  shapes = [(1, 1024, 1024, 1024), (1, 2048, 2048, 2048), (5, 4096, 256, 256)]
  if not on_cpu:
    shapes += [(1, 8192, 8192, 8192), (5, 65536, 256, 256)]
  best = {"flops_per_s": 0.0}
  for batch, m, k, n in shapes:
    key_a, key_b = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(key_a, (batch, m, k), jnp.float32)
    b = jax.random.normal(key_b, (batch, k, n), jnp.float32)

    def mm(a, b):
      if operand_dtype is not None:
        a, b = a.astype(operand_dtype), b.astype(operand_dtype)
      return jnp.einsum("bmk,bkn->bmn", a, b, precision=dot_precision,
                        preferred_element_type=jnp.float32)

    compiled, _ = compile_timed(mm, a, b)
    timing = time_calls(compiled, (a, b), repeats)
    rate = 2.0 * batch * m * k * n / timing["median_s"]
    if rate > best["flops_per_s"]:
      best = {"flops_per_s": rate, "shape": [batch, m, k, n], "precision": precision}
  return best


def remeasure_floor(rows: list[dict], rates: dict, floor_key: str) -> None:
  """Measures each precision's matmul rate (``rates``: precision -> ``matmul_rate`` result) again
  after the ``rows`` and keeps the faster of the two measurements for the floor, rescaling
  ``floor_key`` and ``x_floor`` of the rows of that precision in place: the floor is the fastest
  matmul measured in the run, so a first measurement disturbed by other work on the machine
  cannot make the rows look closer to it than they are. Each rate gets ``measured_flops_per_s``
  (both measurements)."""
  for precision, first in rates.items():
    again = matmul_rate(precision)
    best = max(first, again, key=lambda rate: rate["flops_per_s"])
    rates[precision] = {**best, "measured_flops_per_s": [first["flops_per_s"],
                                                         again["flops_per_s"]]}
    scale = first["flops_per_s"] / best["flops_per_s"]
    for row in rows:
      if row["precision"] == precision:
        row[floor_key] *= scale
        row["x_floor"] /= scale
    print(f"matmul floor rate [{precision}] measured again: {again['flops_per_s'] / 1e12:.3f} "
          f"TFLOP/s; the floor uses {best['flops_per_s'] / 1e12:.3f}", flush=True)


def device_info() -> dict:
  device = jax.devices()[0]
  return {"device": device.device_kind, "platform": platform_lib.backend(),
          "device_count": jax.device_count(), "cpu_threads": os.cpu_count(),
          "jax": jax.__version__, "host": platform.node(),
          "xla_flags": os.environ.get("XLA_FLAGS", "")}


def print_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> None:
  """Prints ``rows`` with ``columns`` = [(key, header, format spec), ...]."""
  def cell(row, key, spec):
    value = row.get(key, "")
    return "" if value is None or value == "" else format(value, spec)
  widths = [max([len(header)] + [len(cell(r, key, spec)) for r in rows])
            for key, header, spec in columns]
  print("  ".join(f"{header:>{w}s}" for (_, header, _), w in zip(columns, widths)))
  print("  ".join("-" * w for w in widths))
  for row in rows:
    print("  ".join(f"{cell(row, key, spec):>{w}s}" for (key, _, spec), w in zip(columns, widths)))


def device_profile(fn: Callable, args: Sequence, calls: int, directory: str, top: int = 12) -> dict:
  """Where the device time of ``fn(*args)`` goes: traces ``calls`` calls (after one untimed) with
  ``jax.profiler`` into ``directory`` and sums the accelerator's activity per kernel name.

  Returns, per call: ``kernels`` (device activities: kernels and copies), ``busy_ms`` (their
  summed duration), ``span_ms`` (first start to last end on the device) and ``top`` = [(name,
  ms, count)] by time; ``host_top`` the same for the host's own traced activities (the jitted
  call's dispatch, XLA's runtime: where a call's time goes while the device idles; nested
  activities each count). ``busy_ms`` far below the measured latency means the device waits on
  launches or the host; a high kernel count with short kernels says the same. Without an
  accelerator plane in the trace (e.g. on the CPU) returns only ``planes``, the planes found, and
  ``host_top``.
  """
  import glob  # pylint: disable=import-outside-toplevel
  jax.block_until_ready(fn(*args))
  jax.profiler.start_trace(directory)
  for _ in range(calls):
    jax.block_until_ready(fn(*args))
  jax.profiler.stop_trace()
  path = max(glob.glob(os.path.join(directory, "**", "*.xplane.pb"), recursive=True),
             key=os.path.getmtime)
  data = jax.profiler.ProfileData.from_file(path)
  planes = [plane.name for plane in data.planes]
  per_name: dict[str, list[float]] = {}
  host: dict[str, list[float]] = {}  # the host's own activities (dispatch, XLA's runtime), by name
  first, last = None, None
  for plane in data.planes:
    if plane.name == "/host:CPU":
      for line in plane.lines:
        for event in line.events:
          if not event.name.startswith("$profiler.py"):  # start_trace / stop_trace themselves
            host.setdefault(event.name, []).append(event.duration_ns)
    if not plane.name.startswith("/device:") or "CPU" in plane.name:
      continue
    for line in plane.lines:
      if not line.name.startswith("Stream"):  # CUPTI's activities per stream (not op/module lines)
        continue
      for event in line.events:
        per_name.setdefault(event.name, []).append(event.duration_ns)
        end = event.start_ns + event.duration_ns
        first = event.start_ns if first is None else min(first, event.start_ns)
        last = end if last is None else max(last, end)
  ranked = lambda by_name: [(name[:90], sum(v) / calls / 1e6, len(v) / calls) for name, v in
                            sorted(by_name.items(), key=lambda item: -sum(item[1]))[:top]]
  if not per_name:
    return {"planes": planes, "host_top": ranked(host)}
  return {"kernels": sum(len(v) for v in per_name.values()) / calls,
          "busy_ms": sum(sum(v) for v in per_name.values()) / calls / 1e6,
          "span_ms": (last - first) / calls / 1e6, "top": ranked(per_name),
          "host_top": ranked(host)}
