"""The settings-file contract (``rundir``: schema version, upgrades, ``check_out``) on settings
files stored as older versions of each job wrote them (``legacy/``: version 1, written by the code
before there was a schema_version, from the runs of the CPU defaults and the robot chain; version
2, a tiny main job's from the code of ddde1c0; version 6, a robot prior's with its own home and
joint scaling, from the code of b528343)."""

import dataclasses
import json
import pathlib

import pytest

from mpvic_jax import explore as explore_cli
from mpvic_jax import tasks
from mpvic_jax.baselines.pets import PETSConfig
from mpvic_jax.data import rundir
from mpvic_jax.jobs.compare import CompareConfig
from mpvic_jax.jobs.explore import ExploreConfig
from mpvic_jax.jobs.finetune import FinetuneConfig
from mpvic_jax.jobs.robot_tasks import ROBOT_PLANNER, RobotTaskConfig
from mpvic_jax.planning.presets import CURIOSITY_PLANNER
from mpvic_jax.sim.env import Arm, DomainRandomisation, EnvConfig, Excitation, Physics

LEGACY = pathlib.Path(__file__).parent / "legacy"


def as_json(value):
  return json.loads(json.dumps(value, default=str))


def stored(name: str) -> dict:
  return json.loads((LEGACY / name).read_text())


def test_an_old_default_main_job_reads_as_todays_defaults():
  """The CPU default main job's config.json of version 1 is today's default settings: such a
  run resumes with no flags (nothing differs)."""
  old = stored("explore_config_v1.json")
  assert "schema_version" not in old and old["explore"]["cem_preset"] == "real_robot"
  config = explore_cli.build_configs(explore_cli.parse_args([]), "curiosity")
  today = {"explore": dataclasses.asdict(config)}
  upgraded = rundir.upgrade(old, "explore")
  assert upgraded["schema_version"] == rundir.SCHEMA_VERSION
  assert rundir.changed_settings(upgraded, today) == []
  assert upgraded["explore"]["planner"] == as_json(dataclasses.asdict(CURIOSITY_PLANNER))
  assert "cem_preset" not in upgraded["explore"] and "apply" not in upgraded["explore"]
  assert "env" not in upgraded and "num_envs" not in upgraded["explore"]  # one place each
  assert ExploreConfig(**upgraded["explore"]) == config
  assert old["explore"]["cem_preset"] == "real_robot"  # the file read is not changed


def test_a_version_2_run_reads_with_its_env_and_model_nested():
  old = stored("explore_config_v2_tiny.json")
  assert old["schema_version"] == 2 and "env" in old and "hidden_sizes" in old["explore"]
  config = ExploreConfig(**rundir.upgrade(old, "explore")["explore"])
  # The tiny run's flags set the robots' count and the C engine; the rest at the defaults, its
  # excitation, tracker and (no) randomisation nested since (versions 5 and 6).
  assert config.env == EnvConfig(num_envs=4, physics=Physics(backend="c")) and config.num_envs == 4
  assert old["env"]["excitation"] is True and config.env.excitation == Excitation()
  assert config.env.randomisation == DomainRandomisation()
  assert config.model.hidden_sizes == (16,) and config.model.batch_size == 8
  assert config.model.max_epochs == 2 and config.model.num_members == 5
  assert config.planner == CURIOSITY_PLANNER and config.rounds == 1


def test_a_version_6_robot_prior_reads_with_its_physics_and_arm_nested():
  """Version 7 nested the physics (timestep, engine) and the arm (name, home): a robot prior of
  version 6 reads as the same flags give today."""
  old = stored("explore_config_v6_fr3_home.json")
  assert old["schema_version"] == 6 and old["explore"]["env"]["physics_dt"] == 0.001
  upgraded = rundir.upgrade(old, "explore")
  config = ExploreConfig(**upgraded["explore"])
  home = (0.0, -0.7, 0.0, -2.3, 0.0, 1.57, 0.785)
  assert config.env.physics == Physics(dt=0.001, backend="c") and config.env.arm == Arm("fr3", home)
  # (its model, from before K_prev was an input, reads 15 inputs: today's flag says so)
  flags = ["--robot-prior", "fr3", "--num-envs", "16", "--backend", "c", "--home",
           *map(str, home), "--dr-joint-scale", "0.8", "1.2", "--no-prev-stiffness-input"]
  today = explore_cli.build_configs(explore_cli.parse_args(flags), "curiosity")
  assert config == today
  assert rundir.changed_settings(upgraded, {"explore": dataclasses.asdict(today)}) == []
  assert as_json(dataclasses.asdict(config)) == upgraded["explore"]  # nothing lost, nothing new


def test_the_first_runs_settings_get_the_values_those_runs_had():
  """A file from before the settings the version-1 table adds (the env's randomisation, arm,
  controller, ...; the planning precision) reads as the version-1 file that has them."""
  full = stored("explore_config_v1.json")
  first = json.loads(json.dumps(full))
  del first["explore"]["planning_precision"]
  for key in rundir._ENV_ADDED:
    first["env"].pop(key, None)
  assert rundir.upgrade(first, "explore") == rundir.upgrade(full, "explore")


