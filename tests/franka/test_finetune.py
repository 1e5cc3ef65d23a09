"""Fine-tuning a prior on the stand-in robot (``python -m mpvic_jax.deploy finetune --robot sim``):
rounds of robot steps and fits into a run directory the evaluation reads, a resume after the
process is killed that loses and repeats nothing, a reflex mid-round and Ctrl-C that stop, keep
what was done and say how to resume, and bad input refused before the robot moves."""

import contextlib
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from flag_args import replaced  # noqa: E402

from mpvic_jax import deploy  # noqa: E402
from mpvic_jax.data import rundir  # noqa: E402
from mpvic_jax.franka import runtime, standin  # noqa: E402
from mpvic_jax.jobs import finetune, robot_tasks  # noqa: E402

# The tiny prior (conftest's tiny_run) is a 10 Hz model; a round of 10 steps fills its minibatch.
# The watchdog at 10 periods, as in test_robot_tasks (a loaded CI machine; test_faults tests it).
RUN = ["finetune", "--robot", "sim", "--rate", "10", "--round-steps", "10",
       "--watchdog-periods", "10"]


@pytest.fixture(scope="module")
def finetuned(tiny_run, tmp_path_factory):
  out = tmp_path_factory.mktemp("ft") / "run"
  assert deploy.main(RUN + ["--prior", str(tiny_run), "--steps", "20", "--sim-host",
                            "127.0.0.91", "--out", str(out)]) == 0
  return out


def test_rounds_of_robot_steps_and_fits(finetuned, tiny_run):
  rows = rundir.read_csv(finetuned / "metrics.csv")
  assert [r["round"] for r in rows] == [0, 1]
  assert len(np.load(finetuned / "plan_ms.npy")) == 20 - sum(r["misses"] for r in rows)
  assert (finetuned / "latency.png").stat().st_size > 5_000
  data = np.load(finetuned / "transitions.npz")
  assert 15 <= len(data["obs"]) == rows[-1]["transitions"] <= 20  # late steps dropped
  assert np.abs(data["force"]).max() <= 20.0 and np.abs(data["force"]).max() > 1.0  # excitation
  assert (data["stiffness"] >= 0).all() and (data["stiffness"] <= 3000).all()
  _, model, meta = rundir.load_model(finetuned)  # what evaluate reads
  _, prior, _ = rundir.load_model(tiny_run)
  assert meta["finetune"]["steps"] == 20 and meta["robot"] == "127.0.0.91"
  # the tool told to the robot is kept; a task run telling another is noted
  assert meta["payload_mass"] == 0.0 and meta["payload_com"] == [0.0, 0.0, 0.05]
  assert robot_tasks.tool_note(meta, 0.0) is None
  assert robot_tasks.tool_note(rundir.load_model(tiny_run)[2], 0.5) is None  # a prior's
  note = robot_tasks.tool_note(meta, 0.5)
  assert "tells 0.5 kg" in note and note.endswith("--payload 0 --payload-com 0 0 0.05")
  # deploy run tells the robot the model's tool unless --payload says otherwise
  told = (0.3, (-0.01, 0.0, 0.03))
  run = ["run", "--robot", "sim", "--model", str(finetuned), "--out", "x"]
  config = deploy._arm_config(deploy.parse_args(run), told=told)
  assert (config.payload_mass, config.payload_com) == told
  config = deploy._arm_config(deploy.parse_args(run + ["--payload", "0"]), told=told)
  assert (config.payload_mass, config.payload_com) == (0.0, told[1])
  config = deploy._arm_config(deploy.parse_args(run))  # a prior: the ArmConfig defaults
  assert (config.payload_mass, config.payload_com) == (0.0, (0.0, 0.0, 0.05))
  assert int(model.steps) > int(prior.steps)  # trained on from the prior's weights
  assert int(model.epochs) > int(prior.epochs)
  for field in ("input_mean", "input_std", "target_mean", "target_std"):  # the prior's scale kept
    np.testing.assert_array_equal(getattr(model.normaliser, field),
                                  getattr(prior.normaliser, field))


