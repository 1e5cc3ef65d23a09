"""Evaluation tasks as brax ``Env``s: one task = a scene, a schedule of forces/targets and a cost.

Each task is a ``brax.envs.base.Env`` (``reset(rng) -> State``, ``step(State, action) -> State``
with ``State(pipeline_state, obs, reward, done, metrics, info)``), so brax's SAC trains on it
unchanged, and deep MPVIC runs on it through ``step_stiffness`` (the same step, in N/m):

* ``pipeline_state``: the ``env.EnvState`` of the VIC-controlled Panda (one robot; vmap for more).
* ``obs`` (12,): ``[s (6), f (3), s_r (3)]``, the learned model's inputs without K: TCP position
  (m) and velocity (m/s) relative to home, the external force acting during the next step (N) and
  the target (m, relative to home). Where the task senses contacts (b-e), f adds the wrist force
  estimated over the last step (its mean over the step's VIC updates, the force the step's
  transition records; at reset the estimate then): a contact that chatters within a step (the
  pusher on the cube) reads as its mean, not as whatever one instant caught.
* action (3,) in [-1, 1]: the stiffness, affinely mapped onto [K_min, K_max] per axis
  (``action_to_stiffness``), brax's convention for bounded actions.
* ``reward``: minus the task's eq. (7) cost (``mpc.tracking_cost`` with the task's weights) of the
  real transition, the very cost deep MPVIC plans with, so rewards compare across methods.
* ``done``: 1.0 at the end of the episode (``TaskConfig.duration``).
* ``info['t']``: steps taken; ``info['cost_params']``: the reward's ``mpc.TrackingCostParams``
  (the config's at reset; ``with_cost_params`` swaps them, e.g. task a's α_R, without a new
  env or compile); ``metrics``: the per-step quantities the paper plots.

Tasks (``TASKS``):
  a: Cartesian compliance (paper Fig. 6 a, b). Free space, hold the home pose (target 0) while an
     external force acts on the TCP from ``rest_s`` on: per axis
     f(t) = A sin(2π ν (t - rest_s) + φ) + U(-n, n), A = 10 N, ν = 0.2 Hz, n = 5 N, the noise
     drawn anew every step; φ = 0 on every axis (trials differ by their noise, so the mean over
     trials shows the wave, as in the paper's figure) or, with ``random_phase``, φ ~ U[0, 2π) per
     trial and axis. α_R = 0.1 (high compliance) or 0.01 (low).
  b: reacting to falling objects (Fig. 6 c). The cup end effector (flange up) holds its home
     position; every ``drop_interval`` s (2 s) the next of four balls (0.1, 0.25, 0.5, 1.0 kg)
     appears at rest 0.5–1.0 m above the cup and falls in. No applied force: the observed force
     is the wrist force estimated from the arm's constraint torques (``EnvConfig
     .sense_contact_force``). α_R = 0.1.
  c: pushing (Fig. 6 d). The pusher's flat paddle rests 0.5 mm behind a cube (mass U[0.5, 3.0] kg
     per trial, friction 0.4 on the table) with K → 0 at rest; from ``rest_s`` (1 s) the target
     moves 10 cm in x and y along a minimum-jerk path of ``target_ramp_s`` (1 s); K_z is held at
     1000 N/m. Success: the cube's final distance to its own target (its start + 10 cm in x, y).
     The cost's compliance weight fades with the work held against the sensed force
     (``WORK_SCALES``, ``mpc.TrackingCostParams.work_scale``): stiff while pushing, compliant at
     rest and at the target.
     A step target (``target_ramp_s = 0``) is possible, but the M = 1 kg impedance then flings
     the cube 0.3–4 m (measured at K = 500–3000 N/m): no stiffness both overcomes a 3 kg cube's
     friction and stops a 0.5 kg one within 1 cm.
  d: objects added to a tray (the paper's real-robot task, here simulated): like b with the tray
     (flange up) and boxes of 0.2, 0.4, 0.6, 0.8 kg set down 5–10 cm above it, one per quadrant.
  e: opening a drawer (the paper's real-robot task, here simulated): the closed fingers of the hand
     sit 0.5 mm behind the drawer's handle; from ``rest_s`` the target moves 15 cm in -x (toward
     the robot) along the same minimum-jerk path, the fingers pull the handle, the slide resists
     with 5 N dry friction and 20 N s/m damping. Success: the drawer's final opening (15 cm).
     The compliance weight fades with the work against the handle, as in c.
In c, d and e the observed force is the wrist force estimated from the arm's constraint torques.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from mpvic_jax import mpc
from mpvic_jax._checks import require_float, require_positive_int
from mpvic_jax.env import EnvConfig, EnvState, ImpedanceEnv

TASKS = ("a", "b", "c", "d", "e")
SCENES = {"a": "free_space", "b": "cup_drop", "c": "push", "d": "tray", "e": "drawer"}
# Tasks c and e move the target from home to GOALS (m, relative to home) from rest_s on.
GOALS = {"c": (0.1, 0.1, 0.0), "e": (-0.15, 0.0, 0.0)}
FIXED_STIFFNESS = {"c": (None, None, 1000.0)}  # N/m per axis, None = chosen by the controller
# N m: the tasks whose cost relaxes R while the arm works against a contact, the push and the pull
# (TaskConfig.work_scale); inf elsewhere (the paper's constant R). docs/tasks.md, "Compliance that
# fades with the work against the contact".
WORK_SCALES = {"c": 3e-5, "e": 3e-5}
PUSHED_BODY, DRAWER_JOINT = "scene/cube", "scene/drawer_slide"
# The objects tasks b and d add, in order (b: balls of 0.1, 0.25, 0.5, 1.0 kg into the cup; d:
# boxes of 0.2, 0.4, 0.6, 0.8 kg onto the tray, one per quadrant).
DROPPED_BODIES = {"b": ("scene/ball0", "scene/ball1", "scene/ball2", "scene/ball3"),
                  "d": ("scene/box0", "scene/box1", "scene/box2", "scene/box3")}
DROP_SPOTS = {"b": ((0.0, 0.0),) * 4,
              "d": ((0.07, 0.07), (-0.07, 0.07), (-0.07, -0.07), (0.07, -0.07))}  # m from the TCP
DROP_HEIGHTS = {"b": (0.5, 1.0), "d": (0.05, 0.1)}  # m above the TCP
OBSERVATION_SIZE = 12


@dataclasses.dataclass(frozen=True)
class TaskConfig:
  """One task and its schedule (validated on construction).

  Attributes:
    task: a name in ``TASKS``.
    duration: episode length, s (a whole number of 10 Hz env steps).
    alpha_r: compliance weight α_R of the cost (eq. (7)).
    q_linear: 1/m; the state weight grows as 1 + q_linear ‖δp‖ (the paper's Q "linear in ‖δs‖"
      for reference-tracking tasks; ``mpc.TrackingCostParams``); 0: constant Q.
    work_scale: N m, > 0; R_i fades as 1 / (1 + (|f_i δp_i| / work_scale)²)
      (``mpc.TrackingCostParams.work_scale``); inf: constant R; None: the task's
      (``WORK_SCALES``: c and e 3e-5, else inf).
    force_amplitude: A, N.
    force_noise: n, N (uniform noise in [-n, n] per step and axis).
    force_frequency: ν, Hz.
    rest_s: time without external force at the start, s.
    random_phase: draw the wave's phase per trial and axis (else 0).
    drop_interval: task b, s between drops (the first at drop_interval).
    drop_height: tasks b and d, (low, high) m: each object starts at rest this far above the
      TCP (uniform per trial and drop), within ±1 cm of its spot; None: b 0.5–1.0, d 0.05–0.1.
    target_ramp_s: tasks c and e, s the target takes from home to ``GOALS`` (minimum jerk,
      starting at ``rest_s``); 0: a step at ``rest_s``.
    object_mass: task c, (low, high) kg of the cube's mass, uniform per trial.
    env: the ``EnvConfig`` of the robot (its scene is the task's; ``excitation`` is turned off;
      tasks b-e sense contact forces and solve contacts with at least 4 / 8 iterations).
  """
  task: str = "a"
  duration: float = 10.0
  alpha_r: float = 0.1
  q_linear: float = 0.0
  work_scale: float | None = None
  force_amplitude: float = 10.0
  force_noise: float = 5.0
  force_frequency: float = 0.2
  rest_s: float = 1.0
  random_phase: bool = False
  drop_interval: float = 2.0
  drop_height: tuple[float, float] | None = None
  target_ramp_s: float = 1.0
  object_mass: tuple[float, float] = (0.5, 3.0)
  env: EnvConfig = EnvConfig()

  def __post_init__(self):
    if self.task not in TASKS:
      raise ValueError(f"task={self.task!r} is unknown; allowed: {TASKS}")
    require_float("duration", self.duration, 0.0, low_open=True, unit=" (seconds)")
    require_float("alpha_r", self.alpha_r, 0.0)
    require_float("q_linear", self.q_linear, 0.0, unit=" (1/m)")
    if self.work_scale is not None:
      require_float("work_scale", self.work_scale, 0.0, low_open=True, allow_inf=True,
                    unit=" (N m), inf (constant R) or None (the task's)")
    require_float("force_amplitude", self.force_amplitude, 0.0, unit=" (N)")
    require_float("force_noise", self.force_noise, 0.0, unit=" (N)")
    require_float("force_frequency", self.force_frequency, 0.0, unit=" (Hz)")
    require_float("rest_s", self.rest_s, 0.0, self.duration, unit=" (seconds)")
    require_float("drop_interval", self.drop_interval, 0.0, low_open=True, unit=" (seconds)")
    if self.drop_height is not None and not (
        len(self.drop_height) == 2 and all(math.isfinite(h) for h in self.drop_height)
        and 0.04 <= self.drop_height[0] <= self.drop_height[1]):
      raise ValueError(f"drop_height={self.drop_height} must be (low, high) with "
                       f"0.04 <= low <= high, m")
    require_float("target_ramp_s", self.target_ramp_s, 0.0,
                  self.duration - self.rest_s if self.task in GOALS else math.inf,
                  unit=" (seconds; the path must end within the episode)")
    if not (len(self.object_mass) == 2 and all(math.isfinite(m) for m in self.object_mass)
            and 0.0 < self.object_mass[0] <= self.object_mass[1]):
      raise ValueError(f"object_mass={self.object_mass} must be (low, high) with "
                       f"0 < low <= high, kg")
    if not isinstance(self.env, EnvConfig):
      raise ValueError(f"env={self.env!r} must be an EnvConfig")
    steps = self.duration / self.env.env_dt
    if abs(steps - round(steps)) > 1e-6:
      raise ValueError(f"duration={self.duration} must be a whole number of env_dt="
                       f"{self.env.env_dt} s steps")

  @property
  def steps(self) -> int:
    """Env steps per episode."""
    return round(self.duration / self.env.env_dt)

  @property
  def scene(self) -> str:
    return SCENES[self.task]

  @property
  def quiet_s(self) -> float:
    """Time before the first disturbance (force, drop or command), s."""
    return self.drop_interval if self.task in DROPPED_BODIES else self.rest_s

  @property
  def fixed_stiffness(self) -> tuple[float | None, ...] | None:
    """Per-axis stiffness the task holds (N/m; None = free), or None when all are free."""
    return FIXED_STIFFNESS.get(self.task)

  def robot_config(self) -> EnvConfig:
    """The robot's ``EnvConfig`` for this task."""
    env = dataclasses.replace(self.env, scene=self.scene, num_envs=1, excitation=False)
    if self.task != "a":
      env = dataclasses.replace(env, sense_contact_force=True,
                                solver_iterations=max(env.solver_iterations, 4),
                                ls_iterations=max(env.ls_iterations, 8))
    if self.task == "c":
      env = dataclasses.replace(env, mass_bodies=(PUSHED_BODY,))
    return env

  @property
  def cost_work_scale(self) -> float:
    """The cost's ``work_scale``, N m: the config's, else the task's (``WORK_SCALES``)."""
    if self.work_scale is not None:
      return self.work_scale
    return WORK_SCALES.get(self.task, math.inf)

  def cost_params(self) -> mpc.TrackingCostParams:
    return mpc.TrackingCostParams(alpha_r=jnp.float32(self.alpha_r),
                                  q_linear=jnp.float32(self.q_linear),
                                  work_scale=jnp.float32(self.cost_work_scale))