def test_an_old_fine_tuning_reads_with_its_planner_and_its_prior():
  old = stored("finetune_config_v1.json")
  upgraded = rundir.upgrade(old, "finetune")
  assert FinetuneConfig(**upgraded["finetune"]) == FinetuneConfig(
      **{k: v for k, v in old["finetune"].items()})
  assert FinetuneConfig(**upgraded["finetune"]).planner == CURIOSITY_PLANNER
  explore = ExploreConfig(**upgraded["explore"])
  assert as_json(dataclasses.asdict(explore)) == upgraded["explore"]  # nothing lost, nothing new
  assert explore.env.arm.name == "fr3" and explore.env.controller == "franky"  # the robot prior's
  assert explore.num_envs == 200 and explore.model.hidden_sizes == (128, 128, 128)
  old_first = json.loads(json.dumps(old))
  del old_first["gains_time_constant"]  # saved before it was recorded: franky's 0.1 s
  assert rundir.upgrade(old_first, "finetune") == upgraded


def test_an_old_comparison_reads_as_todays_defaults():
  upgraded = rundir.upgrade(stored("compare_settings_v1.json"), "compare")
  assert rundir.changed_settings(upgraded, {"config": dataclasses.asdict(CompareConfig())}) == []
  first = stored("compare_settings_v1.json")
  for name in ("bound_handling", "propagation", "start_stiffness"):  # before they were settings
    del first["config"]["evaluate"][name]
  first = rundir.upgrade(first, "compare")
  # Such comparisons planned with TS-inf: a resume with today's default (the mean) is refused.
  assert rundir.changed_settings(first, {"config": dataclasses.asdict(CompareConfig())}) == [
      "config.evaluate.planner.propagation"]


def test_an_old_pets_run_reads_as_todays_defaults():
  upgraded = rundir.upgrade(stored("pets_settings_v1.json"), "pets")
  today = {"pets": dataclasses.asdict(PETSConfig()),
           "task": dataclasses.asdict(tasks.TaskConfig(task="a"))}
  assert rundir.changed_settings(upgraded, today) == []
  assert upgraded["pets"]["planner"]["propagation"] == "ts_inf"


def test_old_robot_tasks_read_as_todays_defaults():
  old = stored("robot_tasks_summary_v1.json")
  upgraded = rundir.upgrade(old, "robot_tasks")
  assert RobotTaskConfig(**upgraded["config"]) == RobotTaskConfig()
  assert RobotTaskConfig(**upgraded["config"]).planner == ROBOT_PLANNER
  assert upgraded["tasks"] == old["tasks"] and upgraded["model"] == old["model"]


def test_files_this_version_cannot_read_are_refused(tmp_path):
  with pytest.raises(ValueError, match="schema_version=99"):
    rundir.upgrade({"schema_version": 99, "explore": {}}, "explore")
  with pytest.raises(ValueError, match="JSON object"):
    rundir.upgrade([1, 2], "explore")
  with pytest.raises(ValueError, match="job='sac'"):
    rundir.upgrade({}, "sac")
  (tmp_path / "settings.json").write_text("{not json")
  with pytest.raises(ValueError, match="not a settings file"):
    rundir.read_settings(tmp_path / "settings.json", "compare")
  with pytest.raises(FileNotFoundError, match="missing.json"):
    rundir.read_settings(tmp_path / "missing.json", "compare")


def test_check_out_holds_resumes_diffs_and_checks_writability(tmp_path):
  settings = {"pets": dataclasses.asdict(PETSConfig()), "task": {"task": "a"}}
  out = tmp_path / "run"
  assert rundir.check_out(out, "pets", settings, resume=False, file="s.json") is False
  rundir.write_settings(out / "s.json", settings)
  assert json.loads((out / "s.json").read_text())["schema_version"] == rundir.SCHEMA_VERSION
  with pytest.raises(ValueError, match="already holds a run"):
    rundir.check_out(out, "pets", settings, resume=False, file="s.json")
  assert rundir.check_out(out, "pets", settings, resume=True, file="s.json") is True
  other = {**settings, "pets": dataclasses.asdict(dataclasses.replace(PETSConfig(), trials=3))}
  with pytest.raises(ValueError, match=r"\['pets.trials'\]"):
    rundir.check_out(out, "pets", other, resume=True, file="s.json")
  blocker = tmp_path / "file"
  blocker.write_text("x")
  with pytest.raises(ValueError, match="--out .* not writable"):
    rundir.check_out(blocker / "sub", "pets", settings, resume=False)


def test_a_randomised_prior_keeps_its_randomisation():
  """The domain-randomised robot prior's settings (version 1, flat ``dr_*``) read with the same
  draws nested."""
  old = stored("explore_config_v1.json")
  old["env"].update(dr_joint_scale=[0.7, 1.8], dr_payload=0.5, dr_force_bias=1.5,
                    dr_force_noise=0.5)
  env = ExploreConfig(**rundir.upgrade(old, "explore")["explore"]).env
  assert env.randomisation == DomainRandomisation(joint_scale=(0.7, 1.8), payload=0.5,
                                                  force_bias=1.5, force_noise=0.5)
  assert env.randomized and env.randomizes_joints
