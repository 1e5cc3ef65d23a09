"""Deep MPVIC's tasks on the stand-in robot (``python -m mpvic_jax.deploy run --robot sim``):
task a under the stand-in's sinusoidal force, d with boxes set onto the tray, e pulling the
drawer; the evaluation's files per variant; the force limit stopping the arm; a resume; the
force sensor's check; bad input refused before the robot moves."""

import csv
import json

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from flag_args import replaced  # noqa: E402

from mpvic_jax import deploy  # noqa: E402
from mpvic_jax.franka import scenes  # noqa: E402

# The tiny prior (conftest's tiny_run) is a 10 Hz model: 10 Hz episodes of 3 s. The watchdog
# (tested in test_faults) at 10 periods: the other CI worker loading both cores delayed one
# command 0.31 s, past the default 3 periods of 0.1 s.
RUN = ["run", "--robot", "sim", "--rate", "10", "--duration", "3", "--watchdog-periods", "10"]


@pytest.fixture(scope="module")
def ran(tiny_run, tmp_path_factory):
  out = tmp_path_factory.mktemp("robot") / "eval"
  assert deploy.main(RUN + ["--model", str(tiny_run), "--task", "a", "d", "e", "--sim-host",
                            "127.0.0.96", "--out", str(out)]) == 0
  return out, json.loads((out / "summary.json").read_text())


def rows(path):
  with open(path) as f:
    return list(csv.DictReader(f))


def test_each_variant_writes_the_evaluations_files(ran):
  out, summary = ran
  for name in ("a_high", "a_low", "d", "e"):
    assert (out / f"{name}.png").stat().st_size > 10_000
    assert (out / f"{name}.mp4").stat().st_size > 10_000
    assert len(rows(out / f"{name}.csv")) == 30
    assert len(np.load(out / f"{name}_transitions.npz")["obs"]) == 30
  for task in "ade":
    assert (out / f"latency_{task}.png").exists()
  a = summary["tasks"]["a"]
  assert set(a) >= {"a_high", "a_low", "check_high_compliance_deviates_more"}
  for result in (a["a_high"], a["a_low"], summary["tasks"]["d"]["d"]):
    assert result["trials"] == 1 and result["steps"] == 30 and result["nonfinite_plans"] == 0
    assert np.isfinite(result["return_mean"]) and result["return_mean"] < 0


def read_forces(out, name):
  """(t s since the episode's start, force (3,) N) of every reading of a variant's trial."""
  data = np.load(out / f"{name}_transitions.npz")
  return data["time"] - data["due"][0], data["force"]


def test_task_a_force_is_the_stand_ins_sinusoid(ran):
  out, _ = ran
  t, force = read_forces(out, "a_high")
  # Zero until rest_s = 1 s of the robot's clock, then 10 sin(2π 0.2 (t - 1)) plus at most 5 N
  # of noise per axis.
  assert (force[t < 0.999] == 0).all()
  wave = 10 * np.sin(2 * np.pi * 0.2 * (t - 1.0))
  late = t > 1.001
  assert np.abs(force - wave[:, None])[late].max() <= 5.0 + 1e-6
  assert np.abs(force[late]).max() > 5.0


def test_task_d_box_presses_the_tray_down(ran):
  out, summary = ran
  t, force = read_forces(out, "d")
  # The first box (0.2 kg) is set down 2 s into the episode: its weight on the hand once landed.
  assert np.abs(force[t < 1.999]).max() < 0.1
  assert force[t > 2.6, 2].mean() == pytest.approx(-9.81 * scenes.BOX_MASSES[0], rel=0.25)
  assert len(summary["tasks"]["d"]["d"]["stiffness_z_before_drops"]) == 1


def test_task_e_pulls_the_drawer_open(ran):
  out, summary = ran
  e = summary["tasks"]["e"]["e"]
  data = np.load(out / "e_transitions.npz")
  moved = -(data["next_obs"][-1, 0])  # m, the hand toward the robot
  assert moved > 0.05  # the target ramps to -15 cm from 1 s to 2 s
  # The drawer followed the fingers that hook its handle.
  assert e["drawer_opening_mean_m"] == pytest.approx(moved, abs=0.01)


