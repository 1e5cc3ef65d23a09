"""The main job: learn the generalised impedance model (the paper's Algorithm 1).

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
``learning_curve.png``, ``visited.png``, ``summary.json`` and ``robot0.mp4``. ``--exploration both``
runs curiosity and random on the same budget and seed into ``OUT/curiosity`` and ``OUT/random`` and
plots both curves in ``OUT/comparison.png``. ``--resume`` continues a killed run from its last
complete round. ``--devices N|all`` shards the robots over JAX devices (``sharding``),
``--data-parallel-fit`` splits each training minibatch over them too, and ``--distributed`` makes
this one process of a multi-host run.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from mpvic_jax import platform, sharding
from mpvic_jax._checks import (
  as_config,
  require_float,
  require_nonnegative_int,
  require_positive_int,
)
from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.data import rundir
from mpvic_jax.data.checkpoint import Checkpointer
from mpvic_jax.jobs import plots
from mpvic_jax.jobs.heldout import HELDOUT_SETS, heldout_sets, score_sets, set_names
from mpvic_jax.model import fused_mlp
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.model.layers import check_precision
from mpvic_jax.planning import mpc
from mpvic_jax.planning.presets import CURIOSITY_PLANNER, PlannerSettings, require_curiosity
from mpvic_jax.sim.env import EnvConfig, ImpedanceEnv

EXPLORATIONS = ("curiosity", "random")
# The main job's model on the CPU default: a run of a few minutes on 2 cores (the accelerator
# default is the paper's 5 x 3 x 256, ``ExploreConfig.default_for``).
EXPLORE_MODEL = EnsembleConfig(hidden_sizes=(128, 128, 128), max_epochs=40)


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
  """What the job runs (validated on construction). Budget: num_envs x (initial_steps + rounds x
  round_steps) transitions (env steps of all robots).

  Attributes:
    env: the robots' ``EnvConfig`` (its ``num_envs``: parallel robots, ``num_envs`` here).
    model: the PE model's ``EnsembleConfig`` (``EXPLORE_MODEL``; its ``batch_size`` must fit the
      first fit's training part; ``input_dim`` 18, K_prev as an input, with controller
      'franky').
    initial_steps: env steps of random trials before the first fit.
    round_steps: env steps per exploration round.
    rounds: exploration rounds.
    exploration: 'curiosity' (CEM on the epistemic cost) or 'random' (uniform K).
    planner: the exploration planner (``presets.CURIOSITY_PLANNER``; the accelerator default
      plans with the simulation preset).
    position_bound: m, or None (the paper's cost): curiosity plans pay for predicted TCP
      positions more than this from home on any axis (``mpc.ExplorationCostParams``), which
      keeps robots out of the far, fast states where they leave their joint limits and their
      transitions are lost.
    planning_precision: matmul precision of the curiosity planner's model evaluations
      (``layers.PRECISIONS``); fitting and held-out scoring stay at full precision. On GPUs
      'bf16' and 'bf16-fused' (the model's forward pass as one Pallas kernel, ``fused_mlp``;
      hidden widths powers of two in [16, 256]) plan faster at the same held-out errors, so
      'bf16-fused' is the accelerator default; the CPU default stays 'highest'
      (docs/journal/speed.md, "bf16 hidden activations", "bf16 planning on the CPU").
    heldout_envs, heldout_steps: size of each held-out set (robots x steps).
    chunk_steps: env steps per jitted exploration call (progress granularity).
    seed: the one seed every random choice flows from.
    keep_checkpoints: checkpoints kept.
  """
  env: EnvConfig = EnvConfig(num_envs=32)
  model: EnsembleConfig = EXPLORE_MODEL
  initial_steps: int = 50
  round_steps: int = 50
  rounds: int = 3
  exploration: str = "curiosity"
  planner: PlannerSettings = CURIOSITY_PLANNER
  position_bound: float | None = None
  planning_precision: str = "highest"
  heldout_envs: int = 16
  heldout_steps: int = 50
  chunk_steps: int = 10
  seed: int = 0
  keep_checkpoints: int = 3

  def __post_init__(self):
    object.__setattr__(self, "env", as_config("env", self.env, EnvConfig))
    object.__setattr__(self, "model", as_config("model", self.model, EnsembleConfig))
    for name in ("initial_steps", "round_steps", "heldout_envs", "heldout_steps", "chunk_steps",
                 "keep_checkpoints"):
      require_positive_int(name, getattr(self, name))
    require_nonnegative_int("rounds", self.rounds)
    require_nonnegative_int("seed", self.seed)
    if self.exploration not in EXPLORATIONS:
      raise ValueError(f"exploration={self.exploration!r} must be one of {EXPLORATIONS}")
    object.__setattr__(self, "planner", require_curiosity("planner", self.planner))
    check_precision(self.planning_precision, "planning_precision")
    if self.planning_precision == "bf16-fused":
      try:
        fused_mlp.check_hidden_sizes(self.model.hidden_sizes)
      except ValueError as err:
        raise ValueError(f"{err} (planning_precision='bf16-fused'; 'bf16' plans any "
                         f"width)") from None
    if self.position_bound is not None:
      require_float("position_bound", self.position_bound, 0.0, low_open=True)
    for name in ("initial_steps", "round_steps"):
      if getattr(self, name) % self.chunk_steps:
        raise ValueError(f"{name}={getattr(self, name)} must be a multiple of chunk_steps="
                         f"{self.chunk_steps}")
    if self.model.takes_prev_stiffness and self.env.controller != "franky":
      raise ValueError(f"model.input_dim={self.model.input_dim} (K_prev, the stiffness of the "
                       f"step before, as an input) needs controller='franky', whose gains filter "
                       f"makes the step depend on it; controller={self.env.controller!r} filters "
                       f"nothing (input_dim 15)")
    first = self.num_envs * self.initial_steps
    if first - self.model.holdout_size(first) < self.model.batch_size:
      raise ValueError(f"batch_size={self.model.batch_size} must be <= the training part of the "
                       f"first fit's num_envs x initial_steps = {first} transitions (90%)")

  @classmethod
  def default_for(cls, platform: str) -> "ExploreConfig":
    """CPU: a run of a few minutes on 2 cores. Accelerators: the paper's scale (100 000
    transitions, 5 x 3 x 256 model, simulation CEM preset) spread over 4 096 robots, planned
    in bf16 with the fused forward kernel."""
    if platform == "cpu":
      return cls()
    return cls(env=EnvConfig(num_envs=4096), initial_steps=5, round_steps=5, rounds=4,
               chunk_steps=5,
               planner=dataclasses.replace(CURIOSITY_PLANNER, cem_preset="simulation"),
               planning_precision="bf16-fused",
               model=dataclasses.replace(EXPLORE_MODEL, hidden_sizes=(256, 256, 256),
                                         max_epochs=100),
               heldout_envs=256, heldout_steps=20)

  @property
  def num_envs(self) -> int:
    """Parallel robots (the env's)."""
    return self.env.num_envs

  @property
  def budget(self) -> int:
    return self.num_envs * (self.initial_steps + self.rounds * self.round_steps)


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

  def __init__(self, config: ExploreConfig, fit_devices: list | None = None,
               devices: list | None = None):
    self.config, self.env = config, ImpedanceEnv(config.env)
    self.ensemble = ProbabilisticEnsemble(config.model, batch_devices=fit_devices)
    self.devices = list(devices) if devices is not None and len(devices) > 1 else None
    self.planning_precision = config.planning_precision
    planning_model = self.ensemble  # the same parameters, evaluated at planning_precision
    if self.planning_precision != self.ensemble.config.matmul_precision:
      planning_model = ProbabilisticEnsemble(dataclasses.replace(
          self.ensemble.config, matmul_precision=self.planning_precision))
    self.planner = mpc.MPVICPlanner(
        planning_model, mpc.exploration_cost,
        config.planner.planner_config(config.env))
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
      last = (jax.vmap(self.env.previous_stiffness)(env_state, plan_state.mean[:, 0])
              if self.planner.takes_prev else None)
      stiffness, plan_state, info = self.planner.plan_batch(
          model_state, plan_state, env_state.obs, env_state.force, env_state.target, cost_params, k,
          devices=self.devices, last_stiffness=last)
      env_state, tr = self.env.step_batch(env_state, stiffness)
      return (env_state, plan_state, buffer_lib.append(buf, tr)), (
          jnp.sum(info.nonfinite_costs), tr.stiffness)

    (env_state, plan_state, buf), (nonfinite, stiffness) = jax.lax.scan(
        step, (env_state, plan_state, buf), jax.random.split(key, self.config.chunk_steps))
    return env_state, plan_state, buf, {"nonfinite_costs": jnp.sum(nonfinite),
                                        "stiffness": stiffness}


# ------------------------------------------------------------------------------------------------
# The job
# ------------------------------------------------------------------------------------------------
def check_out(out: pathlib.Path, config: ExploreConfig, resume: bool) -> bool:
  """``rundir.check_out`` of the main job's settings: whether the run in ``out`` is resumed."""
  return rundir.check_out(out, "explore", {"explore": dataclasses.asdict(config)}, resume)


@flax.struct.dataclass
class ExploreState:
  """Everything a run carries from stage to stage (checkpointed after each one).

  Attributes:
    model: the ensemble's ``EnsembleState``.
    buffer: every kept transition (``TransitionBuffer`` of the run's budget).
    env: the robots' ``EnvState`` (leading axis: num_envs).
    plan: the exploration planner's warm starts (``PlanState``, leading axis: num_envs).
    key: the PRNG key the next chunk splits.
  """
  model: Any
  buffer: buffer_lib.TransitionBuffer
  env: Any
  plan: Any
  key: jax.Array

  def as_dict(self) -> dict:
    """The fields as a dict (the checkpoints' layout)."""
    return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

  def sharded(self, devices: list) -> "ExploreState":
    """On ``devices``: the env and planner states split along their robot axis, the rest
    (model, buffer, key) replicated (``sharding``)."""
    return self.replace(env=sharding.split_batch(self.env, devices),
                        plan=sharding.split_batch(self.plan, devices),
                        **{name: sharding.replicate(getattr(self, name), devices)
                           for name in ("model", "buffer", "key")})


def initial_state(explorer: Explorer) -> ExploreState:
  """The run's start: a fresh model, an empty buffer, the robots at home, cold planners; all
  from ``config.seed``."""
  config, env = explorer.config, explorer.env
  start = config.planner.start_stiffness
  key_env, key_model, key_loop = jax.random.split(jax.random.PRNGKey(config.seed), 3)
  return ExploreState(
      model=explorer.ensemble.init(key_model), buffer=buffer_lib.create(
          config.budget, prev_stiffness=config.model.takes_prev_stiffness),
      env=env.reset_batch(key_env, config.num_envs),
      plan=jax.tree.map(lambda a: jnp.broadcast_to(a, (config.num_envs, *a.shape)),
                        explorer.planner.init(None if start is None else jnp.full(3, start))),
      key=key_loop)


def collect(explorer: Explorer, state: ExploreState, steps: int, random_mode: bool,
            on_chunk=lambda state, stiffness: None) -> tuple[ExploreState, dict]:
  """``steps`` env steps of every robot (random or curious K), in jitted chunks; after each
  ``on_chunk(state, robot 0's stiffness (chunk, 3))``. Returns (state, {nonfinite_costs,
  collect_s})."""
  nonfinite, start = 0, time.perf_counter()
  for _ in range(steps // explorer.config.chunk_steps):
    key, sub = jax.random.split(state.key)
    if random_mode:
      env_state, buf, info = explorer.random_chunk(state.env, state.buffer, sub)
      state = state.replace(env=env_state, buffer=buf, key=key)
    else:
      env_state, plan, buf, info = explorer.curious_chunk(state.model, state.env, state.plan,
                                                          state.buffer, sub)
      state = state.replace(env=env_state, plan=plan, buffer=buf, key=key)
    nonfinite += int(info["nonfinite_costs"])
    on_chunk(state, sharding.to_host(info["stiffness"][:, 0]))
  return state, {"nonfinite_costs": nonfinite, "collect_s": time.perf_counter() - start}


def fit_and_score(explorer: Explorer, state: ExploreState, stage: int,
                  heldout: dict) -> tuple[ExploreState, dict]:
  """Stage ``stage``'s fit on the whole buffer (warm start, holdout early stop) and the model's
  held-out scores. Returns (state, the stage's row entries)."""
  start = time.perf_counter()
  fit_key = jax.random.fold_in(state.key, stage)
  model, fit = explorer.ensemble.fit(state.model, buffer_lib.to_dataset(state.buffer), fit_key,
                                     capacity=explorer.config.budget)
  row = {"fit_s": time.perf_counter() - start, "epochs": fit["epochs"],
         "skipped_minibatches": fit["skipped_minibatches"],
         "holdout_mse_norm": float(np.mean(fit["holdout_mse"]))}
  row.update(score_sets(explorer.predict, model, heldout))
  row["transitions"] = int(state.buffer.size)
  return state.replace(model=model), row


def summarise(config: ExploreConfig, state: ExploreState, rows: list[dict]) -> dict:
  """The run's summary: transitions kept and lost, fault counts, the last held-out scores and
  the wall time of collection and fitting."""
  return {"exploration": config.exploration, "transitions": int(state.buffer.size),
          "rejected_diverged": int(state.buffer.rejected),
          "nonfinite_costs": int(sum(r.get("nonfinite_costs", 0) for r in rows)),
          "skipped_minibatches": int(sum(r.get("skipped_minibatches", 0) for r in rows)),
          **{k: v for k, v in rows[-1].items()
             if k.startswith(tuple(f"{name}_" for name in HELDOUT_SETS))},
          "wall_s": {phase: float(sum(r.get(phase, 0.0) for r in rows))
                     for phase in ("collect_s", "fit_s")}}


def run(config: ExploreConfig, out: pathlib.Path, resume: bool,
        progress_bar: bool = True, explorer: Explorer | None = None, devices: int = 1,
        data_parallel_fit: bool = False) -> dict:
  """Runs (or resumes) one exploration run into ``out``; returns the summary dict.

  Stage 0 collects random trials; stages 1..rounds fit, score and explore; the last stage fits
  and scores. ``explorer``: reuse one built for the same configs and devices (its compiled
  functions are kept). ``devices``: shard the robots over this many devices (0 = all); a run may
  be resumed on another device count. ``data_parallel_fit``: with several devices, split each
  training minibatch over them instead of every device fitting all of it (same numbers up to
  float rounding; ignored where ``explorer`` is given: build it with ``fit_devices``).
  """
  device_list = sharding.resolve_devices(devices, config.num_envs, "num_envs")
  explorer = explorer or Explorer(config, fit_devices=device_list if data_parallel_fit else None,
                                  devices=device_list)
  meta = {"explore": dataclasses.asdict(config),
          "resolved_backend": explorer.env.backend, "jax_backend": platform.backend(),
          "device": jax.devices()[0].device_kind,
          "run": {"devices": len(device_list), "data_parallel_fit": bool(data_parallel_fit),
                  "planning_precision": explorer.planning_precision}}  # the one planned at
  primary = sharding.is_primary()  # the one process that writes files (several hosts)
  if not resume and primary:
    rundir.write_settings(out / rundir.CONFIG_FILE, meta)

  heldout_path = out / "heldout.npz"
  if heldout_path.exists():
    heldout = rundir.load_npz_sets(heldout_path, set_names(config.env))
  else:
    heldout = heldout_sets(config)
    if primary:
      rundir.save_npz_sets(heldout_path, heldout)

  state, rows, completed = initial_state(explorer), [], 0
  ckpt = Checkpointer(out / "checkpoints", max_to_keep=config.keep_checkpoints)
  if resume and ckpt.latest_step() is not None:
    restored, saved = ckpt.restore(state.as_dict())
    state, rows, completed = ExploreState(**restored), saved["rows"], saved["completed"]
    print(f"resuming {out} after stage {completed} ({int(state.buffer.size)} transitions)")
  state = state.sharded(device_list)

  total_stages = config.rounds + 2  # random trials, rounds, final fit
  bar = tqdm(total=config.budget, unit="tr", desc=config.exploration,
             disable=not (progress_bar and primary),
             initial=int(state.buffer.added) + int(state.buffer.rejected))
  chosen_k = []  # robot 0's stiffness, for the video

  def on_chunk(state, stiffness):
    chosen_k.append(stiffness)
    bar.n = int(state.buffer.added) + int(state.buffer.rejected)
    bar.refresh()

  for stage in range(completed, total_stages):
    row = {"stage": stage}
    if stage == 0:
      state, collected = collect(explorer, state, config.initial_steps, True, on_chunk)
      row.update(collected)
    else:
      bar.set_postfix_str(f"stage {stage}/{total_stages - 1}: training")
      state, fitted = fit_and_score(explorer, state, stage, heldout)
      row.update(fitted)
      bar.set_postfix_str(f"stage {stage}: free-space pos MSE {row['free_space_mse_pos']:.2e}")
      if stage <= config.rounds:
        state, collected = collect(explorer, state, config.round_steps,
                                   config.exploration == "random", on_chunk)
        row.update(collected)
    row.update(buffer_size=int(state.buffer.size), rejected=int(state.buffer.rejected),
               diverged_total=int(jnp.sum(state.env.diverged)))
    rows.append(row)
    ckpt.save(stage, state.as_dict(), {"rows": rows, "completed": stage + 1, "config": meta})
    if primary:  # after the checkpoint: a kill in between loses this stage's events, never
      rundir.write_events(out, "explore", stage, row)  # duplicates them
  bar.close()
  ckpt.close()

  data = buffer_lib.as_numpy(state.buffer)
  summary = summarise(config, state, rows)
  if primary:
    rundir.write_csv(out / "metrics.csv", rows)
    rundir.save_npz(out / "transitions.npz", data)
    plots.plot_learning_curves({config.exploration: rows}, out / "learning_curve.png")
    plots.plot_visited(data, out / "visited.png")
    rundir.write_json(out / "summary.json", summary)
  rundir.save_model(out, total_stages - 1, state.model, {"explore": meta["explore"]})
  if chosen_k and primary:
    _write_video(explorer.env, np.concatenate(chosen_k)[-50:], out / "robot0.mp4", config.seed)
  return summary


def _write_video(env: ImpedanceEnv, stiffness: np.ndarray, path: pathlib.Path, seed: int) -> None:
  """Robot 0's last chosen stiffness sequence replayed from home under the excitation, simulated
  by the C engine whatever the run's backend (as the held-out sets: on a GPU an MJX replay would
  compile one more program for 50 steps of one robot)."""
  from mpvic_jax.sim import render  # pylint: disable=import-outside-toplevel
  if env.backend != "c":
    env = ImpedanceEnv(env.config.with_backend("c", num_envs=1))
  state = env.reset(jax.random.PRNGKey(seed + 1))
  render.write_mp4_or_warn(env.mj_model, render.record_qpos(env, state, stiffness), path)
