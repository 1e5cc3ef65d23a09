"""``python -m mpvic_jax.evaluate`` on the tiny exploration run: outputs agree with each other, and
a bad model directory gets a clear error before anything is compiled or written."""

import argparse
import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest

from mpvic_jax import evaluate as evaluate_cli
from mpvic_jax import flags
from mpvic_jax.jobs import evaluate
from mpvic_jax.planning import presets
from mpvic_jax.sim.env import EnvConfig

FAST = ["--trials", "2", "--duration", "2", "--cem-preset", "real_robot"]


@pytest.fixture(scope="module")
def evaluation(tiny_run, tmp_path_factory):
  out = tmp_path_factory.mktemp("eval")
  assert evaluate_cli.main(["--model", str(tiny_run), "--task", "a", "--out", str(out)] + FAST) == 0
  return out


def test_outputs_are_written_and_agree(evaluation):
  summary = json.loads((evaluation / "summary.json").read_text())
  assert set(summary["variants"]) == {"a_high", "a_low"}
  for name, result in summary["variants"].items():
    for suffix in (".png", ".mp4", ".csv"):
      assert (evaluation / f"{name}{suffix}").stat().st_size > 0
    with open(evaluation / f"{name}.csv") as f:
      rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 20  # trials x steps
    returns = [sum(float(r["reward"]) for r in rows if r["trial"] == str(i)) for i in range(2)]
    np.testing.assert_allclose(np.mean(returns), result["return_mean"], rtol=1e-4)
    stiffness = np.array([[float(r[f"stiffness_{a}"]) for a in "xyz"] for r in rows])
    assert stiffness.min() >= 0.0 and stiffness.max() <= 3000.0
    assert result["diverged"] == 0 and result["nonfinite_costs"] == 0
  assert summary["variants"]["a_high"]["alpha_r"] == 0.1
  assert summary["variants"]["a_low"]["alpha_r"] == 0.01


def _corrupt_largest(folder):
  path = max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
  raw = bytearray(path.read_bytes())
  raw[len(raw) // 2] ^= 0xFF
  path.write_bytes(bytes(raw))


@pytest.mark.parametrize("damage, message", [
    ("missing", "does not exist"),
    ("no_config", "no config.json"),
    ("unfinished", "no final model"),
    ("bad_config", "cannot use"),
    ("other_shape", "unreadable"),
    ("corrupt", "checkpoint step"),
])
def test_bad_model_directory_is_a_clear_error(tiny_run, tmp_path, capsys, damage, message):
  run = tmp_path / "run"
  if damage != "missing":
    shutil.copytree(tiny_run, run)
  if damage == "no_config":
    (run / "config.json").unlink()
  elif damage == "unfinished":
    shutil.rmtree(run / "model")
  elif damage == "bad_config":
    meta = json.loads((run / "config.json").read_text())
    meta["explore"]["model"]["num_members"] = -1
    (run / "config.json").write_text(json.dumps(meta))
  elif damage == "other_shape":  # a config that no longer matches the saved model's arrays
    meta = json.loads((run / "config.json").read_text())
    meta["explore"]["model"]["hidden_sizes"] = [24]
    (run / "config.json").write_text(json.dumps(meta))
  elif damage == "corrupt":
    _corrupt_largest(run / "model")
  out = tmp_path / "eval"
  assert evaluate_cli.main(["--model", str(run), "--out", str(out)] + FAST) == 2
  assert message in capsys.readouterr().err
  assert not out.exists()  # nothing written


@pytest.mark.parametrize("flags, field", [(["--trials", "0"], "trials"),
                                          (["--particles", "-1"], "particles"),
                                          (["--duration", "-2"], "duration"),
                                          (["--start-stiffness", "-5"], "start_stiffness"),
                                          (["--bound-handling", "clip"], "--bound-handling")])
def test_bad_flags_rejected(tiny_run, tmp_path, capsys, flags, field):
  argv = ["--model", str(tiny_run), "--out", str(tmp_path / "e")] + flags
  if field.startswith("--"):  # a flag of fixed choices: argparse lists them, exit status 2
    with pytest.raises(SystemExit, match="2"):
      evaluate_cli.main(argv)
  else:
    assert evaluate_cli.main(argv) == 2
  err = capsys.readouterr().err
  assert field in err and (not field.startswith("--") or "'truncate', 'cap'" in err)


@pytest.mark.parametrize("field, value", [("propagation", "sampled"), ("bound_handling", "clip"),
                                          ("particles", 0), ("start_stiffness", -1.0),
                                          ("start_stiffness", float("nan")),
                                          ("cem_preset", "fast"), ("shift_fill", "first"),
                                          ("apply", "median"), ("initial_std", 0.0)])
def test_bad_planner_settings_rejected(field, value):
  with pytest.raises(ValueError, match=field):
    presets.PlannerSettings(**{field: value})
  with pytest.raises(ValueError, match=field):  # as read back from a settings file
    evaluate.EvaluateConfig(planner={field: value})
  with pytest.raises(ValueError, match="planner"):
    evaluate.EvaluateConfig(planner="simulation")


def test_planner_flags_read_only_the_fields_offered():
  """A job's own flag named like a planner field it does not offer is not read as one, and the
  fields offered take their flags' values."""
  p = argparse.ArgumentParser()
  defaults = presets.PlannerSettings()
  flags.add_planner(p, defaults, "the test's", ("cem_preset", "initial_std"))
  p.add_argument("--apply", default="best")  # the job's own, not the planner's
  settings = flags.planner_settings(p.parse_args(["--initial-std", "150"]), defaults)
  assert settings == dataclasses.replace(defaults, initial_std=150.0)
  with pytest.raises(ValueError, match="add_planner"):
    flags.planner_settings(argparse.Namespace(apply="best"), defaults)


def test_planner_settings_reach_the_cem():
  """Each setting lands in the CEM config the planner runs (over the env's bounds)."""
  env = EnvConfig(stiffness_min=50.0, stiffness_max=2000.0)
  config = presets.PlannerSettings(cem_preset="real_robot", bound_handling="cap",
                                    shift_fill="last", initial_std=200.0).cem_config(env)
  assert (config.population, config.elites, config.iterations) == (64, 32, 5)
  assert config.lower == (50.0,) * 3 and config.upper == (2000.0,) * 3
  assert (config.bound_handling, config.shift_fill, config.initial_std) == ("cap", "last",
                                                                            (200.0,) * 3)
  assert presets.PlannerSettings().cem_config(env).initial_std is None  # a quarter range
