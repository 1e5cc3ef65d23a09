"""Task e open loop: the robot prior's simulation against the stand-in robot (no gap), the same
constant stiffness and the task's target ramp, no planner. Prints, per stiffness, the hand's x,
the wrist force each reads and the drawer's opening over the pull, then one JSON line.

  python experiments/drawer_agreement.py --model runs/prior5 [--stiffness 300 800]

``--model``: a robot prior's run directory (its ``EnvConfig`` is the simulation's; no weights
are used). Both sides read the force on the hand: the simulation from the arm's constraint
torques (``controller.external_force_estimate``), the stand-in its contacts' force.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import tasks
from mpvic_jax.data import rundir
from mpvic_jax.franka import runtime, standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm, prior_home
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.tasks.rollout import run_stiffness


def simulate(task: tasks.TaskEnv, stiffness: float) -> dict[str, np.ndarray]:
  """One simulated episode at ``stiffness`` N/m on every axis: x, force (steps, 3), opening."""
  steps = task.config.steps
  _, out = jax.jit(run_stiffness, static_argnums=0)(
      task, jnp.full((steps, 1, 3), stiffness), jax.random.split(jax.random.PRNGKey(0), 1))
  out = {k: np.asarray(v)[:, 0] for k, v in out.items()}
  return {"x": out["obs"][:, 0], "opening": out["drawer_opening"],
          "force": np.stack([out[f"force_{a}"] for a in "xyz"], axis=-1)}


def on_standin(config: tasks.TaskConfig, stiffnesses, host: str) -> dict[float, dict]:
  """The same episodes on the stand-in (its drawer scene, no gap), one per stiffness."""
  dt, results = config.env.env_dt, {}
  reader = standin.SceneReader()
  with standin.running(host, standin.Scenario(), reader.address, scene="drawer") as robot:
    arm = FrankaArm(ArmConfig(address=host, home_joints=prior_home(config.env)),
                    scene_reader=reader)
    for k_value in stiffnesses:
      arm.go_home()
      robot.reset_scene()
      arm.wait_until(arm.time() + 0.1)
      with arm.impedance(np.full(3, k_value)) as session:
        arm.calibrate_force()
        tr, _ = runtime.run_loop(
            arm, session, lambda k, reading, value=k_value: np.full(3, value),
            lambda k: np.asarray(config.target_at(k * dt)),
            runtime.LoopConfig(rate=1.0 / dt, steps=config.steps),
            on_start=lambda t0: robot.episode(standin.Scenario(), t0, config.duration))
      results[k_value] = {"x": tr["next_obs"][:, 0], "force": tr["next_force"],
                          "opening": tr["measure"]}
  reader.close()
  return results


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--model", type=pathlib.Path, required=True, help="a robot prior's run dir")
  p.add_argument("--stiffness", type=float, nargs="+", default=[300.0, 800.0], help="N/m")
  p.add_argument("--window", type=float, nargs=2, default=[1.4, 2.6],
                 help="s, the rows printed (the pull)")
  p.add_argument("--host", default="127.0.0.73", help="the stand-in's loopback address")
  args = p.parse_args(argv)
  env_config = rundir.load_model(args.model)[2]["env_config"]
  if env_config.controller != "franky":
    raise SystemExit(f"--model {args.model}: a robot prior is needed (controller 'franky'), "
                     f"not {env_config.controller!r}")
  config = tasks.TaskConfig(task="e", env=env_config)
  task = tasks.make(config)
  sim = {k: simulate(task, k) for k in args.stiffness}
  robot = on_standin(config, args.stiffness, args.host)
  t = np.arange(1, config.steps + 1) * env_config.env_dt  # row i ends at (i + 1) dt
  rows, result = [], {}
  for k_value in args.stiffness:
    s, r = sim[k_value], robot[k_value]
    for i in np.flatnonzero((t >= args.window[0] - 1e-6) & (t <= args.window[1] + 1e-6)):
      rows.append({"K": k_value, "t": t[i], "sim_x": s["x"][i], "robot_x": r["x"][i],
                   "sim_fx": s["force"][i, 0], "robot_fx": r["force"][i, 0],
                   "sim_fz": s["force"][i, 2], "robot_fz": r["force"][i, 2],
                   "sim_open": s["opening"][i], "robot_open": r["opening"][i]})
    result[f"{k_value:g}"] = {
        "final_opening_m": [float(s["opening"][-1]), float(r["opening"][-1])],
        "peak_fx_n": [float(s["force"][:, 0].max()), float(r["force"][:, 0].max())]}
  print(f"task e, constant K, the target's ramp; simulation ({args.model}) | stand-in, no gap")
  print_table(rows, [("K", "K N/m", ".0f"), ("t", "t s", ".1f"), ("sim_x", "sim x m", ".3f"),
                     ("robot_x", "robot x m", ".3f"), ("sim_fx", "sim f_x N", ".1f"),
                     ("robot_fx", "robot f_x N", ".1f"), ("sim_fz", "sim f_z N", ".1f"),
                     ("robot_fz", "robot f_z N", ".1f"), ("sim_open", "sim open m", ".3f"),
                     ("robot_open", "robot open m", ".3f")])
  print(json.dumps({"model": str(args.model), "sim_vs_robot": result, "device": device_info()}))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
