"""The one place that writes and reads run directories: the main job's (``jobs.explore``), and
every job's settings files (the contract below: one schema version, one table of upgrades).

A run directory holds ``config.json`` (``{"schema_version": ..., "explore": ..., "env": ...,
...}``: the job's and the env's settings), ``checkpoints/`` (the whole run state after every
stage, ``Checkpointer``), ``model/`` (``MODEL_DIR``: the final ``EnsembleState`` alone, which
``load_model`` reads back), tables (CSV), arrays (NPZ), JSON summaries, plots and a video.
Files are written under a temporary name and renamed, so a kill never leaves a half-written file
under its final name.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
from typing import Any

import jax
import numpy as np

from mpvic_jax._checks import require_writable_dir
from mpvic_jax.data.checkpoint import Checkpointer
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.sim.env import EnvConfig

CONFIG_FILE = "config.json"
SETTINGS_FILE = "settings.json"  # of a comparison and of a PETS run
MODEL_DIR = "model"  # the final model of a run: an orbax checkpoint of the EnsembleState alone


# ------------------------------------------------------------------------------------------------
# Settings files: what each job saves of its settings, and how an older file is read
# ------------------------------------------------------------------------------------------------
# The version of every settings file this code writes (its "schema_version" entry; files written
# before there was one are version 1). Raise it with an entry in UPGRADES whenever a job's saved
# settings change shape (a setting added, moved or renamed).
SCHEMA_VERSION = 7
# Each job's settings file: explore's and finetune's CONFIG_FILE (``{"explore": ...}``, its env
# and model nested; a fine-tuning adding ``"finetune"``, ``"prior"``, ...), compare's and PETS's
# settings.json, the robot tasks' summary.json (its model, robot, rate and config).
JOBS = ("explore", "finetune", "compare", "pets", "robot_tasks")

# The env settings added since the first runs were saved, with the value those runs had.
_ENV_ADDED = {"platform": None, "dr_link_mass": 0.0, "dr_damping": None, "dr_friction": None,
              "dr_delay": 0.0, "dr_force_noise": 0.0, "arm": "panda", "home": None,
              "controller": "vic", "push_at": "tcp", "stiffness_latency": 0.0,
              "stiffness_rate": None, "rotational_stiffness": 30.0, "gains_time_constant": 0.1,
              "joint_limit_margin": 0.1, "dr_joint_scale": None, "dr_payload": 0.0,
              "dr_force_bias": 0.0}
# Version 2 nested each job's planner settings (``planning.presets.PlannerSettings``): the fields
# version 1 held flat move into ``planner``, the others get the value version-1 runs planned with.
_PLANNER_FIELDS = ("cem_preset", "particles", "propagation", "bound_handling", "shift_fill",
                   "start_stiffness", "apply")
_TASK_PLANNER_V1 = {"cem_preset": "simulation", "particles": 5, "propagation": "mean",
                    "bound_handling": "truncate", "shift_fill": "middle",
                    "start_stiffness": None, "apply": "mean"}
_CURIOSITY_V1 = {**_TASK_PLANNER_V1, "cem_preset": "real_robot", "apply": "best"}


def _added(prefix: str, values: dict) -> list[tuple]:
  return [("add", f"{prefix}.{name}", value) for name, value in values.items()]


def _moved(old: str, new: str, names) -> list[tuple]:
  """The moves of each of ``names`` from ``old.format(name)`` to ``new.format(name)``."""
  return [("move", old.format(name), new.format(name)) for name in names]


def _nested_planner(prefix: str, v1: dict) -> list[tuple]:
  """Version 1 -> 2 of a planner held flat in ``prefix``: its fields moved into
  ``prefix.planner``, the rest at ``v1``'s values (what version-1 runs planned with)."""
  return (_moved(prefix + ".{}", prefix + ".planner.{}", _PLANNER_FIELDS)
          + [("add", f"{prefix}.planner", {})] + _added(f"{prefix}.planner", v1))


_EXPLORE_V1 = (_added("env", _ENV_ADDED) + [("add", "explore.planning_precision", "highest")]
               + _nested_planner("explore", _CURIOSITY_V1))
# Version 3 nested the exploration's env and model configs in its own: the env moves in (the
# robots' count, held twice before, with it), the model's four fields saved before move into
# ``model`` with the rest of its ``EnsembleConfig`` at the values version-2 runs were built with.
_MODEL_FIELDS_V2 = ("num_members", "hidden_sizes", "max_epochs", "batch_size")
_MODEL_REST_V2 = {"input_dim": 15, "output_dim": 6, "learning_rate": 1e-3, "weight_decay": 5e-5,
                  "logvar_bound_weight": 0.01, "holdout_fraction": 0.1, "patience": 5,
                  "improvement_threshold": 0.01, "matmul_precision": "highest",
                  "platform": None}
