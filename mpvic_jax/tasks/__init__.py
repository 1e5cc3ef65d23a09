"""The evaluation tasks as brax ``Env``s: one task = a scene, a schedule of forces/targets and a
cost.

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
* ``info["task"]``: the episode's ``TaskInfo`` (steps taken ``t``, the reward's
  ``mpc.TrackingCostParams`` that ``with_cost_params`` swaps, e.g. task a's α_R, without a new env
  or compile; the force's phase and noise key; the task's own draws); the rest of ``info`` is
  brax's wrappers'. ``metrics``: the per-step quantities the paper plots.

Tasks (``TASKS``; each a ``TaskEnv`` subclass in ``library``, ``register`` adds more, ``make``
builds one from its ``TaskConfig``):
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
     (``TaskSpec.work_scale``, ``mpc.TrackingCostParams.work_scale``): stiff while pushing,
     compliant at rest and at the target.
     A step target (``target_ramp_s = 0``) is possible, but the M = 1 kg impedance then flings
     the cube away: no stiffness both overcomes a 3 kg cube's friction and stops a 0.5 kg one
     within 1 cm (docs/journal/tasks.md).
  d: objects added to a tray (the paper's real-robot task, here simulated): like b with the tray
     (flange up) and boxes of 0.2, 0.4, 0.6, 0.8 kg set down 5–10 cm above it, one per quadrant.
  e: opening a drawer (the paper's real-robot task, here simulated): the closed fingers of the hand
     sit 0.5 mm behind the drawer's handle; from ``rest_s`` the target moves 15 cm in -x (toward
     the robot) along the same minimum-jerk path, the fingers pull the handle, the slide resists
     with 5 N dry friction and 20 N s/m damping. Success: the drawer's final opening (15 cm).
     The compliance weight fades with the work against the handle, as in c.
In c, d and e the observed force is the wrist force estimated from the arm's constraint torques.
"""

from mpvic_jax.tasks.config import OBSERVATION_SIZE, SPECS, TASKS, TaskConfig, TaskSpec
from mpvic_jax.tasks.env import CLASSES, TaskEnv, TaskInfo, make, register
from mpvic_jax.tasks.library import (
                                     ComplianceTask,
                                     CupTask,
                                     DrawerTask,
                                     DropTask,
                                     PushTask,
                                     TrayTask,
)
from mpvic_jax.tasks.rollout import (
                                     MPVICCarry,
                                     mpvic_start,
                                     mpvic_steps,
                                     rollout,
                                     run_mpvic,
                                     run_policy,
                                     run_stiffness,
                                     step_record,
                                     transitions,
                                     with_cost_params,
)

__all__ = ["CLASSES", "OBSERVATION_SIZE", "SPECS", "TASKS", "ComplianceTask", "CupTask",
           "DrawerTask", "DropTask", "MPVICCarry", "PushTask", "TaskConfig", "TaskEnv", "TaskInfo",
           "TaskSpec", "TrayTask", "make", "mpvic_start", "mpvic_steps", "register", "rollout",
           "run_mpvic", "run_policy", "run_stiffness", "step_record", "transitions",
           "with_cost_params"]