def test_the_warm_start_is_the_priors_model_with_a_fresh_optimiser(tiny_run):
  ensemble, prior, _ = rundir.load_model(tiny_run)
  start = finetune.warm_start(ensemble, prior)
  same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a),
                                                               jax.tree.leaves(b)))
  assert same(start.params, prior.params) and same(start.normaliser, prior.normaliser)
  assert same(start.opt_state, ensemble.optimizer.init(prior.params))
  assert not same(start.opt_state, prior.opt_state)  # the prior's Adam moments are not zero


def test_each_step_records_the_force_the_stand_in_applied_during_it(finetuned):
  """On the stand-in each round is an episode of ``finetune.excitation``: a new force on every
  step boundary, so step k's reading is the round's k-th draw (the force over the whole step;
  a step read late and dropped leaves a gap), not the one before it."""
  rows = rundir.read_csv(finetuned / "metrics.csv")
  config = finetune.FinetuneConfig(steps=20, round_steps=10, rate=10.0)
  force = np.load(finetuned / "transitions.npz")["force"]
  first = 0
  for round_, row in enumerate(rows):
    scenario = finetune.excitation(config.rate, finetune.round_seed(config, round_), 20.0)
    draws = np.stack([scenario.force_at((k + 0.5) * 0.1) for k in range(10)])
    recorded = force[first:row["transitions"]]
    first = row["transitions"]
    steps = [int(np.flatnonzero(np.abs(draws - f).max(axis=1) < 1e-4)[0]) for f in recorded]
    assert steps == sorted(set(steps)) and len(steps) >= 7, steps  # every step's own draw
    assert steps[0] <= 1  # the first step reads the episode's first force


def test_the_last_round_of_a_run_reads_back_as_its_end(finetuned):
  """A run's last checkpoint (what a run still going or stopped has) holds the run's final
  model and every robot transition."""
  _, model, robot, rounds = finetune.last_round(finetuned)
  _, final, _ = rundir.load_model(finetuned)
  data = np.load(finetuned / "transitions.npz")
  assert rounds == 2 and int(model.steps) == int(final.steps)
  for field in data.files:
    np.testing.assert_array_equal(robot[field], data[field])