_EXPLORE_V2 = ([("move", "env", "explore.env"),
                ("move", "explore.num_envs", "explore.env.num_envs")]
               + _moved("explore.{}", "explore.model.{}", _MODEL_FIELDS_V2)
               + _added("explore.model", _MODEL_REST_V2))
# Version 4 added the planners' ``initial_std`` (None: the quarter range every plan had before).
_STD_V3 = {"initial_std": None}
# Version 5 nested the env's domain randomisation (``dr_X`` -> ``randomisation.X``).
_DR_FIELDS = ("link_mass", "damping", "friction", "delay", "force_noise", "joint_scale",
              "payload", "force_bias")


def _nested_randomisation(env: str) -> list[tuple]:
  return _moved(env + ".dr_{}", env + ".randomisation.{}", _DR_FIELDS)


# Version 6 nested the env's excitation (its on/off flag, ``excitation``, becomes
# ``excitation.enabled``) and franky's tracker settings.
_EXCITATION_FIELDS = ("force_range", "target_range", "rest_start", "rest_stay")
_TRACKER_FIELDS = ("stiffness_latency", "stiffness_rate", "rotational_stiffness",
                   "gains_time_constant", "joint_limit_margin")


def _nested_env_parts(env: str) -> list[tuple]:
  return ([("move", f"{env}.excitation", f"{env}.excitation.enabled")]
          + _moved(env + ".{}", env + ".excitation.{}", _EXCITATION_FIELDS)
          + _moved(env + ".{}", env + ".tracker.{}", _TRACKER_FIELDS))


# Version 7 nested the env's physics (``physics_dt`` -> ``physics.dt``, and the engine's settings)
# and its arm (``arm`` -> ``arm.name``, ``home`` -> ``arm.home``).
_PHYSICS_FIELDS = ("backend", "solver_iterations", "ls_iterations", "platform")


def _nested_physics_arm(env: str) -> list[tuple]:
  return ([("move", f"{env}.physics_dt", f"{env}.physics.dt")]
          + _moved(env + ".{}", env + ".physics.{}", _PHYSICS_FIELDS)
          + [("move", f"{env}.arm", f"{env}.arm.name"), ("move", f"{env}.home", f"{env}.arm.home")])


# What older settings files lack or hold elsewhere: UPGRADES[job][v] turns a file of version v
# into one of v + 1, in order: ("add", dotted key, value) where the key's parent exists and the
# key does not (a setting older runs lacked, with the value they had); ("move", old, new) where
# ``old`` exists (a setting that moved; the new parents are created).
UPGRADES = {
    "explore": {1: _EXPLORE_V1, 2: _EXPLORE_V2, 3: _added("explore.planner", _STD_V3),
                4: _nested_randomisation("explore.env"), 5: _nested_env_parts("explore.env"),
                6: _nested_physics_arm("explore.env")},
    "finetune": {1: _EXPLORE_V1 + [("add", "gains_time_constant", 0.1)]
                 + _added("finetune", {"planner": _CURIOSITY_V1}), 2: _EXPLORE_V2,
                 3: _added("explore.planner", _STD_V3) + _added("finetune.planner", _STD_V3),
                 4: _nested_randomisation("explore.env"), 5: _nested_env_parts("explore.env"),
                 6: _nested_physics_arm("explore.env")},
    "compare": {1: _added("config.evaluate", {"bound_handling": "truncate",
                                              "propagation": "ts_inf", "start_stiffness": None})
                + _nested_planner("config.evaluate", _TASK_PLANNER_V1),
                3: _added("config.evaluate.planner", _STD_V3)},
    "pets": {1: _added("task.env", _ENV_ADDED)
             + [("add", "pets.bound_handling", "truncate"), ("add", "pets.ensemble.platform", None)]
             + _nested_planner("pets", {**_TASK_PLANNER_V1, "particles": 20,
                                        "propagation": "ts_inf"}),
             3: _added("pets.planner", _STD_V3), 4: _nested_randomisation("task.env"),
             5: _nested_env_parts("task.env"), 6: _nested_physics_arm("task.env")},
    "robot_tasks": {1: _nested_planner("config", {**_TASK_PLANNER_V1, "cem_preset": "real_robot",
                                                  "bound_handling": "cap",
                                                  "start_stiffness": 300.0}),
                    3: _added("config.planner", _STD_V3)},
}