class TaskEnv(Env):
  """A task of ``TASKS`` as a brax ``Env`` over one VIC-controlled Panda (see the module doc)."""

  def __init__(self, config: TaskConfig = TaskConfig()):
    self.config = config
    self.robot = ImpedanceEnv(config.robot_config())
    ec = self.robot.config
    model = self.robot.mj_model
    if config.task in DROPPED_BODIES:
      bodies = [model.body(name) for name in DROPPED_BODIES[config.task]]
      self._drop_qpos = jnp.asarray([model.jnt_qposadr[b.jntadr[0]] for b in bodies])
      self._drop_dof = jnp.asarray([model.jnt_dofadr[b.jntadr[0]] for b in bodies])
    home = self.robot.home_qpos
    if config.task == "c":
      adr = int(model.jnt_qposadr[model.body(PUSHED_BODY).jntadr[0]])
      self._object_qpos = adr
      self.object_target = home[adr:adr + 2] + jnp.asarray(GOALS["c"][:2], jnp.float32)
    if config.task == "e":
      self._drawer_qpos = int(model.jnt_qposadr[model.joint(DRAWER_JOINT).id])
    self._k_lo = jnp.full(3, ec.stiffness_min, jnp.float32)
    self._k_hi = jnp.full(3, ec.stiffness_max, jnp.float32)
    fixed = config.fixed_stiffness or (None,) * 3
    self._fixed_mask = jnp.asarray([v is not None for v in fixed])
    self._fixed_value = jnp.asarray([0.0 if v is None else v for v in fixed], jnp.float32)

  # --- brax Env API -------------------------------------------------------------------------------
  @property
  def observation_size(self) -> int:
    return OBSERVATION_SIZE

  @property
  def action_size(self) -> int:
    return 3

  @property
  def backend(self) -> str:
    return self.robot.backend

  def reset(self, rng: jax.Array) -> State:
    """A robot at rest at home; the trial's random schedule parameters drawn from ``rng``."""
    k_robot, k_phase, k_noise, k_drop = jax.random.split(rng, 4)
    robot_state = self.robot.reset(k_robot)
    task = self.config.task
    lo, hi = self.config.drop_height or DROP_HEIGHTS.get(task, (0.5, 1.0))
    spots = jnp.asarray(DROP_SPOTS.get(task, DROP_SPOTS["b"]), jnp.float32)
    n = len(spots)
    info = {"t": jnp.zeros((), jnp.int32),
            "cost_params": jax.tree.map(lambda v: jnp.asarray(v, jnp.float32),
                                        self.config.cost_params()),  # see with_cost_params
            "phase": (jax.random.uniform(k_phase, (3,), maxval=2 * math.pi)
                      if self.config.random_phase else jnp.zeros(3)),
            "noise_key": k_noise,
            "drop_offset": jnp.concatenate([
                spots + jax.random.uniform(k_drop, (n, 2), minval=-0.01, maxval=0.01),
                jax.random.uniform(jax.random.fold_in(k_drop, 1), (n, 1), minval=lo,
                                   maxval=hi)], axis=1)}
    robot_state = robot_state.replace(force=self.force(info), target=self.target(info))
    if task == "c":  # a separate stream, so tasks a, b, d draw what they drew before c existed
      lo, hi = self.config.object_mass
      robot_state = robot_state.replace(body_mass=jax.random.uniform(
          jax.random.fold_in(rng, 5), (1,), minval=lo, maxval=hi))
    zero = jnp.zeros((), jnp.float32)
    obs = self._obs(robot_state)
    return State(pipeline_state=robot_state, obs=obs, reward=zero, done=zero,
                 metrics=self._metrics(obs, jnp.zeros(3), robot_state), info=info)

  def step(self, state: State, action: jax.Array) -> State:
    """One 10 Hz step with stiffness ``action_to_stiffness(action)``."""
    return self.step_stiffness(state, self.action_to_stiffness(action))

  # --- the same step in physical units --------------------------------------------------------------
  def step_stiffness(self, state: State, stiffness: jax.Array) -> State:
    """One 10 Hz step with stiffness (3,) N/m (clipped to the bounds; the task's fixed axes
    held at their value)."""
    before: EnvState = state.pipeline_state
    stiffness = jnp.where(self._fixed_mask, self._fixed_value, stiffness)
    after, transition = self.robot.step(before, stiffness)
    info = {**state.info, "t": state.info["t"] + 1}
    after = after.replace(force=self.force(info), target=self.target(info))
    if self.config.task in DROPPED_BODIES:
      after = self._drop(after, info)
    step = mpc.StepInfo(transition.obs, transition.next_obs, transition.stiffness,
                        transition.force, transition.target, None, jnp.zeros((), jnp.int32))
    reward = -mpc.tracking_cost(state.info["cost_params"], step)
    done = (info["t"] >= self.config.steps).astype(jnp.float32)
    obs = self._obs(after, contact=transition.force - before.force)
    # Keep every metric already there (brax's wrappers add their own to the reset state).
    metrics = {**state.metrics, **self._metrics(obs, transition.stiffness, after),
               "diverged": (~transition.valid).astype(jnp.float32)}
    return State(pipeline_state=after, obs=obs, reward=reward, done=done,
                 metrics=metrics, info=info)

  def _drop(self, robot_state: EnvState, info: dict) -> EnvState:
    """Tasks b, d: at t = k drop_interval (k = 1..4) object k - 1 appears at rest above the TCP."""
    c, dt = self.config, self.robot.config.env_dt
    drops = info["t"] * dt / c.drop_interval
    k = jnp.round(drops).astype(jnp.int32) - 1
    count = len(DROPPED_BODIES[c.task])
    due = (jnp.abs(drops - jnp.round(drops)) < 1e-6) & (k >= 0) & (k < count)
    k = jnp.clip(k, 0, count - 1)
    physics = self.robot.physics
    qpos, qvel = physics.qpos(robot_state.physics), physics.qvel(robot_state.physics)
    pose = jnp.concatenate([robot_state.arm.tcp_pos + info["drop_offset"][k],
                            jnp.array([1.0, 0.0, 0.0, 0.0])])
    qpos = jax.lax.dynamic_update_slice(qpos, pose, (self._drop_qpos[k],))
    qvel = jax.lax.dynamic_update_slice(qvel, jnp.zeros(6), (self._drop_dof[k],))
    dropped = physics.init(qpos, qvel)
    # A fresh state has no constraint torques yet: keep the last reading for this step's sensor.
    arm = physics.sense(dropped, robot_state.body_mass)._replace(
        tau_constraint=robot_state.arm.tau_constraint)
    dropped_state = robot_state.replace(physics=dropped, arm=arm)
    return jax.tree.map(lambda a, b: jnp.where(due, a, b), dropped_state, robot_state)

  def force(self, info: dict) -> jax.Array:
    """(3,) N, the applied external force during step ``info['t']``: task a's schedule (zero
    before ``rest_s``), none in tasks b and d (their forces come from contacts)."""
    c = self.config
    if c.task != "a":
      return jnp.zeros(3)
    t = info["t"] * self.robot.config.env_dt
    noise = jax.random.uniform(jax.random.fold_in(info["noise_key"], info["t"]), (3,),
                               minval=-c.force_noise, maxval=c.force_noise)
    wave = c.force_amplitude * jnp.sin(2 * math.pi * c.force_frequency * (t - c.rest_s)
                                       + info["phase"])
    return jnp.where(t >= c.rest_s - 1e-6, wave + noise, 0.0)

  def target(self, info: dict) -> jax.Array:
    """(3,) m relative to home, the VIC target during step ``info['t']``: zero, or in tasks c
    and e the minimum-jerk path 10τ³ - 15τ⁴ + 6τ⁵ from home to ``GOALS``, τ = (t - rest_s) /
    target_ramp_s clipped to [0, 1] (a step at rest_s when the ramp is 0)."""
    c = self.config
    if c.task not in GOALS:
      return jnp.zeros(3)
    t = info["t"] * self.robot.config.env_dt - c.rest_s
    if c.target_ramp_s > 0:
      tau = jnp.clip(t / c.target_ramp_s, 0.0, 1.0)
      progress = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    else:
      progress = (t >= -1e-6).astype(jnp.float32)
    return progress * jnp.asarray(GOALS[c.task], jnp.float32)

  def action_to_stiffness(self, action: jax.Array) -> jax.Array:
    """[-1, 1]^3 -> [K_min, K_max]^3 N/m (clipped)."""
    unit = (jnp.clip(action, -1.0, 1.0) + 1.0) / 2.0
    return self._k_lo + unit * (self._k_hi - self._k_lo)

  def stiffness_to_action(self, stiffness: jax.Array) -> jax.Array:
    """Inverse of ``action_to_stiffness`` on the bounds."""
    return 2.0 * (stiffness - self._k_lo) / (self._k_hi - self._k_lo) - 1.0

  # --- helpers --------------------------------------------------------------------------------------
  def _obs(self, robot_state: EnvState, contact: jax.Array | None = None) -> jax.Array:
    """[s, f, s_r]: f is the applied force of the next step plus, where the task senses
    contacts, ``contact`` (3,) N (the last step's mean estimate; zero without sensing) or, if
    None, the wrist force estimated now."""
    if contact is None:
      sensed = self.robot.sensed_force(robot_state.arm, robot_state.force)
    else:
      sensed = robot_state.force + contact
    return jnp.concatenate([robot_state.obs, sensed, robot_state.target])

  def _metrics(self, obs: jax.Array, stiffness: jax.Array,
               robot_state: EnvState) -> dict[str, jax.Array]:
    """Per-step quantities (physical units) from an observation ``_obs``: deviation from the
    target, K, the force observed, and the task's success measure (c: ``object_error``, m, the
    cube's xy distance to its target; e: ``drawer_opening``, m)."""
    metrics = {f"dpos_{a}": obs[i] - obs[9 + i] for i, a in enumerate("xyz")}
    metrics.update({f"stiffness_{a}": stiffness[i] for i, a in enumerate("xyz")})
    metrics.update({f"force_{a}": obs[6 + i] for i, a in enumerate("xyz")})
    metrics["diverged"] = jnp.zeros((), jnp.float32)
    qpos = self.robot.physics.qpos(robot_state.physics)
    if self.config.task == "c":
      cube = qpos[self._object_qpos:self._object_qpos + 2]
      metrics["object_error"] = jnp.linalg.norm(cube - self.object_target)
    if self.config.task == "e":
      metrics["drawer_opening"] = qpos[self._drawer_qpos]
    return metrics


