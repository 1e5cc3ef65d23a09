"""The data-collection job end to end on a tiny budget, and its flag checks."""

import json

import numpy as np
import pytest

from mpvic_jax import explore


def test_collect_writes_a_complete_run_directory(tmp_path):
  out = tmp_path / "run"
  rc = explore.main(["--num-envs", "4", "--num-transitions", "40", "--chunk-steps", "5",
                     "--video-steps", "3", "--backend", "c", "--out", str(out)])
  assert rc == 0
  for name in ("config.json", "transitions.npz", "metrics.csv", "summary.json", "visited.png",
               "robot0.mp4"):
    assert (out / name).stat().st_size > 0, name
  data = np.load(out / "transitions.npz")
  summary = json.loads((out / "summary.json").read_text())
  assert len(data["obs"]) == summary["transitions"] <= 40
  assert data["obs"].shape[1] == 6 and data["stiffness"].shape[1] == 3
  assert np.isfinite(data["next_obs"]).all()
  assert data["stiffness"].min() >= 0 and data["stiffness"].max() <= 3000
  # A second run into the same directory is refused and the first run is untouched.
  before = (out / "transitions.npz").read_bytes()
  assert explore.main(["--num-envs", "4", "--num-transitions", "40", "--out", str(out)]) == 2
  assert (out / "transitions.npz").read_bytes() == before


@pytest.mark.parametrize("flags, message", [
    (["--num-envs", "0"], "num_envs"),
    (["--num-transitions", "-5"], "num_transitions"),
    (["--num-envs", "8", "--num-transitions", "4"], "num_transitions"),
    (["--chunk-steps", "0"], "chunk_steps"),
    (["--stiffness-max", "-3"], "stiffness_max"),
])
def test_bad_flags_are_rejected_before_anything_runs(tmp_path, capsys, flags, message):
  out = tmp_path / "never"
  assert explore.main(flags + ["--out", str(out)]) == 2
  assert message in capsys.readouterr().err
  assert not out.exists()


def test_unwritable_output_is_reported(tmp_path, capsys):
  blocker = tmp_path / "file"
  blocker.write_text("x")
  assert explore.main(["--out", str(blocker / "sub")]) == 2
  assert "not writable" in capsys.readouterr().err
