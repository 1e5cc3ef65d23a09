"""``python -m mpvic_jax.compare`` end to end on the tiny exploration run (tiny SAC and PETS).

Two tasks, a (which the baselines train on) and c (a transfer task), not the default three:
each task costs a SAC compile (~40 s on a 2-core CPU) and a PETS fit."""

import json
import shutil

import numpy as np
import pytest

from mpvic_jax import compare as compare_cli
from mpvic_jax.jobs import compare

TASKS = ("a", "c")
TINY = ["--trials", "2", "--duration", "2.0", "--sac-steps", "400", "--sac-envs", "4",
        "--pets-iterations", "2", "--pets-trials", "4", "--cem-preset", "real_robot",
        "--tasks", *TASKS]


@pytest.fixture(scope="module")
def compared(tiny_run, tmp_path_factory):
  out = tmp_path_factory.mktemp("compare") / "cmp"
  assert compare_cli.main(["--model", str(tiny_run), "--out", str(out), "--table2"] + TINY) == 0
  return out


def test_compare_writes_every_method_on_every_task(compared):
  out = compared
  result = json.loads((out / "compare.json").read_text())
  assert tuple(result["config"]["tasks"]) == TASKS
  for method in compare.METHODS:
    for task in TASKS:
      returns = np.asarray(result["returns"][f"{method}/{task}"])
      assert returns.shape == (2,) and np.isfinite(returns).all()
      rel = result["relative_to_mpvic"][f"{method}/{task}"]
      np.testing.assert_allclose(rel, abs(np.mean(result["returns"][f"MPVIC/{task}"]))
                                 / abs(returns.mean()), rtol=1e-6)
  assert [r["iteration"] for r in result["pets_history"]] == [0, 1]
  assert (out / "compare.png").stat().st_size > 0
  table = (out / "compare.md").read_text()
  tasks_run = len(TASKS)
  # 2 + 3 methods; blank; Table 2: 2 + tasks; blank; SAC throughput
  assert table.count("\n") == 5 + 1 + 2 + tasks_run + 2
  for task in TASKS:  # Table 2: SAC and PETS also trained on c
    row = result["table2"][task]
    assert row["MPVIC"] == 4 * (4 + 1 * 2)  # the tiny run's exploration transitions
    for method in ("SAC", "PETS"):
      curve = row[f"{method.lower()}_curve"]
      assert curve and row[method] == compare.samples_to_match(curve, row["mpvic_return"])
  assert {"sac_train_a_s", "sac_train_c_s", "pets_train_c_s"} <= set(result["timings_s"])
  for task in TASKS:  # brax's rate leaves compile and evaluations out
    rate = result["timings_s"][f"sac_steps_per_s_{task}"]
    steps = result["config"]["sac_steps"]
    assert rate >= steps / result["timings_s"][f"sac_train_{task}_s"]
    assert f"task {task} {rate:,.0f}" in table


def test_compare_resumes_a_cut_short_run_to_the_same_numbers(compared, tiny_run, tmp_path,
                                                             capsys):
  out = tmp_path / "cmp"
  shutil.copytree(compared, out)
  args = ["--model", str(tiny_run), "--out", str(out), "--table2"] + TINY
  assert compare_cli.main(args) == 2  # a finished comparison is not overwritten without --resume
  assert "--resume" in capsys.readouterr().err
  before = json.loads((out / "compare.json").read_text())
  # as if cut short with SAC and PETS not yet evaluated on c and SAC's Table-2 training on c
  # unfinished (its done-marker missing)
  progress = json.loads((out / "progress.json").read_text())
  for name in ("SAC/c", "PETS/c"):
    del progress["returns"][name]
  (out / "progress.json").write_text(json.dumps(progress))
  (out / "training" / "c" / "sac_done.json").unlink()
  (out / "compare.json").unlink()
  assert compare_cli.main(args + ["--resume"]) == 0
  log = capsys.readouterr().out
  assert "MPVIC on task c: evaluated before" in log and "SAC on a: trained before" in log
  assert "SAC on c, step 0" in log  # trained again from the start
  after = json.loads((out / "compare.json").read_text())
  assert after["returns"] == before["returns"]
  assert after["table2"]["c"]["sac_curve"] == before["table2"]["c"]["sac_curve"]
  assert compare_cli.main(args + ["--trials", "3", "--resume"]) == 2
  assert "config.evaluate" in capsys.readouterr().err
  settings = json.loads((out / "settings.json").read_text())
  # As saved by schema version 1 (the planner flat in "evaluate") before the sampler and the
  # propagation were settings.
  del settings["schema_version"]
  evaluate = settings["config"]["evaluate"]
  evaluate.update(evaluate.pop("planner"))
  for name in ("bound_handling", "propagation", "shift_fill", "apply"):
    del evaluate[name]
  (out / "settings.json").write_text(json.dumps(settings))
  assert compare_cli.main(args + ["--resume"]) == 2  # such runs planned with TS-inf, not the mean
  err = capsys.readouterr().err  # and sampled with 'truncate', today's default
  assert "config.evaluate.planner.propagation" in err and "bound_handling" not in err
  assert compare_cli.main(args + ["--resume", "--propagation", "ts_inf"]) == 0
  assert "MPVIC on task c: evaluated before" in capsys.readouterr().out


def test_samples_to_match_is_the_first_curve_point_at_or_above_the_goal():
  curve = [(100, -9.0), (200, float("nan")), (300, -4.0), (400, -5.0), (500, -3.0)]
  assert compare.samples_to_match(curve, -4.5) == 300
  assert compare.samples_to_match(curve, -3.0) == 500
  assert compare.samples_to_match(curve, -1.0) is None
  assert compare.samples_to_match([], -1.0) is None


def test_compare_rejects_a_missing_model_and_bad_counts(tmp_path, capsys):
  assert compare_cli.main(["--model", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
  assert "does not exist" in capsys.readouterr().err
  assert compare_cli.main(["--model", str(tmp_path), "--sac-steps", "0"]) == 2
  assert "sac_steps" in capsys.readouterr().err
  assert compare_cli.main(["--model", str(tmp_path), "--tasks", "a", "a"]) == 2
  assert "tasks" in capsys.readouterr().err
  assert not (tmp_path / "o").exists()
