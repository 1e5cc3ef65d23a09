"""Open-loop agreement of the simulation with a robot: the same start, the same stiffness
schedule and the same push, then the next state of each.

``collect`` drives the connected arm (the stand-in) through ``steps`` steps of ``1 / rate`` s
under uniformly random stiffness and the stand-in's random excitation (``finetune.excitation``,
the fine-tuning's), recording at each step's start the robot state (joints, velocities, the last
torque command, the TCP), the stiffness applied and the robot time it reached the tracker.
``simulate`` starts the simulation's robots from those joint states, with franky's tracker state
rebuilt from the recorded schedule (``tracker_states``: its filtered gains at each step's start),
and steps each once with the same stiffness, target and force; ``agreement`` scores the two next
states against each other (MSE of the position and velocity change over the step, m² and
(m/s)², as ``jobs.heldout.score`` scores a model).

Both TCP velocities are J(q) dq of the simulation's arm model at the recorded joints, so the
comparison sees the motion, not two kinematics.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax.franka import standin
from mpvic_jax.franka.arm import FrankaArm, ImpedanceSession
from mpvic_jax.jobs import finetune
from mpvic_jax.sim import franky_law, robot
from mpvic_jax.sim.env import EnvConfig, ImpedanceEnv
from mpvic_jax.sim.env_config import TICK, robot_prior

# s: the stand-in changes an episode's force ``standin.FORCE_LEAD`` before each step (so a loop's
# UDP force reading, a tick older than the robot state, records the new one); here the readings
# are the robot state itself, so the episode is moved by that and a tick, and each step's force
# acts over exactly that step in both the stand-in and the simulation.
ALIGN = standin.FORCE_LEAD + TICK


def collect(arm: FrankaArm, session: ImpedanceSession, standin_robot: standin.Standin,
            steps: int, rate: float, seed: int, force_range: float,
            stiffness_range: tuple[float, float]) -> dict[str, np.ndarray]:
  """Runs the schedule on the arm (see the module doc). Returns (steps + 1, ...) arrays of the
  state at each step boundary (``time`` s, ``q``, ``dq`` (7,), ``tau`` (7,) N m the last
  command, ``tcp`` (3,) m world) and (steps, ...) arrays of each step's ``stiffness`` (3,) N/m
  applied, ``applied_at`` s of robot time, ``force`` (3,) N; plus ``home`` (3,) m, the target,
  and ``start_stiffness`` (3,) the session's stiffness before step 0."""
  period = 1.0 / rate
  rng = np.random.default_rng(seed)
  scenario = finetune.excitation(rate, seed, force_range)
  keys = ("time", "q", "dq", "tau", "tcp")
  rec = {k: [] for k in keys + ("stiffness", "applied_at", "force")}
  start_stiffness = session.stiffness.copy()
  start = arm.time() + 0.02
  standin_robot.episode(scenario, start + ALIGN, steps * period)
  for k in range(steps + 1):
    arm.wait_until(start + k * period)
    state = arm.robot.state
    rec["time"].append(float(state.time.to_sec()))
    rec["q"].append(np.asarray(state.q, float))
    rec["dq"].append(np.asarray(state.dq, float))
    rec["tau"].append(np.asarray(state.tau_J_d, float))
    rec["tcp"].append(np.asarray(state.O_T_EE.translation, float).reshape(3))
    if k == steps:
      break
    wanted = rng.uniform(*stiffness_range, 3)
    rec["stiffness"].append(session.apply(wanted, np.zeros(3)))
    rec["applied_at"].append(arm.time())
    rec["force"].append(scenario.force_at(k * period + 0.5 * period))
  out = {k: np.stack(v) if np.ndim(v[0]) else np.asarray(v) for k, v in rec.items()}
  out["home"], out["start_stiffness"] = arm.home.copy(), start_stiffness
  return out


def tracker_states(record: dict, params: franky_law.FrankyParams) -> dict[str, np.ndarray]:
  """franky's filtered stiffness and damping (steps, 6) at each step's start, rebuilt tick by
  tick from the recorded schedule (the session settled at ``start_stiffness`` before step 0)."""
  rot = float(params.rotational_stiffness)
  alpha = 1.0 - np.exp(-TICK / float(params.gains_time_constant))
  goal = np.concatenate([record["start_stiffness"], [rot] * 3])
  k, d = goal.copy(), 2.0 * np.sqrt(goal)
  ticks = np.rint(np.asarray(record["time"]) / TICK).astype(int)
  applied = np.rint(np.asarray(record["applied_at"]) / TICK).astype(int)
  out_k, out_d, step, t = [], [], 0, ticks[0]
  for i in range(len(record["stiffness"])):
    while t < ticks[i]:  # ticks up to step i's start
      if step < len(applied) and t >= applied[step]:
        goal = np.concatenate([record["stiffness"][step], [rot] * 3])
        step += 1
      k = k + alpha * (goal - k)
      k = np.where(np.abs(k - goal) <= franky_law.SNAP, goal, k)
      d = d + alpha * (2.0 * np.sqrt(np.maximum(k, 0.0)) - d)
      t += 1
    out_k.append(k.copy())
    out_d.append(d.copy())
  return {"stiffness": np.stack(out_k), "damping": np.stack(out_d)}