def _node(settings: dict, dotted_key: str, create: bool = False):
  """(the dict holding ``dotted_key``'s last part, that part); (None, part) where a parent is
  missing (created with ``create``)."""
  *parents, last = dotted_key.split(".")
  node = settings
  for key in parents:
    if create and isinstance(node, dict) and not isinstance(node.get(key), dict):
      node[key] = {}
    node = node.get(key) if isinstance(node, dict) else None
  return (node if isinstance(node, dict) else None), last


def upgrade(settings: dict, job: str) -> dict:
  """``settings`` (a job's settings file as read back from JSON, any version) in this version's
  shape (``UPGRADES``), with ``schema_version`` = ``SCHEMA_VERSION``. Raises ``ValueError`` for
  an unknown job or a file written by a newer version."""
  if job not in UPGRADES:
    raise ValueError(f"job={job!r} must be one of {JOBS}")
  if not isinstance(settings, dict):
    raise ValueError(f"a settings file holds a JSON object, not {type(settings).__name__}")
  settings = json.loads(json.dumps(settings))  # a copy
  version = settings.pop("schema_version", 1)
  if not isinstance(version, int) or not 1 <= version <= SCHEMA_VERSION:
    raise ValueError(f"schema_version={version!r}: this version of mpvic_jax reads settings "
                     f"files of versions 1 to {SCHEMA_VERSION}; a newer one wrote it")
  for v in range(version, SCHEMA_VERSION):
    for op, key, value in UPGRADES[job].get(v, ()):
      if op == "move":
        node, last = _node(settings, key)
        if node is not None and last in node:
          moved = node.pop(last)
          target, new_last = _node(settings, value, create=True)
          target[new_last] = moved
      else:
        node, last = _node(settings, key)
        if node is not None:
          node.setdefault(last, value)
  return {"schema_version": SCHEMA_VERSION, **settings}


def write_settings(path: pathlib.Path, settings: dict) -> None:
  """A job's ``settings`` at ``path`` (atomically), stamped with ``SCHEMA_VERSION``."""
  write_json(path, {"schema_version": SCHEMA_VERSION, **settings})


def read_settings(path: pathlib.Path, job: str) -> dict:
  """``job``'s settings file at ``path``, of any version, in this version's shape (``upgrade``).
  ``FileNotFoundError`` names a missing file; ``ValueError`` one this version cannot read."""
  try:
    return upgrade(read_json(path), job)
  except json.JSONDecodeError as err:
    raise ValueError(f"{path} is not a settings file ({err})") from err


def changed_settings(saved: dict, wanted: dict, prefix: str = "") -> list[str]:
  """Dotted names of the entries of ``wanted`` (e.g. ``{"env": dataclasses.asdict(config)}``)
  whose value ``saved`` (the same, read back from JSON) lacks or holds differently; nested dicts
  are compared entry by entry, values as JSON (a tuple equals the list it was saved as)."""
  changed = []
  for key, value in wanted.items():
    old = saved.get(key) if isinstance(saved, dict) else None
    if isinstance(value, dict) and isinstance(old, dict):
      changed += changed_settings(old, value, f"{prefix}{key}.")
    elif json.dumps(old, default=str) != json.dumps(value, default=str):
      changed.append(prefix + key)
  return sorted(changed)


def check_out(out: pathlib.Path, job: str, settings: dict, resume: bool,
              file: str = CONFIG_FILE, flag: str = "--out") -> bool:
  """Checks the directory ``out`` before ``job`` writes into it; returns whether the run there
  (its settings ``file``) is resumed. Raises ``ValueError`` if ``out`` holds a run and ``resume``
  is off, holds one whose settings (``read_settings``) differ from ``settings`` in any entry
  ``settings`` has, or is not writable (``flag``: the command-line flag that named it)."""
  out = pathlib.Path(out)
  path = out / file
  held = path.exists()
  if held and not resume:
    raise ValueError(f"{flag} {out} already holds a run; choose another directory or pass "
                     f"--resume")
  if held:
    diff = changed_settings(read_settings(path, job), settings)
    if diff:
      raise ValueError(f"--resume with settings that differ from the run's {file}: {diff}; "
                       f"pass the run's values (see {path}) as flags")
  require_writable_dir(out, flag)
  return held


def write_json(path: pathlib.Path, value) -> None:
  """``value`` as indented JSON at ``path`` (atomically)."""
  path = pathlib.Path(path)
  tmp = path.with_suffix(".tmp")
  tmp.write_text(json.dumps(value, indent=2, default=str))
  os.replace(tmp, path)


