"""``python -m mpvic_jax.explore``: collect model-learning data from N parallel Pandas.

This is the first stage of the paper's Algorithm 1 ("populate the dataset with a random
controller"): every robot runs the free-space excitation (random force in [-20, 20] N and target
within +-10 cm, new every step) under a uniformly random diagonal stiffness in [K_min, K_max].
The ensemble training and curiosity-driven CEM rounds that complete Algorithm 1 build on this
(issues 3-5). Everything runs as one jitted ``lax.scan`` per chunk of steps; Python only logs.

Run directory (``--out``): ``config.json``, ``transitions.npz`` (arrays of shape (M, ...) with
obs, stiffness, force, target, next_obs), ``metrics.csv`` (per chunk), ``summary.json``,
``visited.png`` (distributions of visited states, forces and stiffness) and ``robot0.mp4``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import pathlib
import sys
import time

import mpvic_jax  # noqa: F401  (XLA flags before JAX starts)

import jax
import numpy as np
from tqdm import tqdm

from mpvic_jax._checks import require_positive_int
from mpvic_jax.env import EnvConfig, ImpedanceEnv


@dataclasses.dataclass(frozen=True)
class CollectConfig:
  """What to collect. ``num_transitions`` is rounded up to whole env steps of all robots."""
  num_envs: int = 32
  num_transitions: int = 6400
  chunk_steps: int = 10
  seed: int = 0
  video_steps: int = 50

  def __post_init__(self):
    for name in ("num_envs", "num_transitions", "chunk_steps"):
      require_positive_int(name, getattr(self, name))
    if not isinstance(self.video_steps, int) or self.video_steps < 0:
      raise ValueError(f"video_steps={self.video_steps!r} must be an integer >= 0")
    if self.num_transitions < self.num_envs:
      raise ValueError(f"num_transitions={self.num_transitions} must be >= num_envs="
                       f"{self.num_envs} (one step of every robot)")

  @property
  def total_steps(self) -> int:
    return -(-self.num_transitions // self.num_envs)


def collect(env: ImpedanceEnv, cfg: CollectConfig, progress=None):
  """Runs the random-stiffness excitation; returns (transitions dict of (M, ...), metrics rows)."""
  ec = env.config
  chunk = min(cfg.chunk_steps, cfg.total_steps)

  @jax.jit
  def run_chunk(state, key):
    k = jax.random.uniform(key, (chunk, cfg.num_envs, 3), minval=ec.stiffness_min,
                           maxval=ec.stiffness_max)
    return env.rollout(state, k)

  key_reset, key_k = jax.random.split(jax.random.PRNGKey(cfg.seed))
  state = env.reset_batch(key_reset, cfg.num_envs)
  parts, rows = [], []
  done, start = 0, time.perf_counter()
  chunk_keys = jax.random.split(key_k, -(-cfg.total_steps // chunk))
  for chunk_key in chunk_keys:
    state, tr = run_chunk(state, chunk_key)
    tr = jax.tree.map(np.asarray, tr)
    parts.append(tr)
    done += chunk
    elapsed = time.perf_counter() - start
    rows.append(dict(env_steps=done, transitions=done * cfg.num_envs, wall_s=round(elapsed, 3),
                     transitions_per_s=round(done * cfg.num_envs / elapsed, 1),
                     invalid=int((~tr.valid).sum()), max_saturation=float(tr.saturation.max()),
                     diverged_total=int(np.asarray(state.diverged).sum()),
                     nonfinite_stiffness_total=int(np.asarray(state.nonfinite_stiffness).sum())))
    if progress is not None:
      progress(rows[-1])
  merged = {f: np.concatenate([getattr(p, f) for p in parts])[:cfg.total_steps]
            for f in parts[0]._fields}
  # (T, N, ...) -> (T * N, ...), keeping only valid transitions and the requested count.
  valid = merged.pop("valid").reshape(-1)
  flat = {f: v.reshape((-1,) + v.shape[2:])[valid] for f, v in merged.items()}
  flat = {f: v[:cfg.num_transitions] for f, v in flat.items()}
  return flat, rows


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
  defaults = CollectConfig()
  env_defaults = EnvConfig()
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.explore", description=__doc__.split("\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--num-envs", type=int, default=defaults.num_envs, help="parallel robots")
  p.add_argument("--num-transitions", type=int, default=defaults.num_transitions,
                 help="transitions to collect (10 Hz steps of all robots together)")
  p.add_argument("--chunk-steps", type=int, default=defaults.chunk_steps,
                 help="env steps per jitted call (progress granularity)")
  p.add_argument("--seed", type=int, default=defaults.seed)
  p.add_argument("--backend", default=env_defaults.backend, choices=["auto", "mjx", "c"])
  p.add_argument("--stiffness-max", type=float, default=env_defaults.stiffness_max, help="N/m")
  p.add_argument("--video-steps", type=int, default=defaults.video_steps,
                 help="env steps of robot 0 rendered to robot0.mp4 (0: no video)")
  p.add_argument("--out", default="runs/explore", help="run directory (must not hold a run)")
  return p.parse_args(argv)


def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  try:
    cfg = CollectConfig(num_envs=args.num_envs, num_transitions=args.num_transitions,
                        chunk_steps=args.chunk_steps, seed=args.seed, video_steps=args.video_steps)
    env_cfg = EnvConfig(num_envs=args.num_envs, backend=args.backend,
                        stiffness_max=args.stiffness_max)
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  out = pathlib.Path(args.out)
  if (out / "config.json").exists():
    print(f"error: --out {out} already holds a run; choose another directory", file=sys.stderr)
    return 2
  try:
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write_test"
    probe.write_text("")
    probe.unlink()
  except OSError as err:
    print(f"error: --out {out} is not writable: {err}", file=sys.stderr)
    return 2

  env = ImpedanceEnv(env_cfg)
  config = {"collect": dataclasses.asdict(cfg), "env": dataclasses.asdict(env_cfg),
            "resolved_backend": env.backend, "jax_backend": jax.default_backend(),
            "device": jax.devices()[0].device_kind}
  (out / "config.json").write_text(json.dumps(config, indent=2))
  print(f"collecting {cfg.num_transitions} transitions from {cfg.num_envs} robots "
        f"({env.backend} physics on {jax.default_backend()}) into {out}")

  bar = tqdm(total=cfg.total_steps * cfg.num_envs, unit="tr", desc="transitions")
  def progress(row):
    bar.n = row["transitions"]
    bar.set_postfix(invalid=row["invalid"], diverged=row["diverged_total"])
    bar.refresh()
  data, rows = collect(env, cfg, progress)
  bar.close()

  tmp = out / "transitions.tmp.npz"
  np.savez_compressed(tmp, **data)
  os.replace(tmp, out / "transitions.npz")  # never a half-written file under the final name
  with open(out / "metrics.csv", "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
  plot_visited(data, out / "visited.png")
  if cfg.video_steps:
    from mpvic_jax import render  # pylint: disable=import-outside-toplevel
    state = env.reset(jax.random.PRNGKey(cfg.seed + 1))
    stiffness = jax.random.uniform(jax.random.PRNGKey(cfg.seed + 2), (cfg.video_steps, 3),
                                   minval=env_cfg.stiffness_min, maxval=env_cfg.stiffness_max)
    render.write_mp4(env.mj_model, render.record_qpos(env, state, stiffness), out / "robot0.mp4")
  summary = {"transitions": int(len(data["obs"])), "wall_s": rows[-1]["wall_s"],
             "transitions_per_s": rows[-1]["transitions_per_s"],
             "diverged": rows[-1]["diverged_total"],
             "max_abs_deviation_m": float(np.abs(data["obs"][:, :3]).max()),
             "max_saturation": float(max(r["max_saturation"] for r in rows))}
  (out / "summary.json").write_text(json.dumps(summary, indent=2))
  print(json.dumps(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())