def step_record(task_env: TaskEnv, state: State, nonfinite_costs: jax.Array) -> dict:
  """What a controller's episode keeps of each step: every ``metrics`` entry, ``reward``,
  ``obs`` (12,), ``qpos`` (nq,) and the plan's ``nonfinite_costs``."""
  return {**state.metrics, "reward": state.reward, "obs": state.obs,
          "qpos": task_env.robot.physics.qpos(state.pipeline_state.physics),
          "nonfinite_costs": nonfinite_costs}


class MPVICCarry(NamedTuple):
  """Deep MPVIC's loop state over a batch of trials (leading axis: trials)."""
  state: State  # the task state of each trial
  plan_state: mpc.PlanState  # the planner's warm start of each trial
  plan_key: jax.Array  # each trial's planning key; step t plans with fold_in(plan_key, t)


def mpvic_start(task_env: TaskEnv, planner: mpc.MPVICPlanner, trials: int,
                key: jax.Array) -> MPVICCarry:
  """``trials`` episodes at their start: trial i resets from the i-th split of ``key``."""
  require_positive_int("trials", trials)
  k_reset, k_plan = jax.random.split(key)
  states = jax.vmap(task_env.reset)(jax.random.split(k_reset, trials))
  plan_states = jax.tree.map(lambda a: jnp.broadcast_to(a, (trials, *a.shape)), planner.init())
  return MPVICCarry(states, plan_states, jax.random.split(k_plan, trials))