def read_json(path: pathlib.Path):
  """The JSON at ``path`` (``write_json``'s); ``FileNotFoundError`` names the path."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{path} does not exist")
  return json.loads(path.read_text())


def save_npz(path: pathlib.Path, arrays: dict[str, np.ndarray]) -> None:
  """``arrays`` compressed at ``path`` (atomically)."""
  path = pathlib.Path(path)
  tmp = path.with_suffix(".tmp.npz")
  np.savez_compressed(tmp, **arrays)
  os.replace(tmp, path)


def save_npz_sets(path: pathlib.Path, sets: dict[str, dict[str, np.ndarray]]) -> None:
  """Named sets of arrays ``{set: {field: array}}`` in one NPZ (keys ``set/field``)."""
  save_npz(path, {f"{name}/{k}": v for name, data in sets.items() for k, v in data.items()})


def load_npz_sets(path: pathlib.Path, names) -> dict[str, dict[str, np.ndarray]]:
  """The sets ``names`` of ``save_npz_sets``'s file at ``path``."""
  with np.load(path) as f:
    return {name: {k.split("/", 1)[1]: f[k] for k in f.files if k.startswith(name + "/")}
            for name in names}


def write_csv(path: pathlib.Path, rows: list[dict]) -> None:
  """Rows of dicts as a CSV table (the union of their keys, in first-seen order, as columns)."""
  fields = list(dict.fromkeys(k for r in rows for k in r))
  tmp = pathlib.Path(path).with_suffix(".tmp")
  with open(tmp, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
  os.replace(tmp, path)


def read_csv(path: pathlib.Path) -> list[dict]:
  """``write_csv``'s rows back, numbers as int or float, empty cells as ''."""
  with open(path) as f:
    return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _number(text: str):
  try:
    value = float(text)
  except ValueError:
    return text
  return int(value) if value.is_integer() and "." not in text else value


def write_events(run_dir: pathlib.Path, prefix: str, step: int, row: dict) -> None:
  """The numbers of ``row`` as TensorBoard scalars ``prefix/<name>`` at ``step`` in
  ``run_dir/tensorboard`` (one events file per step, closed: ``close()`` is what waits for
  tensorboardX's writer thread)."""
  from tensorboardX import SummaryWriter  # pylint: disable=import-outside-toplevel
  events = SummaryWriter(str(pathlib.Path(run_dir) / "tensorboard"),
                         filename_suffix=f".stage{step}")
  for name, value in row.items():
    if name != "stage" and isinstance(value, (int, float)):
      events.add_scalar(f"{prefix}/{name}", value, global_step=step)
  events.close()


def save_model(run_dir: pathlib.Path, step: int, model_state, settings: dict) -> None:
  """The final model (``model/``) with the run's ``settings``; a step already saved is kept
  (a resumed run that had finished)."""
  with Checkpointer(pathlib.Path(run_dir) / MODEL_DIR, max_to_keep=1) as ckpt:
    if ckpt.latest_step() != step:
      ckpt.save(step, model_state, settings)


def load_model(run_dir: str | os.PathLike) -> tuple[ProbabilisticEnsemble, Any, dict]:
  """The final model of a finished run directory, for reuse (e.g. ``jobs.evaluate``).

  Returns (ensemble, its ``EnsembleState``, the run's config.json dict with ``env_config``, the
  run's ``EnvConfig``, added). Raises ``FileNotFoundError`` for a missing directory or model,
  ``ValueError`` for a config.json this version cannot read, ``CheckpointError`` for a damaged
  model.
  """
  run_dir = pathlib.Path(run_dir)
  if not run_dir.is_dir():
    raise FileNotFoundError(f"model directory {run_dir} does not exist")
  config_path = run_dir / CONFIG_FILE
  if not config_path.is_file():
    raise FileNotFoundError(f"{run_dir} is not an exploration run directory (no config.json)")
  try:
    saved = read_json(config_path)  # a fine-tuning's run holds its prior's settings too
    meta = upgrade(saved, "finetune" if "finetune" in saved else "explore")
    model_config = EnsembleConfig(**meta["explore"]["model"])
    env_config = EnvConfig(**meta["explore"]["env"])
  except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
    raise ValueError(f"{config_path} holds a config this version cannot use "
                     f"({type(err).__name__}: {err})") from err
  model_dir = run_dir / MODEL_DIR
  if not model_dir.is_dir():
    raise FileNotFoundError(f"{run_dir} holds no final model ({model_dir} is missing): the run "
                            f"has not finished; finish it with `python -m mpvic_jax.explore "
                            f"--out {run_dir} --resume`")
  ensemble = ProbabilisticEnsemble(model_config)
  with Checkpointer(model_dir, max_to_keep=1) as ckpt:
    model_state, _ = ckpt.restore(ensemble.init(jax.random.PRNGKey(0)))
  meta["env_config"] = env_config
  return ensemble, model_state, meta
