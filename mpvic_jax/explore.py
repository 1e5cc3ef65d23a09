"""``python -m mpvic_jax.explore``: learn the generalised impedance model (the paper's Algorithm 1).

Stages, all on N parallel robots in the free-space excitation (random force in [-20, 20] N and
target within ±10 cm, new every step):
  0. random trials: ``initial_steps`` env steps with uniformly random stiffness fill the buffer;
  1. ``rounds`` times: fit the PE model on the buffer (warm start, holdout early stop), score it on
     the held-out sets, then explore ``round_steps`` env steps, every step a batched CEM plan per
     robot that maximises the ensemble's disagreement (eq. (6); ``--exploration random``: uniform K
     instead), appending the transitions;
  2. a last fit and score on everything.
Exploration runs as one jitted ``lax.scan`` per ``chunk_steps`` steps (plan_batch -> step_batch ->
buffer append); training is the ensemble's jitted epoch; Python only loops over rounds, logs and
checkpoints.

Held-out sets (never trained on, seeds apart from exploration; ``HELDOUT_SETS``): ``free_space``
(the excitation under random K), ``task_a`` (home target, sinusoidal force of amplitude 10 N plus
U[-5, 5] N noise, random K) and ``task_c`` (task c's push of a cube of random mass, random K_x,
K_y, K_z held at 1000; the force is the wrist estimate the planner sees there).

Run directory: ``config.json``, ``metrics.csv`` (one row per fit: transitions, held-out MSE and
NLL per set, epochs, skipped steps, diverged envs, non-finite costs, wall time per phase),
``tensorboard/`` (the same numbers as TensorBoard scalars ``explore/<column>`` per stage),
``checkpoints/`` (orbax, after every round: model, buffer, env and planner state, keys, metrics),
``model/`` (orbax, the final ``EnsembleState`` alone: ``load_model(run_dir)`` reads it back, as
``python -m mpvic_jax.evaluate --model RUN_DIR`` does), ``heldout.npz``, ``transitions.npz``,
``learning_curve.png``, ``visited.png``, ``summary.json`` and ``robot0.mp4``. ``--exploration both`` runs curiosity and random on the same budget and seed
into ``OUT/curiosity`` and ``OUT/random`` and plots both curves in ``OUT/comparison.png``.
``--resume`` continues a killed run from its last complete round. ``--devices N|all`` shards the
robots over JAX devices (``sharding``), ``--data-parallel-fit`` splits each training minibatch
over them too, and ``--distributed`` makes this one process of a multi-host run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import os
import pathlib
import sys
import time
from typing import Any

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from mpvic_jax import buffer as buffer_lib
from mpvic_jax import cem, fused_mlp, mpc, sharding, tasks
from mpvic_jax._checks import (changed_saved_settings, require_float, require_nonnegative_int,
                               require_positive_int, require_writable_dir)
from mpvic_jax.checkpoint import Checkpointer
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.ensemble import (PRECISIONS, EnsembleConfig, ProbabilisticEnsemble,
                                check_precision, dataset_from_transitions, leading_rows_mean,
                                total_variance)
from mpvic_jax.env import EnvConfig, ImpedanceEnv

EXPLORATIONS = ("curiosity", "random")
MODEL_DIR = "model"  # the final model of a run: an orbax checkpoint of the EnsembleState alone
CEM_PRESETS = {"simulation": cem.CEMConfig.simulation, "real_robot": cem.CEMConfig.real_robot}


def check_cem_preset(preset: str) -> None:
  if preset not in CEM_PRESETS:
    raise ValueError(f"cem_preset={preset!r} must be one of {tuple(CEM_PRESETS)}")


def cem_config_for(preset: str, env_config: EnvConfig,
                   fixed: tuple[float | None, ...] | None = None,
                   bound_handling: str = "truncate") -> cem.CEMConfig:
  """The CEM preset (a key of ``CEM_PRESETS``) over the env's stiffness bounds on every axis,
  holding the ``fixed`` axes (N/m, None = optimised), with the sampler ``bound_handling``
  (``cem.BOUND_HANDLING``), for plans batched over robots inside a jitted episode or chunk
  (exploration, task evaluation, PETS).

  Its loops stay rolled on every backend: a batched plan's iteration is large, so unrolling
  (``CEMConfig``'s choice on accelerators, which pays off for one robot's plan latency) only
  multiplies the compile time of the program around it."""
  check_cem_preset(preset)
  return CEM_PRESETS[preset](lower=(env_config.stiffness_min,) * 3,
                             upper=(env_config.stiffness_max,) * 3, fixed=fixed,
                             bound_handling=bound_handling, unroll=False)


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
  """What the job runs (validated on construction). Budget: num_envs x (initial_steps + rounds x
  round_steps) transitions (10 Hz steps of all robots).

  Attributes:
    num_envs: parallel robots.
    initial_steps: env steps of random trials before the first fit.
    round_steps: env steps per exploration round.
    rounds: exploration rounds.
    exploration: 'curiosity' (CEM on the epistemic cost) or 'random' (uniform K).
    num_members, hidden_sizes: the PE model.
    max_epochs: most epochs per fit (early stopping usually ends sooner).
    batch_size: training minibatch per member.
    cem_preset: 'simulation' (200/40/0.1/10/5) or 'real_robot' (64/32/0.5/5/5).
    apply: which stiffness the exploration planner applies: 'mean' (refined CEM mean) or 'best'
      (cheapest sampled sequence, the default: on the CPU default run it reached random
      exploration's final held-out error with ~40% fewer transitions, 'mean' did not reach it);
      see ``mpc.PlannerConfig``.
    position_bound: m, or None (the paper's cost): curiosity plans pay for predicted TCP
      positions more than this from home on any axis (``mpc.ExplorationCostParams``), which
      keeps robots out of the far, fast states where they leave their joint limits and their
      transitions are lost.
    planning_precision: matmul precision of the curiosity planner's model evaluations
      (``ensemble.PRECISIONS``); fitting and held-out scoring stay at full precision. 'bf16'
      planned 4x faster than 'highest' on an H100 at 4 096 robots with the chosen K within
      sampling noise of float32's (docs/speed.md, "bf16 hidden activations"), and 'bf16-fused' (the
      model's forward pass as one Pallas kernel, ``fused_mlp``) 1.9x faster again (8 946 ->
      16 979 plans/s, H100) with the GPU main job's collection 9.8 -> 5.5 s at the same
      held-out errors, so 'bf16-fused' is the accelerator default (it needs hidden widths that
      are powers of two in [16, 256]); the CPU default stays 'highest' (the CPU main job collected
      no faster planning in 'bf16', docs/speed.md "bf16 planning on the CPU"; the kernel is
      GPU-only).
    heldout_envs, heldout_steps: size of each held-out set (robots x steps).
    chunk_steps: env steps per jitted exploration call (progress granularity).
    seed: the one seed every random choice flows from.
    keep_checkpoints: checkpoints kept.
  """
  num_envs: int = 32
  initial_steps: int = 50
  round_steps: int = 50
  rounds: int = 3
  exploration: str = "curiosity"
  num_members: int = 5
  hidden_sizes: tuple[int, ...] = (128, 128, 128)
  max_epochs: int = 40
  batch_size: int = 256
  cem_preset: str = "real_robot"
  apply: str = "best"
  position_bound: float | None = None
  planning_precision: str = "highest"
  heldout_envs: int = 16
  heldout_steps: int = 50
  chunk_steps: int = 10
  seed: int = 0
  keep_checkpoints: int = 3

  def __post_init__(self):
    for name in ("num_envs", "initial_steps", "round_steps", "max_epochs", "heldout_envs",
                 "heldout_steps", "chunk_steps", "keep_checkpoints", "num_members", "batch_size"):
      require_positive_int(name, getattr(self, name))
    require_nonnegative_int("rounds", self.rounds)
    require_nonnegative_int("seed", self.seed)
    if self.exploration not in EXPLORATIONS:
      raise ValueError(f"exploration={self.exploration!r} must be one of {EXPLORATIONS}")
    if self.apply not in mpc.APPLY_MODES:
      raise ValueError(f"apply={self.apply!r} must be one of {mpc.APPLY_MODES}")
    check_cem_preset(self.cem_preset)
    check_precision(self.planning_precision, "planning_precision")
    if self.planning_precision == "bf16-fused":
      try:
        fused_mlp.check_hidden_sizes(tuple(self.hidden_sizes))
      except ValueError as err:
        raise ValueError(f"{err} (planning_precision='bf16-fused'; 'bf16' plans any width)") from None
    if self.position_bound is not None:
      require_float("position_bound", self.position_bound, 0.0, low_open=True)
    for name in ("initial_steps", "round_steps"):
      if getattr(self, name) % self.chunk_steps:
        raise ValueError(f"{name}={getattr(self, name)} must be a multiple of chunk_steps="
                         f"{self.chunk_steps}")
    ensemble = self.ensemble_config()  # validates members / widths
    first = self.num_envs * self.initial_steps
    if first - math.ceil(ensemble.holdout_fraction * first) < self.batch_size:
      raise ValueError(f"batch_size={self.batch_size} must be <= the training part of the first "
                       f"fit's num_envs x initial_steps = {first} transitions (90%)")

  @classmethod
  def default_for(cls, platform: str) -> "ExploreConfig":
    """CPU: a run of a few minutes on 2 cores. Accelerators: the paper's scale (100 000
    transitions, 5 x 3 x 256 model, simulation CEM preset) spread over 4 096 robots, planned
    in bf16 with the fused forward kernel."""
    if platform == "cpu":
      return cls()
    return cls(num_envs=4096, initial_steps=5, round_steps=5, rounds=4, chunk_steps=5,
               cem_preset="simulation", planning_precision="bf16-fused",
               hidden_sizes=(256, 256, 256), max_epochs=100, heldout_envs=256, heldout_steps=20)

  @property
  def budget(self) -> int:
    return self.num_envs * (self.initial_steps + self.rounds * self.round_steps)

  def ensemble_config(self) -> EnsembleConfig:
    return EnsembleConfig(num_members=self.num_members, hidden_sizes=tuple(self.hidden_sizes),
                          max_epochs=self.max_epochs, batch_size=self.batch_size)


# ------------------------------------------------------------------------------------------------
# Jitted pieces
# ------------------------------------------------------------------------------------------------
class Explorer:
  """The env, model, planner and the jitted chunk functions of one run. ``fit_devices``: fit the
  model data-parallel over these devices (``ProbabilisticEnsemble``'s ``batch_devices``).
  ``devices``: the JAX devices the robots are sharded over (None: one); with several, each
  device plans its own robots (``mpc.MPVICPlanner.plan_batch``'s ``devices``, a ``shard_map``),
  so 'bf16-fused' planning runs its kernel per device (XLA would not partition it).
  ``planning_precision``: the precision the planner runs at (the config's)."""

  def __init__(self, config: ExploreConfig, env_config: EnvConfig,
               fit_devices: list | None = None, devices: list | None = None):
    self.config, self.env = config, ImpedanceEnv(env_config)
    self.ensemble = ProbabilisticEnsemble(config.ensemble_config(), batch_devices=fit_devices)
    self.devices = list(devices) if devices is not None and len(devices) > 1 else None
    self.planning_precision = config.planning_precision
    planning_model = self.ensemble  # the same parameters, evaluated at planning_precision
    if self.planning_precision != self.ensemble.config.matmul_precision:
      planning_model = ProbabilisticEnsemble(dataclasses.replace(
          self.ensemble.config, matmul_precision=self.planning_precision))
    self.planner = mpc.MPVICPlanner(
        planning_model, mpc.exploration_cost,
        mpc.PlannerConfig(cem=cem_config_for(config.cem_preset, env_config), propagation="mean",
                          apply=config.apply))
    self.predict = jax.jit(self.ensemble.predict)
    self.random_chunk = jax.jit(self._random_chunk)
    self.curious_chunk = jax.jit(self._curious_chunk)

  def _random_stiffness(self, key, shape):
    ec = self.env.config
    return jax.random.uniform(key, shape, minval=ec.stiffness_min, maxval=ec.stiffness_max)

  def _random_chunk(self, env_state, buf, key):
    """chunk_steps env steps with uniformly random K, appended to the buffer."""
    c = self.config
    stiffness = self._random_stiffness(key, (c.chunk_steps, c.num_envs, 3))
    env_state, tr = self.env.rollout(env_state, stiffness)
    return env_state, buffer_lib.append(buf, tr), {"nonfinite_costs": jnp.zeros((), jnp.int32),
                                                   "stiffness": tr.stiffness}

  def _curious_chunk(self, model_state, env_state, plan_state, buf, key):
    """chunk_steps env steps, each a batched exploration plan per robot then an env step."""
    bound = self.config.position_bound
    cost_params = mpc.ExplorationCostParams(
        output_scale=model_state.normaliser.target_std ** 2,
        position_bound=jnp.inf if bound is None else bound)

    def step(carry, k):
      env_state, plan_state, buf = carry
      stiffness, plan_state, info = self.planner.plan_batch(
          model_state, plan_state, env_state.obs, env_state.force, env_state.target, cost_params, k,
          devices=self.devices)
      env_state, tr = self.env.step_batch(env_state, stiffness)
      return (env_state, plan_state, buffer_lib.append(buf, tr)), (
          jnp.sum(info.nonfinite_costs), tr.stiffness)

    (env_state, plan_state, buf), (nonfinite, stiffness) = jax.lax.scan(
        step, (env_state, plan_state, buf), jax.random.split(key, self.config.chunk_steps))
    return env_state, plan_state, buf, {"nonfinite_costs": jnp.sum(nonfinite),
                                        "stiffness": stiffness}


HELDOUT_SETS = ("free_space", "task_a", "task_c")


def heldout_sets(env_config: EnvConfig, config: ExploreConfig) -> dict[str, dict[str, np.ndarray]]:
  """The held-out transitions (valid only), seeded apart from exploration, under uniformly random
  stiffness: ``free_space`` (the excitation of model learning), ``task_a`` (task a's schedule,
  ``tasks.TaskEnv``, with a random phase per robot and axis and force from the first step) and
  ``task_c`` (task c pushing from the first step, its 1 s path shortened to fit the set). Each:
  dict of (n, dim) arrays of FIELDS.

  Always simulated by MuJoCo's C engine (``backend='c'``), whatever the run's backend: the
  reference physics in float64, so a seed gives the same held-out sets on every machine, and on
  a GPU this avoids compiling three more MJX programs (~25 s each) for a few thousand steps."""
  n, steps = config.heldout_envs, config.heldout_steps
  key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1_000_003)
  k_free, k_task, k_kfree, k_ktask = jax.random.split(key, 4)
  ec = dataclasses.replace(env_config, backend="c")
  stiffness = lambda k: jax.random.uniform(k, (steps, n, 3), minval=ec.stiffness_min,
                                           maxval=ec.stiffness_max)
  free_env = ImpedanceEnv(dataclasses.replace(ec, num_envs=n))
  _, free = jax.jit(free_env.rollout)(free_env.reset_batch(k_free), stiffness(k_kfree))
  out = {"free_space": {f: np.asarray(getattr(free, f)) for f in (*buffer_lib.FIELDS, "valid")}}
  duration, robot = steps * ec.env_dt, dataclasses.replace(ec, num_envs=1)
  out["task_a"] = _task_transitions(
      tasks.TaskConfig(task="a", duration=duration, rest_s=0.0, random_phase=True, env=robot),
      k_task, stiffness(k_ktask))
  k_push, k_kpush = jax.random.split(jax.random.fold_in(key, 3))
  out["task_c"] = _task_transitions(
      tasks.TaskConfig(task="c", duration=duration, rest_s=0.0,
                       target_ramp_s=min(1.0, duration), env=robot),
      k_push, stiffness(k_kpush))
  result = {}
  for name, arrays in out.items():
    valid = np.asarray(arrays["valid"]).reshape(-1)
    result[name] = {f: np.asarray(arrays[f]).reshape(valid.size, -1)[valid]
                    for f in buffer_lib.FIELDS}
  return result


def _task_transitions(task_config: tasks.TaskConfig, key: jax.Array,
                      stiffness: jax.Array) -> dict[str, jax.Array]:
  """(steps, n, ...) transitions of n task episodes under ``stiffness`` (steps, n, 3) N/m (the
  stiffness recorded is the one applied: the task may hold an axis)."""
  task = tasks.TaskEnv(task_config)

  def episode(reset_key, ks):
    def step(state, k):
      after = task.step_stiffness(state, k)
      applied = jnp.stack([after.metrics[f"stiffness_{a}"] for a in "xyz"])
      return after, (state.obs, applied, after.obs, after.metrics["diverged"])
    _, out = jax.lax.scan(step, task.reset(reset_key), ks)
    return out

  obs, applied, next_obs, diverged = jax.jit(jax.vmap(episode, in_axes=(0, 1), out_axes=1))(
      jax.random.split(key, stiffness.shape[1]), stiffness)
  return {"obs": obs[..., :6], "stiffness": applied, "force": obs[..., 6:9],
          "target": obs[..., 9:12], "next_obs": next_obs[..., :6], "valid": diverged == 0}


def score(predict, model_state, data: dict[str, np.ndarray], rows: int | None = None) -> dict:
  """Held-out error of ``predict`` (a jitted ``ProbabilisticEnsemble.predict``) in physical
  units: MSE of the ensemble-mean Δs (position m², velocity
  (m/s)²) and the mean Gaussian NLL (nats per transition) of the moment-matched mixture. The
  n transitions are padded to ``rows`` (default n; the padding is not scored), so sets of
  different sizes can share one compiled program."""
  ds = dataset_from_transitions(*(data[f] for f in buffer_lib.FIELDS), xp=np)
  n = len(ds.inputs)
  rows = n if rows is None else rows
  if rows < n:
    raise ValueError(f"rows={rows} is smaller than the {n} transitions given")
  pad = lambda a: np.pad(a, ((0, rows - n), (0, 0)))
  scores = _masked_scores(predict, model_state, pad(ds.inputs), pad(ds.targets), n)
  return {name: float(value) for name, value in jax.device_get(scores).items()}


@functools.partial(jax.jit, static_argnums=0)
def _masked_scores(predict, model_state, inputs, targets, n):
  """``score``'s statistics over the first n rows (one jit)."""
  mean, var = predict(model_state, inputs)
  mu, total = jnp.mean(mean, axis=0), total_variance(mean, var)
  err = (mu - targets) ** 2
  nll = jnp.sum(0.5 * (err / total + jnp.log(2 * jnp.pi * total)), axis=-1)
  return {"mse_pos": leading_rows_mean(err[:, :3], n, None),
          "mse_vel": leading_rows_mean(err[:, 3:], n, None),
          "nll": leading_rows_mean(nll, n, None)}


def score_sets(predict, model_state, heldout: dict[str, dict[str, np.ndarray]]) -> dict:
  """``score`` on every held-out set: {"<set>_<metric>": value} (e.g. ``free_space_mse_pos``);
  all sets padded to the largest, one compiled program."""
  rows = max(len(data["obs"]) for data in heldout.values())
  return {f"{name}_{metric}": value for name, data in heldout.items()
          for metric, value in score(predict, model_state, data, rows).items()}


def load_model(run_dir: str | os.PathLike) -> tuple[ProbabilisticEnsemble, Any, dict]:
  """The final model of a finished run directory, for reuse (e.g. ``mpvic_jax.evaluate``).

  Returns (ensemble, its ``EnsembleState``, the run's config.json dict). Raises
  ``FileNotFoundError`` for a missing directory or model, ``ValueError`` for a config.json this
  version cannot read, ``CheckpointError`` for a damaged model.
  """
  run_dir = pathlib.Path(run_dir)
  if not run_dir.is_dir():
    raise FileNotFoundError(f"model directory {run_dir} does not exist")
  config_path = run_dir / "config.json"
  if not config_path.is_file():
    raise FileNotFoundError(f"{run_dir} is not an exploration run directory (no config.json)")
  try:
    meta = json.loads(config_path.read_text())
    saved = dict(meta["explore"])
    saved["hidden_sizes"] = tuple(saved["hidden_sizes"])
    config = ExploreConfig(**saved)
    env_config = EnvConfig(**meta["env"])
  except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
    raise ValueError(f"{config_path} holds a config this version cannot use "
                     f"({type(err).__name__}: {err})") from err
  model_dir = run_dir / MODEL_DIR
  if not model_dir.is_dir():
    raise FileNotFoundError(f"{run_dir} holds no final model ({model_dir} is missing): the run "
                            f"has not finished; finish it with `python -m mpvic_jax.explore "
                            f"--out {run_dir} --resume`")
  ensemble = ProbabilisticEnsemble(config.ensemble_config())
  with Checkpointer(model_dir, max_to_keep=1) as ckpt:
    model_state, _ = ckpt.restore(ensemble.init(jax.random.PRNGKey(0)))
  meta["env_config"] = env_config
  return ensemble, model_state, meta


# ------------------------------------------------------------------------------------------------
# The job
# ------------------------------------------------------------------------------------------------
def shard_envs(state: dict, devices: list) -> dict:
  """Places the run state on ``devices``: the env and planner states split along their env axis,
  everything else (model, buffer, key) replicated (``sharding``)."""
  return {name: (sharding.split_batch if name in ("env", "plan") else sharding.replicate)(
      value, devices) for name, value in state.items()}


def run(config: ExploreConfig, env_config: EnvConfig, out: pathlib.Path, resume: bool,
        progress_bar: bool = True, explorer: Explorer | None = None, devices: int = 1,
        data_parallel_fit: bool = False) -> dict:
  """Runs (or resumes) one exploration run into ``out``; returns the summary dict.

  ``explorer``: reuse one built for the same configs and devices (its compiled functions are kept).
  ``devices``: shard the robots over this many devices (0 = all; ``shard_envs``); a run may be
  resumed on another device count. ``data_parallel_fit``: with several devices, split each
  training minibatch over them instead of every device fitting all of it (same numbers up to
  float rounding; ignored where ``explorer`` is given: build it with ``fit_devices``).
  """
  device_list = sharding.resolve_devices(devices, config.num_envs, "num_envs")
  explorer = explorer or Explorer(config, env_config,
                                  fit_devices=device_list if data_parallel_fit else None,
                                  devices=device_list)
  env, ensemble = explorer.env, explorer.ensemble
  meta = {"explore": dataclasses.asdict(config), "env": dataclasses.asdict(env_config),
          "resolved_backend": env.backend, "jax_backend": jax.default_backend(),
          "device": jax.devices()[0].device_kind,
          "run": {"devices": len(device_list), "data_parallel_fit": bool(data_parallel_fit),
                  "planning_precision": explorer.planning_precision}}  # the one planned at
  primary = sharding.is_primary()  # the one process that writes files (several hosts)
  if not resume and primary:
    (out / "config.json").write_text(json.dumps(meta, indent=2))

  heldout_path = out / "heldout.npz"
  if heldout_path.exists():
    with np.load(heldout_path) as f:
      heldout = {name: {k.split("/", 1)[1]: f[k] for k in f.files if k.startswith(name + "/")}
                 for name in HELDOUT_SETS}
  else:
    heldout = heldout_sets(env_config, config)
    if primary:
      _save_npz(heldout_path, {f"{name}/{k}": v for name, d in heldout.items() for k, v in d.items()})

  key_env, key_model, key_loop = jax.random.split(jax.random.PRNGKey(config.seed), 3)
  state = {"model": ensemble.init(key_model),
           "buffer": buffer_lib.create(config.budget),
           "env": env.reset_batch(key_env, config.num_envs),
           "plan": jax.tree.map(lambda a: jnp.broadcast_to(a, (config.num_envs, *a.shape)),
                                explorer.planner.init()),
           "key": key_loop}
  rows, completed = [], 0
  ckpt = Checkpointer(out / "checkpoints", max_to_keep=config.keep_checkpoints)
  if resume and ckpt.latest_step() is not None:
    state, saved = ckpt.restore(state)
    rows, completed = saved["rows"], saved["completed"]
    print(f"resuming {out} after stage {completed} ({int(state['buffer'].size)} transitions)")
  state = shard_envs(state, device_list)

  total_stages = config.rounds + 2  # random trials, rounds, final fit
  from tensorboardX import SummaryWriter  # pylint: disable=import-outside-toplevel
  bar = tqdm(total=config.budget, unit="tr", desc=config.exploration,
             disable=not (progress_bar and primary),
             initial=int(state["buffer"].added) + int(state["buffer"].rejected))
  chosen_k = []

  def collect(steps, random_mode):
    nonlocal state
    nonfinite, start = 0, time.perf_counter()
    for _ in range(steps // config.chunk_steps):
      key, sub = jax.random.split(state["key"])
      if random_mode:
        env_state, buf, info = explorer.random_chunk(state["env"], state["buffer"], sub)
      else:
        env_state, plan, buf, info = explorer.curious_chunk(
            state["model"], state["env"], state["plan"], state["buffer"], sub)
        state["plan"] = plan
      state.update(env=env_state, buffer=buf, key=key)
      nonfinite += int(info["nonfinite_costs"])
      chosen_k.append(sharding.to_host(info["stiffness"][:, 0]))
      bar.n = int(buf.added) + int(buf.rejected)
      bar.refresh()
    return nonfinite, time.perf_counter() - start

  for stage in range(completed, total_stages):
    row = {"stage": stage}
    if stage == 0:
      row["nonfinite_costs"], row["collect_s"] = collect(config.initial_steps, True)
    else:
      start = time.perf_counter()
      bar.set_postfix_str(f"stage {stage}/{total_stages - 1}: training")
      fit_key = jax.random.fold_in(state["key"], stage)
      state["model"], fit = ensemble.fit(state["model"], buffer_lib.to_dataset(state["buffer"]),
                                         fit_key, capacity=config.budget)
      row.update(fit_s=time.perf_counter() - start, epochs=fit["epochs"],
                 skipped_minibatches=fit["skipped_minibatches"],
                 holdout_mse_norm=float(np.mean(fit["holdout_mse"])))
      row.update(score_sets(explorer.predict, state["model"], heldout))
      row["transitions"] = int(state["buffer"].size)
      bar.set_postfix_str(f"stage {stage}: free-space pos MSE {row['free_space_mse_pos']:.2e}")
      if stage <= config.rounds:
        row["nonfinite_costs"], row["collect_s"] = collect(
            config.round_steps, config.exploration == "random")
    row.update(buffer_size=int(state["buffer"].size), rejected=int(state["buffer"].rejected),
               diverged_total=int(jnp.sum(state["env"].diverged)))
    rows.append(row)
    ckpt.save(stage, state, {"rows": rows, "completed": stage + 1, "config": meta})
    if not primary:
      continue
    # After the checkpoint (a kill in between loses this stage's events, never duplicates them);
    # one closed writer per stage, as close() is what waits for tensorboardX's writer thread.
    events = SummaryWriter(str(out / "tensorboard"), filename_suffix=f".stage{stage}")
    for name, value in row.items():
      if name != "stage" and isinstance(value, (int, float)):
        events.add_scalar(f"explore/{name}", value, global_step=stage)
    events.close()
  bar.close()
  ckpt.close()

  data = buffer_lib.as_numpy(state["buffer"])
  if primary:
    _write_csv(out / "metrics.csv", rows)
    _save_npz(out / "transitions.npz", data)
    plot_learning_curves({config.exploration: rows}, out / "learning_curve.png")
    plot_visited(data, out / "visited.png")
  final = rows[-1]
  summary = {"exploration": config.exploration, "transitions": int(state["buffer"].size),
             "rejected_diverged": int(state["buffer"].rejected),
             "nonfinite_costs": int(sum(r.get("nonfinite_costs", 0) for r in rows)),
             "skipped_minibatches": int(sum(r.get("skipped_minibatches", 0) for r in rows)),
             **{k: v for k, v in final.items()
                if k.startswith(tuple(f"{name}_" for name in HELDOUT_SETS))},
             "wall_s": {phase: float(sum(r.get(phase, 0.0) for r in rows))
                        for phase in ("collect_s", "fit_s")}}
  if primary:
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
  with Checkpointer(out / MODEL_DIR, max_to_keep=1) as model_ckpt:
    if model_ckpt.latest_step() != total_stages - 1:  # else a resumed finished run: saved
      model_ckpt.save(total_stages - 1, state["model"], {"explore": meta["explore"],
                                                         "env": meta["env"]})
  if chosen_k and primary:
    _write_video(env, np.concatenate(chosen_k)[-50:], out / "robot0.mp4", config.seed)
  return summary


def _save_npz(path: pathlib.Path, arrays: dict) -> None:
  tmp = path.with_suffix(".tmp.npz")
  np.savez_compressed(tmp, **arrays)
  os.replace(tmp, path)  # never a half-written file under the final name


def _write_csv(path: pathlib.Path, rows: list[dict]) -> None:
  fields = list(dict.fromkeys(k for r in rows for k in r))
  with open(path, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)


def _write_video(env: ImpedanceEnv, stiffness: np.ndarray, path: pathlib.Path, seed: int) -> None:
  """Robot 0's last chosen stiffness sequence replayed from home under the excitation, simulated
  by the C engine whatever the run's backend (as the held-out sets: on a GPU an MJX replay would
  compile one more program, ~25 s, for 50 steps of one robot)."""
  from mpvic_jax import render  # pylint: disable=import-outside-toplevel
  if env.backend != "c":
    env = ImpedanceEnv(dataclasses.replace(env.config, num_envs=1, backend="c"))
  state = env.reset(jax.random.PRNGKey(seed + 1))
  render.write_mp4_or_warn(env.mj_model, render.record_qpos(env, state, stiffness), path)


def plot_learning_curves(runs: dict[str, list[dict]], path: pathlib.Path) -> None:
  """Held-out MSE (position, velocity) and NLL vs transitions, one line per run and set."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  fig, axes = plt.subplots(1, 3, figsize=(14, 4))
  for label, rows in runs.items():
    fits = [r for r in rows if isinstance(r.get("transitions"), (int, float))]  # stage 0: none
    x = [r["transitions"] for r in fits]
    for name, style in zip(HELDOUT_SETS, ("-o", "--s", ":^")):
      for ax, metric in zip(axes, ("mse_pos", "mse_vel", "nll")):
        ax.plot(x, [r[f"{name}_{metric}"] for r in fits], style, label=f"{label} / {name}")
  for ax, title in zip(axes, ("held-out MSE, position (m²)", "held-out MSE, velocity ((m/s)²)",
                              "held-out NLL (nats / transition)")):
    ax.set_title(title)
    ax.set_xlabel("transitions trained on")
    if "MSE" in title:
      ax.set_yscale("log")
    ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def plot_visited(data: dict, path: pathlib.Path) -> None:
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  fig, axes = plt.subplots(2, 2, figsize=(10, 7))
  labels = "xyz"
  for i in range(3):
    axes[0, 0].hist(100 * data["obs"][:, i], bins=50, alpha=0.5, label=labels[i])
    axes[0, 1].hist(data["obs"][:, 3 + i], bins=50, alpha=0.5, label=labels[i])
    axes[1, 0].hist(data["force"][:, i], bins=50, alpha=0.5, label=labels[i])
    axes[1, 1].hist(data["stiffness"][:, i], bins=50, alpha=0.5, label=labels[i])
  for ax, title in zip(axes.flat, ["TCP position rel. home (cm)", "TCP velocity (m/s)",
                                   "external force (N)", "stiffness K (N/m)"]):
    ax.set_title(title)
    ax.legend()
  fig.suptitle(f"visited by {len(data['obs'])} transitions")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def parse_args(argv):
  defaults = ExploreConfig.default_for(jax.default_backend())
  env_defaults = EnvConfig()
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.explore", description=__doc__.split("\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--num-envs", type=int, default=defaults.num_envs, help="parallel robots")
  p.add_argument("--initial-steps", type=int, default=defaults.initial_steps,
                 help="env steps of random-stiffness trials before the first fit")
  p.add_argument("--round-steps", type=int, default=defaults.round_steps,
                 help="env steps per exploration round")
  p.add_argument("--rounds", type=int, default=defaults.rounds, help="exploration rounds")
  p.add_argument("--exploration", default=defaults.exploration, choices=[*EXPLORATIONS, "both"],
                 help="curiosity: CEM maximising ensemble disagreement; random: uniform K")
  p.add_argument("--members", type=int, default=defaults.num_members, help="ensemble members")
  p.add_argument("--hidden", type=int, nargs="+", default=list(defaults.hidden_sizes),
                 help="hidden layer widths")
  p.add_argument("--max-epochs", type=int, default=defaults.max_epochs, help="per fit")
  p.add_argument("--batch-size", type=int, default=defaults.batch_size, help="training minibatch")
  p.add_argument("--cem-preset", default=defaults.cem_preset, choices=list(CEM_PRESETS),
                 help="CEM settings of the exploration planner (paper: simulation 200/40/0.1/10/5, "
                      "real robot 64/32/0.5/5/5)")
  p.add_argument("--apply", default=defaults.apply, choices=list(mpc.APPLY_MODES),
                 help="exploration applies the refined CEM mean or the best sampled sequence")
  p.add_argument("--position-bound", type=float, default=defaults.position_bound,
                 help="m: curiosity plans pay for predicted TCP positions beyond this from home "
                      "on any axis (default: none, the paper's cost)")
  p.add_argument("--planning-precision", default=defaults.planning_precision,
                 help=f"matmul precision of the curiosity planner, one of {PRECISIONS} (training "
                      f"stays full precision; bf16 is ~4x faster on recent GPUs)")
  p.add_argument("--heldout-envs", type=int, default=defaults.heldout_envs,
                 help="robots per held-out set")
  p.add_argument("--heldout-steps", type=int, default=defaults.heldout_steps,
                 help="env steps per held-out set")
  p.add_argument("--chunk-steps", type=int, default=defaults.chunk_steps,
                 help="env steps per jitted call (progress granularity)")
  p.add_argument("--seed", type=int, default=defaults.seed, help="the one seed of the run")
  p.add_argument("--backend", default=env_defaults.backend, choices=["auto", "mjx", "c"],
                 help="physics: auto = MuJoCo's C engine on a CPU-only JAX, MJX otherwise")
  p.add_argument("--stiffness-max", type=float, default=env_defaults.stiffness_max, help="N/m")
  p.add_argument("--rest-start", type=float, default=env_defaults.rest_start,
                 help="probability that an excited step is followed by a quiet one (no force, "
                      "target at home; see EnvConfig)")
  p.add_argument("--rest-stay", type=float, default=env_defaults.rest_stay,
                 help="probability that a quiet step is followed by another")
  p.add_argument("--devices", default="1",
                 help="devices to shard the robots over: a count or 'all' (JAX devices of this "
                      "host; num-envs must divide evenly)")
  p.add_argument("--distributed", action="store_true",
                 help="one process of a multi-host run (jax.distributed): set JAX_COORDINATOR_"
                      "ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID or run under SLURM / MPI; "
                      "--devices then counts every host's devices; process 0 writes the files")
  p.add_argument("--data-parallel-fit", action="store_true",
                 help="with --devices > 1: split each training minibatch over the devices "
                      "(gradients summed across them) instead of every device fitting all of it")
  p.add_argument("--out", default="runs/explore", help="run directory")
  p.add_argument("--resume", action="store_true",
                 help="continue the run in --out from its last complete stage")
  return p.parse_args(argv)


def _configs(args, exploration):
  config = ExploreConfig(num_envs=args.num_envs, initial_steps=args.initial_steps,
                         round_steps=args.round_steps, rounds=args.rounds, exploration=exploration,
                         num_members=args.members, hidden_sizes=tuple(args.hidden),
                         max_epochs=args.max_epochs, batch_size=args.batch_size, cem_preset=args.cem_preset,
                         apply=args.apply, position_bound=args.position_bound,
                         planning_precision=args.planning_precision, heldout_envs=args.heldout_envs, heldout_steps=args.heldout_steps,
                         chunk_steps=args.chunk_steps, seed=args.seed)
  env_config = EnvConfig(num_envs=args.num_envs, backend=args.backend,
                         stiffness_max=args.stiffness_max, rest_start=args.rest_start,
                         rest_stay=args.rest_stay)
  return config, env_config


def main(argv=None) -> int:
  args = sharding.parse_cli_args(parse_args, argv)
  enable_compilation_cache()
  explorations = list(EXPLORATIONS) if args.exploration == "both" else [args.exploration]
  try:
    configs = {name: _configs(args, name) for name in explorations}
    args.devices = sharding.parse_devices(args.devices)
    device_list = sharding.resolve_devices(args.devices, args.num_envs, "num_envs")
    if args.data_parallel_fit:  # checks that the minibatch splits over the devices
      ProbabilisticEnsemble(configs[explorations[0]][0].ensemble_config(), device_list)
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  root = pathlib.Path(args.out)
  outs = {name: (root / name if len(explorations) > 1 else root) for name in explorations}
  resumes = {}  # read before any process writes: the same answer on every host
  for name, out in outs.items():
    held = (out / "config.json").exists()
    resumes[name] = args.resume and held
    if held and not args.resume:
      print(f"error: --out {out} already holds a run; choose another directory or pass --resume",
            file=sys.stderr)
      return 2
    if args.resume and held:
      explore_config, env_config = configs[name]
      diff = changed_saved_settings(
          out / "config.json", {"explore": dataclasses.asdict(explore_config),
                                "env": dataclasses.asdict(env_config)},
          {"explore.planning_precision": "highest"})  # runs saved before the setting existed
      if diff:
        print(f"error: --resume with settings that differ from the run's config.json: "
              f"{diff}; pass the run's values (see config.json) as flags", file=sys.stderr)
        return 2
    try:
      require_writable_dir(out, "--out")
    except ValueError as err:
      print(f"error: {err}", file=sys.stderr)
      return 2
  sharding.barrier("explore: --out checked")  # before any process writes into it

  summaries, curves = {}, {}
  for name in explorations:
    config, env_config = configs[name]
    print(f"{name} exploration: {config.budget} transitions from {config.num_envs} robots on "
          f"{jax.default_backend()} into {outs[name]}")
    summaries[name] = run(config, env_config, outs[name],
                          resume=resumes[name], devices=args.devices,
                          data_parallel_fit=args.data_parallel_fit)
    if sharding.is_primary():
      with open(outs[name] / "metrics.csv") as f:
        curves[name] = [{k: _number(v) for k, v in r.items()} for r in csv.DictReader(f)]
      print(json.dumps(summaries[name]))
  if len(explorations) > 1 and sharding.is_primary():
    plot_learning_curves(curves, root / "comparison.png")
    (root / "comparison.json").write_text(json.dumps(summaries, indent=2))
  return 0


def _number(text: str):
  try:
    value = float(text)
  except ValueError:
    return text
  return int(value) if value.is_integer() and "." not in text else value


if __name__ == "__main__":
  sys.exit(main())
