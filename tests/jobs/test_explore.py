"""The main job end to end on a tiny budget: outputs, kill + resume, and flag checks."""

import csv
import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest
from conftest import TINY_EXPLORE as TINY

from mpvic_jax import explore as explore_cli
from mpvic_jax.data import rundir
from mpvic_jax.jobs import explore, heldout, plots
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.sim.env import EnvConfig
from mpvic_jax.sim.env_config import robot_prior


def read_rows(out):
  with open(out / "metrics.csv") as f:
    return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def reference(tiny_run):
  return tiny_run


def test_run_directory_is_complete(reference):
  for name in ("tensorboard", "config.json", "metrics.csv", "summary.json", "heldout.npz",
               "transitions.npz", "learning_curve.png", "visited.png", "robot0.mp4"):
    assert (reference / name).stat().st_size > 0, name
  rows = read_rows(reference)
  assert [r["stage"] for r in rows] == ["0", "1", "2"]  # random trials, round 1, final fit
  data = np.load(reference / "transitions.npz")
  summary = json.loads((reference / "summary.json").read_text())
  # budget 4 x (4 + 2) = 24 transitions, minus any that diverged
  assert len(data["obs"]) == summary["transitions"] == 24 - summary["rejected_diverged"]
  assert np.isfinite(data["next_obs"]).all()
  assert data["stiffness"].min() >= 0 and data["stiffness"].max() <= 3000
  assert [int(r["transitions"]) for r in rows[1:]] == [16 - int(rows[0]["rejected"]),
                                                       summary["transitions"]]
  for key in ("free_space_mse_pos", "task_a_nll", "task_c_nll"):
    assert np.isfinite(summary[key])
  with np.load(reference / "heldout.npz") as f:
    push_k = f["task_c/stiffness"]
  np.testing.assert_array_equal(push_k[:, 2], 1000.0)  # task c holds K_z; recorded as applied
  assert push_k[:, :2].std() > 100  # K_x, K_y uniformly random
  assert len(list((reference / "checkpoints").iterdir())) >= 3


def test_final_model_reloads_and_reproduces_the_runs_heldout_scores(reference):
  """``load_model`` gives back the model the run scored last: its held-out errors, recomputed
  from the saved held-out set, equal summary.json's (computed in the run from memory)."""
  ensemble, model_state, meta = rundir.load_model(reference)
  assert ensemble.config.hidden_sizes == (16,) and meta["explore"]["env"]["num_envs"] == 4
  summary = json.loads((reference / "summary.json").read_text())
  with np.load(reference / "heldout.npz") as f:
    free = {k.split("/", 1)[1]: f[k] for k in f.files if k.startswith("free_space/")}
  scores = heldout.score(jax.jit(ensemble.predict), model_state, free)
  for metric in ("mse_pos", "mse_vel", "nll"):
    np.testing.assert_allclose(scores[metric], summary[f"free_space_{metric}"], rtol=1e-5)


def read_scalars(folder):
  """{tag: {step: value}} from the TFRecord event files in ``folder`` (parsed by hand)."""
  import struct

  from tensorboardX.proto import event_pb2
  scalars = {}
  for path in sorted(folder.iterdir()):
    raw = path.read_bytes()
    offset = 0
    while offset < len(raw):
      (length,) = struct.unpack("<Q", raw[offset:offset + 8])
      event = event_pb2.Event.FromString(raw[offset + 12:offset + 12 + length])
      offset += 12 + length + 4
      for value in event.summary.value:
        scalars.setdefault(value.tag, {})[event.step] = value.simple_value
  return scalars


def test_tensorboard_events_match_metrics_csv(reference):
  scalars = read_scalars(reference / "tensorboard")
  for row in read_rows(reference)[1:]:
    stage = int(row["stage"])
    assert scalars["explore/transitions"][stage] == float(row["transitions"])
    assert scalars["explore/free_space_mse_pos"][stage] == pytest.approx(
        float(row["free_space_mse_pos"]), rel=1e-6)