def test_the_force_limit_stops_the_arm_and_says_how_to_go_on(tiny_run, tmp_path, capsys):
  out = tmp_path / "x"
  code = deploy.main(RUN + ["--model", str(tiny_run), "--task", "a", "d", "--force-limit", "3",
                            "--sim-host", "127.0.0.97", "--out", str(out)])
  err = capsys.readouterr().err
  assert code == 3 and "over force_limit=3 N" in err and "--task a d" in err
  assert "--resume" in err
  assert json.loads((out / "summary.json").read_text())["tasks"] == {}
  assert (out / "a_high_stopped_transitions.npz").exists()  # the steps before the stop


def test_a_resume_runs_only_the_tasks_left(ran, tiny_run, capsys):
  """Every task of ``ran`` is done: the resume connects to nothing and changes nothing; other
  settings are refused."""
  out, summary = ran
  before = (out / "summary.json").stat().st_mtime_ns
  args = RUN + ["--model", str(tiny_run), "--task", "a", "d", "e", "--sim-host", "127.0.0.98",
                "--out", str(out), "--resume"]
  assert deploy.main(args) == 0
  assert (out / "summary.json").stat().st_mtime_ns == before
  assert deploy.main(args + ["--trials", "2"]) == 2
  assert "['config.trials']" in capsys.readouterr().err
  assert deploy.main(args[:-1]) == 2  # a run there, no --resume: nothing is overwritten
  assert "already holds a run" in capsys.readouterr().err


@pytest.mark.parametrize("sign, code", [("-1", 0), ("1", 1)])
def test_the_force_check_confirms_libfrankas_sign(sign, code, capsys):
  """The stand-in pushes the hand along +x: with libfranka's sign (-1) the check passes; with
  the other it fails and names the sign to use."""
  assert deploy.main(["check", "--robot", "sim", "--sim-host", f"127.0.0.{80 + int(sign)}",
                      "--force-sign", sign]) == code
  text = capsys.readouterr().out
  result = json.loads(text.strip().splitlines()[-1])
  assert result["force"][0] == pytest.approx(10.0 * (1 if code == 0 else -1), abs=1.0)
  assert result["force_sign"] == -1.0
  if code:
    assert "run with --force-sign -1" in text


@pytest.mark.parametrize("flags, message", [
    (["--task", "b"], "task='b' does not run on the robot"),
    (["--rate", "5"], "does not match the model's transition period"),
    (["--trials", "0"], "trials=0"),
    (["--duration", "2.05"], "whole number of env_dt"),
    (["--force-limit", "-1"], "force_limit=-1.0"),
    (["--start-stiffness", "5000"], "start_stiffness=5000.0"),
    (["--collision-force", "20"], "collision_force=20.0"),
    (["--stiffness-min", "0"], "stiffness_min=0.0"),
    (["--payload", "4"], "payload_mass=4.0"),
    (["--watchdog-periods", "1"], "watchdog_periods=1.0"),
    (["--model", "/nonexistent/run"], "does not exist"),
])
def test_bad_input_is_refused_before_the_robot_moves(tiny_run, tmp_path, capsys, flags, message):
  args = RUN + ["--model", str(tiny_run), "--out", str(tmp_path / "x")]
  assert deploy.main(replaced(args, flags)) == 2
  assert message in capsys.readouterr().err
  assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("command", ["finetune", "run"])
def test_help_lists_each_flags_default(command, capsys):
  with pytest.raises(SystemExit):
    deploy.main([command, "--help"])
  text = " ".join(capsys.readouterr().out.split())
  expected = {"run": ["--start-stiffness START_STIFFNESS N/m", "(default: 300.0)",
                      "(default: cap)", "(default: real_robot)"],
              "finetune": ["(default: 10000)", "(default: random)"]}[command]
  for needed in expected + ["(default: 100.0)", "(default: 60.0)", "(default: 5.0)"]:
    assert needed in text, needed