def test_resume_after_a_kill_loses_and_repeats_nothing(tiny_run, tmp_path):
  out = tmp_path / "run"
  args = [sys.executable, "-m", "mpvic_jax.deploy", *RUN, "--prior", str(tiny_run), "--steps",
          "30", "--sim-host", "127.0.0.92", "--out", str(out)]
  proc = subprocess.Popen(args, start_new_session=True, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
  deadline = time.monotonic() + 240
  while not (out / "checkpoints" / "0").exists() and time.monotonic() < deadline:
    time.sleep(0.2)
  time.sleep(0.3)  # into round 1
  os.killpg(proc.pid, signal.SIGKILL)  # the job and its stand-in robot
  proc.wait()
  # A fast stand-in may have finished round 1 or 2 (orbax then keeps the newest two): the
  # run was killed before its end either way.
  assert any((out / "checkpoints").iterdir()) and not (out / "model").exists()
  assert deploy.main(RUN + ["--prior", str(tiny_run), "--steps", "30", "--sim-host", "127.0.0.93",
                            "--out", str(out), "--resume"]) == 0
  rows = rundir.read_csv(out / "metrics.csv")
  assert [r["round"] for r in rows] == [0, 1, 2]
  data = np.load(out / "transitions.npz")
  assert len(data["obs"]) == rows[-1]["transitions"]
  # No transition twice: every recorded state is a distinct reading of the robot.
  assert len(np.unique(data["obs"], axis=0)) == len(data["obs"])


def test_a_reflex_mid_round_stops_keeps_its_steps_and_the_resume_goes_on(
    tiny_run, tmp_path, monkeypatch, capsys):
  """The stand-in's reflex in round 1's fourth step: exit 3 naming the robot's error and the
  resume command; round 0 and round 1's steps before the reflex are checkpointed (the last
  invalid); the resume runs round 1's remaining steps: every step once, none twice."""
  robots, calls = [], []
  running, loop = standin.running, runtime.run_loop

  @contextlib.contextmanager
  def captured(*args, **kwargs):
    with running(*args, **kwargs) as robot:
      robots.append(robot)
      yield robot

  def reflexive(arm, session, choose, target, config, on_start):
    calls.append(1)

    def faulty(k, reading):
      if len(calls) == 2 and k == 3:
        robots[-1].fault("reflex")
        time.sleep(0.05)
      return choose(k, reading)
    return loop(arm, session, faulty, target, config, on_start=on_start)

  monkeypatch.setattr(standin, "running", captured)
  monkeypatch.setattr(runtime, "run_loop", reflexive)
  out = tmp_path / "run"
  args = RUN + ["--prior", str(tiny_run), "--steps", "20", "--sim-host", "127.0.0.94", "--out",
                str(out)]
  assert deploy.main(args) == 3
  err = capsys.readouterr().err
  assert "RobotFaultError" in err and "cartesian_reflex" in err
  assert f"python -m mpvic_jax.deploy {' '.join(args)} --resume" in err
  _, _, kept, rounds = finetune.last_round(out)
  assert rounds == 1 and 10 <= len(kept["obs"]) <= 14  # round 0, and round 1 up to the reflex
  assert deploy.main(args + ["--resume"]) == 0
  rows = rundir.read_csv(out / "metrics.csv")
  assert [r["round"] for r in rows] == [0, 1] and rows[1]["invalid"] >= 1
  data = np.load(out / "transitions.npz")
  assert len(data["obs"]) == rows[-1]["transitions"] == 20 - rows[0]["invalid"] - rows[1]["invalid"]
  assert len(np.unique(data["obs"], axis=0)) == len(data["obs"])


def test_ctrl_c_mid_round_stops_and_says_how_to_resume(tiny_run, tmp_path):
  out = tmp_path / "run"
  args = [sys.executable, "-m", "mpvic_jax.deploy", *RUN, "--prior", str(tiny_run), "--steps",
          "30", "--sim-host", "127.0.0.96", "--out", str(out)]
  proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
  deadline = time.monotonic() + 240
  while not (out / "checkpoints" / "0").exists() and time.monotonic() < deadline:
    time.sleep(0.2)
  time.sleep(0.5)  # into round 1
  proc.send_signal(signal.SIGINT)
  _, err = proc.communicate(timeout=120)
  assert proc.returncode == 130, err
  assert "interrupted (Ctrl-C): the arm was stopped compliantly" in err and "--resume" in err
  assert deploy.main(RUN + ["--prior", str(tiny_run), "--steps", "30", "--sim-host", "127.0.0.97",
                            "--out", str(out), "--resume"]) == 0
  data = np.load(out / "transitions.npz")
  assert len(np.unique(data["obs"], axis=0)) == len(data["obs"])
  assert len(data["obs"]) == rundir.read_csv(out / "metrics.csv")[-1]["transitions"]


@pytest.mark.parametrize("flags, message", [
    (["--prior", "/nonexistent/run"], "does not exist"),
    (["--rate", "0"], "rate=0.0"),
    (["--rate", "5"], "does not match the model's transition period"),
    (["--stiffness-max", "5000"], "stiffness_max=5000.0"),
    (["--steps", "15"], "multiple of round_steps"),
])
def test_bad_input_is_refused_before_the_robot_moves(tiny_run, tmp_path, capsys, flags, message):
  args = RUN + ["--prior", str(tiny_run), "--steps", "20", "--out", str(tmp_path / "x")]
  assert deploy.main(replaced(args, flags)) == 2
  assert message in capsys.readouterr().err
  assert not (tmp_path / "x").exists()


def test_an_unreachable_robot_is_a_clear_error(tiny_run, tmp_path, capsys):
  args = ["finetune", "--robot", "127.0.0.95", "--rate", "10", "--round-steps", "10", "--prior",
          str(tiny_run), "--steps", "20", "--out", str(tmp_path / "x")]
  assert deploy.main(args) == 2
  assert "cannot reach the robot at address='127.0.0.95'" in capsys.readouterr().err


def test_the_person_is_told_what_to_push_and_warned_of_too_little_force():
  lines = []
  coach = finetune._Coach(20.0, 1000, lines.append)
  assert "up to about 20 N per axis" in lines[0]
  rng = np.random.default_rng(0)
  coach.round_done(0, 500, rng.uniform(-20, 20, (500, 3)))
  assert "[###############               ] 500/1000 steps" in lines[1]
  assert "x [-20, +20] N" in lines[1] and len(lines) == 2  # enough force: no warning
  coach.round_done(1, 500, rng.uniform(-2, 2, (500, 3)))
  assert "1000/1000 steps" in lines[2] and "too little force" in lines[3]
