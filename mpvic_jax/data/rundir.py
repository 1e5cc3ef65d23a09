"""The one place that writes and reads a run directory of the main job (``jobs.explore``).

A run directory holds ``config.json`` (``{"explore": ..., "env": ..., ...}``: the job's and the
env's settings), ``checkpoints/`` (the whole run state after every stage, ``Checkpointer``),
``model/`` (``MODEL_DIR``: the final ``EnsembleState`` alone, which ``load_model`` reads back),
tables (CSV), arrays (NPZ), JSON summaries, plots and a video. Files are written under a
temporary name and renamed, so a kill never leaves a half-written file under its final name.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
from typing import Any

import jax
import numpy as np

from mpvic_jax._checks import changed_saved_settings, require_writable_dir
from mpvic_jax.data.checkpoint import Checkpointer
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.sim.env import EnvConfig

CONFIG_FILE = "config.json"
MODEL_DIR = "model"  # the final model of a run: an orbax checkpoint of the EnsembleState alone
# The fields of the job's saved settings that are the model's (``ensemble_config``).
MODEL_FIELDS = ("num_members", "hidden_sizes", "max_epochs", "batch_size")


def check_out(out: pathlib.Path, settings: dict, resume: bool,
              legacy_defaults: dict | None = None) -> bool:
  """Checks the run directory ``out`` before a job writes into it; returns whether the run there
  is resumed. Raises ``ValueError`` if ``out`` holds a run and ``resume`` is off, holds one whose
  ``config.json`` differs from ``settings`` (its ``legacy_defaults`` filled in:
  ``_checks.changed_saved_settings``), or is not writable."""
  out = pathlib.Path(out)
  held = (out / CONFIG_FILE).exists()
  if held and not resume:
    raise ValueError(f"--out {out} already holds a run; choose another directory or pass --resume")
  if held:
    diff = changed_saved_settings(out / CONFIG_FILE, settings, legacy_defaults)
    if diff:
      raise ValueError(f"--resume with settings that differ from the run's config.json: "
                       f"{diff}; pass the run's values (see config.json) as flags")
  require_writable_dir(out, "--out")
  return held


def ensemble_config(settings: dict[str, Any]) -> EnsembleConfig:
  """The ``EnsembleConfig`` of a job's settings (a dict with ``MODEL_FIELDS``; the rest of
  ``EnsembleConfig`` at its defaults). Raises ``ValueError`` for values it rejects."""
  fields = {name: settings[name] for name in MODEL_FIELDS}
  fields["hidden_sizes"] = tuple(fields["hidden_sizes"])
  return EnsembleConfig(**fields)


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
    meta = json.loads(config_path.read_text())
    model_config = ensemble_config(meta["explore"])
    env_config = EnvConfig(**meta["env"])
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