def with_cost_params(state: State, cost_params: mpc.TrackingCostParams) -> State:
  """``state`` (any leading batch axes) with the reward's cost weights replaced by
  ``cost_params`` (scalars, broadcast over the batch)."""
  old = state.info["cost_params"]
  new = jax.tree.map(lambda o, v: jnp.broadcast_to(jnp.asarray(v, jnp.float32), jnp.shape(o)),
                     old, cost_params)
  return state.replace(info={**state.info, "cost_params": new})


def mpvic_steps(task_env: TaskEnv, planner: mpc.MPVICPlanner, model_state, cost_params,
                carry: MPVICCarry, steps: int) -> tuple[MPVICCarry, dict[str, jax.Array]]:
  """``steps`` (static) deep-MPVIC steps of every trial (vmap over trials, scan over steps).

  Args:
    planner: an ``MPVICPlanner`` whose cost takes ``cost_params`` (e.g. ``mpc.tracking_cost``).
    model_state: the model's parameters (e.g. the ``EnsembleState`` of an exploration run).
  Returns:
    (carry, dict of (steps, trials, ...) arrays: every ``metrics`` entry, ``reward``, ``obs``
    (12,), ``qpos`` (nq,) after each step, and ``nonfinite_costs`` of each plan). Chunks give the
    same numbers as one call over all steps.
  """
  def trial(state, plan_state, plan_key):
    def step(inner, _):
      state, plan_state = inner
      key = jax.random.fold_in(plan_key, state.info["t"])
      obs, force, target = state.obs[:6], state.obs[6:9], state.obs[9:12]
      stiffness, plan_state, info = planner.plan(model_state, plan_state, obs, force, target,
                                                 cost_params, key)
      state = task_env.step_stiffness(state, stiffness)
      return (state, plan_state), step_record(task_env, state, info.nonfinite_costs)

    (state, plan_state), out = jax.lax.scan(step, (state, plan_state), None, length=steps)
    return state, plan_state, out

  states, plan_states, out = jax.vmap(trial)(carry.state, carry.plan_state, carry.plan_key)
  return (MPVICCarry(states, plan_states, carry.plan_key),
          jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), out))


def run_mpvic(task_env: TaskEnv, planner: mpc.MPVICPlanner, model_state, cost_params,
              trials: int, key: jax.Array) -> dict[str, jax.Array]:
  """Deep MPVIC on ``trials`` whole episodes of a task: ``mpvic_start`` then one ``mpvic_steps``
  over the episode. Returns its dict of (steps, trials, ...) arrays."""
  carry = mpvic_start(task_env, planner, trials, key)
  return mpvic_steps(task_env, planner, model_state, cost_params, carry, task_env.config.steps)[1]
