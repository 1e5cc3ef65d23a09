"""``python -m mpvic_jax.compare`` end to end on the tiny exploration run (tiny SAC and PETS)."""

import json

import numpy as np

from mpvic_jax import compare

TINY = ["--trials", "2", "--duration", "1.5", "--sac-steps", "400", "--sac-envs", "4",
        "--pets-iterations", "2", "--pets-trials", "4", "--cem-preset", "real_robot"]


def test_compare_writes_every_method_on_every_task(tiny_run, tmp_path):
  out = tmp_path / "cmp"
  assert compare.main(["--model", str(tiny_run), "--out", str(out)] + TINY) == 0
  result = json.loads((out / "compare.json").read_text())
  for method in compare.METHODS:
    for task in compare.TASK_NAMES:
      returns = np.asarray(result["returns"][f"{method}/{task}"])
      assert returns.shape == (2,) and np.isfinite(returns).all()
      rel = result["relative_to_mpvic"][f"{method}/{task}"]
      np.testing.assert_allclose(rel, abs(np.mean(result["returns"][f"MPVIC/{task}"]))
                                 / abs(returns.mean()), rtol=1e-6)
  assert [r["iteration"] for r in result["pets_history"]] == [0, 1]
  assert (out / "compare.png").stat().st_size > 0
  assert (out / "compare.md").read_text().count("\n") == 5  # header, rule, 3 methods


def test_compare_rejects_a_missing_model_and_bad_counts(tmp_path, capsys):
  assert compare.main(["--model", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
  assert "does not exist" in capsys.readouterr().err
  assert compare.main(["--model", str(tmp_path), "--sac-steps", "0"]) == 2
  assert "sac_steps" in capsys.readouterr().err
  assert compare.main(["--model", str(tmp_path), "--tasks", "a", "a"]) == 2
  assert "tasks" in capsys.readouterr().err
  assert not (tmp_path / "o").exists()