def test_killed_run_resumes_with_nothing_lost_or_duplicated(tmp_path, reference, monkeypatch,
                                                           capsys):
  out = tmp_path / "run"
  original_fit, calls = ProbabilisticEnsemble.fit, []

  def dying_fit(self, *args, **kwargs):
    calls.append(1)
    if len(calls) == 2:  # killed while training in stage 2
      raise KeyboardInterrupt
    return original_fit(self, *args, **kwargs)

  monkeypatch.setattr(ProbabilisticEnsemble, "fit", dying_fit)
  with pytest.raises(KeyboardInterrupt):
    explore_cli.main(TINY + ["--out", str(out)])
  assert not (out / "transitions.npz").exists()
  monkeypatch.setattr(ProbabilisticEnsemble, "fit", original_fit)
  assert explore_cli.main(TINY + ["--out", str(out)]) == 2  # refuses to overwrite without --resume
  assert explore_cli.main(TINY + ["--out", str(out), "--resume"]) == 0

  ref, got = np.load(reference / "transitions.npz"), np.load(out / "transitions.npz")
  for field in ref.files:
    np.testing.assert_array_equal(got[field], ref[field])
  ref_rows, got_rows = read_rows(reference), read_rows(out)
  assert [r["stage"] for r in got_rows] == ["0", "1", "2"]
  steps = read_scalars(out / "tensorboard")["explore/buffer_size"]
  assert sorted(steps) == [0, 1, 2]  # each stage once across the two processes
  for a, b in zip(ref_rows, got_rows):
    for key in ("transitions", "free_space_mse_pos", "task_a_nll", "epochs"):
      assert a.get(key) == b.get(key), key
  # a resume with different settings is refused
  assert explore_cli.main(TINY[:-2] + ["--backend", "c", "--seed", "3", "--out", str(out),
                                   "--resume"]) == 2
  assert explore_cli.main(TINY + ["--rest-start", "0.1", "--out", str(out), "--resume"]) == 2
  assert "rest_start" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--num-envs", "0"], "num_envs"),
    (["--rounds", "-1"], "rounds"),
    (["--initial-steps", "5"], "initial_steps=5 must be a multiple of chunk_steps=2"),
    (["--batch-size", "64"], "batch_size=64"),
    (["--stiffness-max", "-3"], "stiffness_max"),
    (["--rest-stay", "1"], "rest_stay"),
    (["--hidden", "0"], "hidden_sizes"),
    (["--position-bound", "-0.1"], "position_bound=-0.1 must be a finite number > 0.0"),
    (["--planning-precision", "fp8"], "planning_precision='fp8' must be one of"),
    (["--dr-damping", "0.5", "0.1"], "randomisation.damping=(0.5, 0.1) must be a pair (lo, hi)"),
    (["--dr-delay", "0.05"], "randomisation.delay=0.05 must be a finite number in [0.0, 0.01]"),
    (["--robot-prior", "fr3", "--stiffness-latency", "0.0005"],
     "tracker.stiffness_latency=0.0005"),
    (["--arm", "fr3", "--home", "0", "0", "0", "0", "0", "0", "0"], "arm.home=(0.0, 0.0, 0.0, 0.0"),
    (["--controller", "vic", "--stiffness-rate", "100"], "need controller='franky'"),
    (["--prev-stiffness-input"], "model.input_dim=18 (K_prev, the stiffness of the step before, "
                                 "as an input) needs controller='franky'"),
])
def test_bad_flags_are_rejected_before_anything_runs(tmp_path, capsys, flags, message):
  out = tmp_path / "never"
  assert explore_cli.main(TINY + flags + ["--out", str(out)]) == 2
  assert message in capsys.readouterr().err
  assert not out.exists()


def test_planning_precision_applies_to_the_planner_only(reference, tmp_path, capsys):
  """bf16 planning evaluates the same parameters at bf16 while fitting stays full precision; a
  run saved before the setting existed resumes (it planned at 'highest'). Accelerators plan in
  bf16 with the fused kernel by default, the CPU at full precision; the kernel's width limit is
  checked with the other settings."""
  assert explore.ExploreConfig.default_for("gpu").planning_precision == "bf16-fused"
  with pytest.raises(ValueError, match=r"hidden_sizes=\(100, 100\).*'bf16' plans any width"):
    explore.ExploreConfig(planning_precision="bf16-fused",
                          model=EnsembleConfig(hidden_sizes=(100, 100)))
  assert explore.ExploreConfig.default_for("cpu").planning_precision == "highest"
  config = explore_cli.build_configs(
      explore_cli.parse_args(TINY + ["--planning-precision", "bf16"]), "curiosity")
  explorer = explore.Explorer(config)
  assert explorer.planner.model.config.matmul_precision == "bf16"
  assert explorer.ensemble.config.matmul_precision == "highest"
  assert explorer.planner.model.config == dataclasses.replace(explorer.ensemble.config,
                                                              matmul_precision="bf16")
  fused = dataclasses.replace(config, planning_precision="bf16-fused")
  explorer = explore.Explorer(fused)  # sharded: test_sharding
  precision = explorer.planner.model.config.matmul_precision
  assert explorer.planning_precision == precision == "bf16-fused"
  old = tmp_path / "old"
  shutil.copytree(reference, old)
  meta = json.loads((old / "config.json").read_text())
  # As the first runs saved it (schema version 1): the env and the model's four fields beside the
  # job's, the planner flat, no planning precision, no randomisation.
  del meta["schema_version"], meta["explore"]["planning_precision"]
  explore_v1 = meta["explore"]
  planner, model, meta["env"] = (explore_v1.pop(k) for k in ("planner", "model", "env"))
  explore_v1.update(cem_preset=planner["cem_preset"], apply=planner["apply"],
                    num_envs=meta["env"]["num_envs"],
                    **{k: model[k] for k in ("num_members", "hidden_sizes", "max_epochs",
                                             "batch_size")})
  env = meta["env"]  # flat too
  excitation = env.pop("excitation")
  env.update(excitation=excitation.pop("enabled"), **excitation, **env.pop("tracker"))
  env.update({f"dr_{k}": v for k, v in env.pop("randomisation").items()})
  physics = env.pop("physics")
  env.update(physics_dt=physics.pop("dt"), **physics)
  del env["arm"], env["platform"]  # added later: a version-1 run drove the Panda from its home
  for key in [k for k in meta["env"] if k.startswith("dr_")]:
    del meta["env"][key]
  (old / "config.json").write_text(json.dumps(meta))
  assert explore_cli.main(TINY + ["--out", str(old), "--resume"]) == 0
  capsys.readouterr()
  assert explore_cli.main(TINY + ["--planning-precision", "bf16", "--out", str(old),
                                  "--resume"]) == 2
  err = capsys.readouterr().err
  assert "['explore.planning_precision']" in err and "pass the run's values" in err


