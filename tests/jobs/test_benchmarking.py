"""The benchmarks' FLOP floor: the fastest matmul measured in the run counts."""

import math

from mpvic_jax.jobs.benchmarking import remeasure_floor


def test_remeasure_floor_keeps_the_faster_rate_and_rescales_only_its_rows():
  """A first rate far too slow (1 FLOP/s, as if the machine had been busy) gives way to the
  second measurement, and the rows of that precision move by exactly the ratio; a first rate no
  machine reaches (1e30) stays, its rows untouched."""
  rows = [{"precision": "highest", "floor_ms": 10.0, "x_floor": 0.5},
          {"precision": "bf16", "floor_ms": 4.0, "x_floor": 3.0}]
  rates = {"highest": {"flops_per_s": 1.0, "shape": [1, 1, 1, 1], "precision": "highest"},
           "bf16": {"flops_per_s": 1e30, "shape": [1, 1, 1, 1], "precision": "bf16"}}
  remeasure_floor(rows, rates, "floor_ms")
  first, again = rates["highest"]["measured_flops_per_s"]
  assert first == 1.0 and again > 1e8 and rates["highest"]["flops_per_s"] == again
  assert rates["highest"]["shape"] != [1, 1, 1, 1]  # the shape that reached the new rate
  assert math.isclose(rows[0]["floor_ms"], 10.0 / again, rel_tol=1e-12)
  assert math.isclose(rows[0]["x_floor"], 0.5 * again, rel_tol=1e-12)
  assert rates["bf16"]["flops_per_s"] == 1e30 and rates["bf16"]["measured_flops_per_s"][0] == 1e30
  assert rows[1] == {"precision": "bf16", "floor_ms": 4.0, "x_floor": 3.0}
