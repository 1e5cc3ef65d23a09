"""What a task run reports: its summary numbers (returns, deviations, stiffness statistics, the
checks of the paper's claims) and its time series as CSV. ``out`` arguments are the runner's dict
of (steps, trials, ...) arrays (``tasks.run_mpvic``)."""

from __future__ import annotations

import csv
import pathlib

import numpy as np

from mpvic_jax import tasks

AXES = "xyz"
REST_FORCE = 0.5  # N: a step whose applied force is below this (norm) is at rest


def series(out: dict[str, np.ndarray], name: str) -> np.ndarray:
  """(steps, trials, 3) of ``dpos``, ``stiffness`` or ``force``."""
  return np.stack([out[f"{name}_{a}"] for a in AXES], axis=-1)


def summarise(out: dict[str, np.ndarray], task_config: tasks.TaskConfig) -> dict:
  """Returns, success measures and the numbers behind the paper's claims for one variant."""
  returns = out["reward"].sum(axis=0)
  dpos, stiffness, force = series(out, "dpos"), series(out, "stiffness"), series(out, "force")
  free = [i for i, v in enumerate(task_config.fixed_stiffness or (None,) * 3) if v is None]
  dt = task_config.env.env_dt
  # Row i holds the stiffness applied during step i and the force of step i + 1; pair each K
  # with the force it acted against (the previous row's).
  applied_force = np.concatenate([np.zeros_like(force[:1]), force[:-1]])
  resting = np.arange(len(dpos)) * dt < task_config.quiet_s - 1e-6
  still = np.linalg.norm(applied_force, axis=-1) < REST_FORCE  # (steps, trials)
  summary = {
      "trials": int(returns.size), "steps": int(len(dpos)),
      "return_mean": float(returns.mean()), "return_std": float(returns.std()),
      "deviation_mean_m": float(np.linalg.norm(dpos, axis=-1).mean()),
      "deviation_max_m": float(np.linalg.norm(dpos, axis=-1).max()),
      # K statistics over the axes the controller chooses (task c holds K_z).
      "stiffness_at_rest_mean": (float(stiffness[resting][..., free].mean()) if resting.any()
                                 else None),
      "stiffness_under_force_mean": float(stiffness[~resting][..., free].mean()),
      # Over every rest window (before, between and after pushes), not only the opening one.
      "stiffness_at_rest_all_mean": (float(stiffness[still][..., free].mean()) if still.any()
                                     else None),
      "corr_stiffness_abs_force": _corr(stiffness[~resting][..., free],
                                        np.abs(applied_force[~resting][..., free])),
      "corr_stiffness_abs_deviation": _corr(stiffness[1:, :, free], np.abs(dpos[:-1, :, free])),
      "diverged": int(out["diverged"].sum()),
      "nonfinite_costs": int(out["nonfinite_costs"].sum()),
  }
  if summary["stiffness_at_rest_mean"] is not None:
    summary["check_compliant_at_rest"] = bool(
        summary["stiffness_at_rest_mean"] < summary["stiffness_under_force_mean"])
  summary["check_stiffness_rises_with_force"] = bool(summary["corr_stiffness_abs_force"] > 0)
  if task_config.spec.dropped_bodies:  # K_z around each drop, where the arm ends up
    t = np.arange(1, len(dpos) + 1) * dt  # row i ends at t = (i + 1) dt
    drops = task_config.drop_interval * np.arange(1, len(task_config.spec.dropped_bodies) + 1)
    drops = drops[drops < t[-1]]
    before = [stiffness[(t > d - 0.5) & (t <= d), :, 2].mean() for d in drops]
    after = [stiffness[(t > d) & (t <= d + 1.0), :, 2].max(axis=0).mean() for d in drops]
    summary["stiffness_z_before_drops"] = [float(v) for v in before]
    summary["stiffness_z_peak_after_drops"] = [float(v) for v in after]
    summary["final_deviation_m"] = float(np.linalg.norm(dpos[-5:], axis=-1).mean())
    summary["check_stiffness_z_rises_at_each_drop"] = bool(all(a > b for a, b in
                                                               zip(after, before)))
  if task_config.spec.push_axes:
    summary.update(_push_summary(out, task_config, stiffness))
  return summary


def variant_checks(variants: dict[str, dict]) -> dict:
  """The claims that compare variants of one task (``summarise``'s dicts by name): with a_high
  and a_low, that α_R = 0.1 deviates more than 0.01."""
  if "a_high" in variants and "a_low" in variants:
    return {"check_high_compliance_deviates_more": bool(
        variants["a_high"]["deviation_mean_m"] > variants["a_low"]["deviation_mean_m"])}
  return {}


def _push_summary(out: dict[str, np.ndarray], task_config: tasks.TaskConfig,
                  stiffness: np.ndarray) -> dict:
  """Tasks that move an object (c, e): the success measure at the end, and K along the push axes
  while the target moves (the first half of the path, where static friction must be overcome) vs
  after it arrived (the last second)."""
  dt, c = task_config.env.env_dt, task_config
  t = np.arange(stiffness.shape[0]) * dt  # row i applies its K from t = i dt
  push = stiffness[..., list(c.spec.push_axes)]  # (steps, trials, axes)
  early = (t >= c.rest_s - 1e-6) & (t < c.rest_s + max(c.target_ramp_s, dt) / 2)
  final = t >= t[-1] - 1.0 + 1e-6
  k_max = c.env.stiffness_max
  result = {"stiffness_push_early_mean": float(push[early].mean()),
            "stiffness_push_peak_mean": float(push[early].max(axis=0).mean()),
            "stiffness_push_final_mean": float(push[final].mean()),
            "stiffness_bound": k_max}
  result["check_stiffness_falls_near_target"] = bool(
      result["stiffness_push_final_mean"] < result["stiffness_push_peak_mean"])
  if "object_error" in out:
    error = out["object_error"][-1]  # (trials,) m
    result.update(object_error_mean_m=float(error.mean()), object_error_std_m=float(error.std()),
                  object_error_max_m=float(error.max()),
                  check_object_within_1cm=bool(error.mean() < 0.01))
  if "drawer_opening" in out:
    opening = out["drawer_opening"][-1]
    result.update(drawer_opening_mean_m=float(opening.mean()),
                  drawer_opening_std_m=float(opening.std()),
                  check_drawer_opens_15cm=bool(np.all(np.abs(opening - 0.15) <= 0.01)))
  return result


def _corr(a: np.ndarray, b: np.ndarray) -> float:
  a, b = a.reshape(-1), b.reshape(-1)
  if a.std() == 0 or b.std() == 0:
    return 0.0
  return float(np.corrcoef(a, b)[0, 1])


def write_csv(out: dict[str, np.ndarray], dt: float, path: pathlib.Path) -> None:
  columns = [f"{n}_{a}" for n in ("dpos", "stiffness", "force") for a in AXES] + ["reward"]
  columns += [c for c in ("object_error", "drawer_opening") if c in out]
  steps, trials = out["reward"].shape
  with open(path, "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(["trial", "t", *columns])
    for trial in range(trials):
      for i in range(steps):
        writer.writerow([trial, f"{(i + 1) * dt:.3f}",
                         *(f"{float(out[c][i, trial]):.6g}" for c in columns)])
