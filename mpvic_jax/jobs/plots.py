"""The jobs' figures (PNG, matplotlib's Agg backend): learning curves and visited states of the
main job, Fig. 6-style task time series, and the comparison's bars."""

from __future__ import annotations

import pathlib

import numpy as np

from mpvic_jax.jobs.heldout import HELDOUT_SETS
from mpvic_jax.jobs.report import AXES, series


def _pyplot():
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  return plt


def plot_learning_curves(runs: dict[str, list[dict]], path: pathlib.Path) -> None:
  """Held-out MSE (position, velocity) and NLL vs transitions, one line per run and set."""
  plt = _pyplot()
  fig, axes = plt.subplots(1, 3, figsize=(14, 4))
  for label, rows in runs.items():
    fits = [r for r in rows if isinstance(r.get("transitions"), (int, float))]  # stage 0: none
    x = [r["transitions"] for r in fits]
    for name, style in zip(HELDOUT_SETS, ("-o", "--s", ":^")):
      if not fits or f"{name}_mse_pos" not in fits[0]:
        continue  # a set this run has not (a robot prior: no task c)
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
  plt = _pyplot()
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


def plot_variant(out: dict[str, np.ndarray], dt: float, title: str, path: pathlib.Path,
                 moving_target: bool = False) -> None:
  """Fig. 6 style: rows Δpos (cm), K (N/m), f_ext (N); columns x, y, z; mean ± std. Δpos is the
  deviation from the target, or with ``moving_target`` (tasks c, e) the TCP position relative to
  home with the target dashed."""
  plt = _pyplot()
  t = (np.arange(out["reward"].shape[0]) + 1) * dt
  rows = (("dpos", 100.0, "Δpos (cm)"), ("stiffness", 1.0, "K (N/m)"), ("force", 1.0, "f_ext (N)"))
  fig, axes = plt.subplots(3, 3, figsize=(11, 7), sharex=True)
  for r, (name, scale, label) in enumerate(rows):
    values = series(out, name) * scale
    if name == "dpos" and moving_target:
      values = out["obs"][..., :3] * scale
    for c, axis in enumerate(AXES):
      mean, std = values[..., c].mean(axis=1), values[..., c].std(axis=1)
      ax = axes[r, c]
      ax.plot(t, mean, lw=1.5)
      ax.fill_between(t, mean - std, mean + std, alpha=0.3)
      if name == "dpos" and moving_target:
        ax.plot(t, out["obs"][:, 0, 9 + c] * scale, "k--", lw=1, label="target")
      ax.grid(alpha=0.3)
      if r == 0:
        ax.set_title(axis)
      if c == 0:
        ax.set_ylabel(label)
      if r == 2:
        ax.set_xlabel("t (s)")
  fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def plot_returns(returns, methods, task_names, path: pathlib.Path) -> None:
  plt = _pyplot()
  fig, ax = plt.subplots(figsize=(6, 3.5))
  width = 0.25
  for i, method in enumerate(methods):
    means = [returns[(method, t)].mean() for t in task_names]
    stds = [returns[(method, t)].std() for t in task_names]
    ax.bar(np.arange(len(task_names)) + (i - 1) * width, means, width, yerr=stds, label=method)
  ax.set_xticks(range(len(task_names)), [f"task {t}" for t in task_names])
  ax.set_ylabel("episode return (−eq. 7 cost)")
  ax.set_title("trained on task a (SAC, PETS) vs one generalised model (MPVIC)")
  ax.legend()
  ax.grid(alpha=0.3, axis="y")
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def plot_latency(plan_ms, period_s: float, misses: int, path: pathlib.Path) -> None:
  """Histogram of the robot loop's plan latencies (ms) with the period (the deadline) marked."""
  plt = _pyplot()
  fig, ax = plt.subplots(figsize=(6, 3.5))
  ax.hist(np.asarray(plan_ms), bins=50)
  ax.axvline(1e3 * period_s, color="k", ls="--", label=f"deadline {1e3 * period_s:.0f} ms")
  ax.set_xlabel("plan latency (ms, wall clock)")
  ax.set_ylabel("plans")
  ax.set_title(f"{len(plan_ms)} plans, {misses} missed deadlines")
  ax.legend()
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