def robot_config(env_dt: float, latency: float = 0.0, **overrides) -> EnvConfig:
  """The robot prior's simulation (``env_config.robot_prior('fr3')``) at ``env_dt`` s with the
  stiffness reaching the tracker ``latency`` s into a step, and no excitation of its own (the
  caller sets each step's force and target); ``overrides``: more ``EnvConfig`` fields."""
  prior = robot_prior("fr3")
  settings = {**prior, "env_dt": env_dt,
              "excitation": dataclasses.replace(prior["excitation"], enabled=False),
              "tracker": dataclasses.replace(prior["tracker"], stiffness_latency=latency)}
  return EnvConfig(**{**settings, **overrides})


def latency_ticks(record: dict) -> np.ndarray:
  """(steps,) robot ticks from each step's start to its stiffness reaching the tracker."""
  return np.rint((np.asarray(record["applied_at"]) - np.asarray(record["time"][:-1])) / TICK)


def simulate(env: ImpedanceEnv, record: dict) -> dict[str, np.ndarray]:
  """Each recorded step simulated once from its recorded start (see the module doc). Returns
  (steps, 3) ``position`` and ``velocity`` changes over the step, m and m/s, the simulation's."""
  steps = len(record["stiffness"])
  tracker = tracker_states(record, env.franky_params)
  previous = np.concatenate([record["start_stiffness"][None], record["stiffness"][:-1]])
  home_world = jnp.asarray(record["home"], jnp.float32)
  laws = franky_law.FrankyState(
      stiffness=jnp.asarray(tracker["stiffness"], jnp.float32),
      damping=jnp.asarray(tracker["damping"], jnp.float32),
      torque=jnp.asarray(record["tau"][:-1], jnp.float32),
      set_stiffness=jnp.asarray(previous, jnp.float32),
      set_target=jnp.broadcast_to(home_world, (steps, 3)))
  if env.config.controller != "franky":
    laws = None  # the VIC keeps no state between steps
  nq = env.mj_model.nq
  qpos = np.zeros((steps, nq))
  qpos[:, :robot.N_JOINTS] = record["q"][:-1]
  target = home_world - env.home_tcp_pos  # the robot's home in the simulation's frame

  def one(qpos, qvel, force, law, stiffness):
    state = env.state_at(qpos, qvel, force, target, law)
    _, tr = env.step(state, stiffness)
    return tr.next_obs - tr.obs, tr.valid

  delta, valid = jax.jit(jax.vmap(one))(
      jnp.asarray(qpos, jnp.float32), jnp.asarray(record["dq"][:-1], jnp.float32),
      jnp.asarray(record["force"], jnp.float32), laws,
      jnp.asarray(record["stiffness"], jnp.float32))
  delta = np.asarray(delta)
  return {"position": delta[:, :3], "velocity": delta[:, 3:], "valid": np.asarray(valid)}


def robot_deltas(env: ImpedanceEnv, record: dict) -> dict[str, np.ndarray]:
  """(steps, 3) the robot's position and velocity changes over each step (its TCP; velocities
  J(q) dq as the simulation observes them, ``ImpedanceEnv.state_at``)."""
  qpos = np.zeros((len(record["q"]), env.mj_model.nq))
  qpos[:, :robot.N_JOINTS] = record["q"]
  zeros = jnp.zeros(3)
  observe = jax.jit(jax.vmap(lambda q, v: env.state_at(q, v, zeros, zeros).obs[3:]))
  vel = np.asarray(observe(jnp.asarray(qpos, jnp.float32),
                           jnp.asarray(record["dq"], jnp.float32)), np.float64)
  return {"position": np.diff(record["tcp"], axis=0), "velocity": np.diff(vel, axis=0)}


def agreement(sim: dict, real: dict) -> dict[str, float]:
  """MSE of the position (m²) and velocity ((m/s)²) changes, over steps and axes, of the steps
  the simulation kept valid; and the robot's own mean square change (the scale)."""
  ok = sim["valid"]
  return {"position_mse": float(np.mean((sim["position"][ok] - real["position"][ok]) ** 2)),
          "velocity_mse": float(np.mean((sim["velocity"][ok] - real["velocity"][ok]) ** 2)),
          "position_ms": float(np.mean(real["position"][ok] ** 2)),
          "velocity_ms": float(np.mean(real["velocity"][ok] ** 2)),
          "steps": int(np.sum(ok)), "invalid": int(np.sum(~ok))}