def test_unwritable_output_is_reported(tmp_path, capsys):
  blocker = tmp_path / "file"
  blocker.write_text("x")
  assert explore_cli.main(TINY + ["--out", str(blocker / "sub")]) == 2
  assert "not writable" in capsys.readouterr().err


def test_learning_curves_plot_from_metrics_csv(reference, tmp_path):
  """The comparison plot reads metrics.csv back; the stage-0 row (no fit) must not be plotted."""
  rows = rundir.read_csv(reference / "metrics.csv")
  assert rows[0]["transitions"] == "" and isinstance(rows[1]["transitions"], int)
  plots.plot_learning_curves({"a": rows, "b": rows}, tmp_path / "cmp.png")
  assert (tmp_path / "cmp.png").stat().st_size > 10_000


def test_robot_prior_sets_the_robot_sides_simulation():
  """--robot-prior fr3 is env_config.robot_prior('fr3') (franky's law at 1 kHz on the FR3, 5 Hz);
  a flag given beside it still wins."""
  env_config = explore_cli.build_configs(explore_cli.parse_args(TINY + ["--robot-prior", "fr3"]),
                                         "curiosity").env
  expected = EnvConfig(**{**robot_prior("fr3"), "num_envs": env_config.num_envs}).with_backend(
      env_config.physics.backend)
  assert env_config == expected
  assert (env_config.arm.name, env_config.controller, env_config.control_steps) == (
      "fr3", "franky", 200)
  faster = explore_cli.build_configs(explore_cli.parse_args(
      TINY + ["--robot-prior", "fr3", "--env-dt", "0.1", "--stiffness-latency", "0"]),
      "curiosity").env
  assert (faster.env_dt, faster.tracker.stiffness_latency, faster.arm.name) == (0.1, 0.0, "fr3")
  # its model reads K_prev (franky's gains filter), unless told not to
  model = lambda extra: explore_cli.build_configs(explore_cli.parse_args(  # noqa: E731
      TINY + ["--robot-prior", "fr3", *extra]), "curiosity").model
  assert model([]).input_dim == 18 and model(["--no-prev-stiffness-input"]).input_dim == 15
  assert explore_cli.build_configs(explore_cli.parse_args(TINY), "curiosity").model.input_dim == 15


def test_model_period_is_a_setting_of_the_exploration(capsys):
  """--env-dt sets the model's transition period (the robot's 5 Hz: 20 VIC updates a step); a
  period that is no whole number of VIC updates is refused, naming the setting."""
  env_config = explore_cli.build_configs(explore_cli.parse_args(TINY + ["--env-dt", "0.2"]),
                                         "curiosity").env
  assert env_config.env_dt == 0.2 and env_config.control_steps == 20
  randomized = explore_cli.build_configs(explore_cli.parse_args(TINY + [
      "--dr-link-mass", "0.3", "--dr-damping", "0", "0.5", "--dr-friction", "0.1", "1.5",
      "--dr-delay", "0.004", "--dr-force-noise", "1"]), "curiosity").env
  dr = randomized.randomisation
  assert (dr.link_mass, dr.damping, dr.friction, dr.delay, dr.force_noise) == (
      0.3, (0.0, 0.5), (0.1, 1.5), 0.004, 1.0)
  assert env_config.randomisation.damping is None and not env_config.randomizes_joints
  saved = json.loads(json.dumps(dataclasses.asdict(randomized)))  # config.json's round trip
  assert EnvConfig(**saved) == randomized
  assert explore_cli.main(TINY + ["--env-dt", "0.015", "--out", "/nonexistent/x"]) == 2
  assert "env_dt=0.015" in capsys.readouterr().err
