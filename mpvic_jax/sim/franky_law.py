"""franky's Cartesian impedance law, as the robot runs it, for the simulation.

On a Franka (and on franky-sim's stand-in) mpvic_jax sets stiffness and target through
``franky.CartesianImpedanceTracker``, whose C++ loop computes every 1 ms tick

  K_c <- K_c + a (K_set - K_c),  D_c <- D_c + a (2 sqrt(K_c) - D_c),  a = 1 - exp(-dt / T)
  e   = [clip(x - x_set, +-e_max);  clip(-R log(R^T R_set), +-r_max)]       (6,) world frame
  w   = -K_c e - D_c J qd                                                   (diagonal K_c, D_c)
  tau = clip_rate(J^T w + tau_joint_limits + coriolis, tau_J_d, +-max_delta_tau)

and the robot clips tau to +-tau_max (this is ``tau_J_d``, the next tick's reference) and adds
gravity. Unlike the paper's VIC (``controller.vic_torque``) there is no inertia shaping and no
force feedback: the apparent mass is the arm's own task-space inertia, the damping 2 sqrt(K) is
per unit mass, K reaches a new setting over ``gains_time_constant``, and the null space is free.

Here the simulation's MuJoCo bias force (Coriolis and gravity) is added after the rate limit and
the clip, so the Coriolis term is neither rate-limited nor clipped (franky-sim adds gravity from
its URDF, franky Coriolis from the same model; both are small at the arm's speeds here).

References (franky 2.0.0, tag v2.0.0): ``src/motion/cartesian_impedance_base.cpp`` lines
216-330 (``CartesianImpedanceBase::computeCommand``: the filter 221-227, the error and its clips
253-267, the wrench 273, ``tau_d = tau_task + tau_nullspace + tau_limit + coriolis`` 322, the
rate limit against ``robot_state.tau_J_d`` 324); ``include/franky/motion/
cartesian_impedance_base.hpp`` lines 69-77 (``defaultCartesianImpedanceDamping``: 2 sqrt(K) of
a diagonal K) and 287 / 295 (the clips' defaults, 0.10 m / 0.25 rad);
``include/franky/motion/torque_control_utils.hpp`` lines 14-17 (``interpolateGain``, its 1e-6
snap), 110-130 (``TorqueSafetyParams``: max_delta_tau 1 N m, activation distance 0.1 rad,
4 N m, 1 N m s/rad, 5 N m), 207-215 (``saturateTorqueRate``), 217-244
(``computeJointLimitTorque``); franky-sim 1.0.4 ``base_simulator.BaseRobot.torque_control``
(clip to +-87 / 12 N m, then gravity added).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mpvic_jax.sim.controller import ArmState, orientation_error

HIGHEST = jax.lax.Precision.HIGHEST
SNAP = 1e-6  # franky's interpolateGain: a gain this close to its setting takes it
# The robot side's tracker settings (``franka.arm.ArmConfig``'s defaults), one source for both.
ROTATIONAL_STIFFNESS = 30.0  # N m/rad
GAINS_TIME_CONSTANT = 0.1  # s, franky's default
JOINT_LIMIT_MARGIN = 0.1  # rad, franky's joint_limit_activation_distance default
STIFFNESS_RATE = 10_000.0  # N/m per s


@flax.struct.dataclass
class FrankyParams:
  """franky's tracker settings as the robot side sets them (``franka.arm.ArmConfig``); traced.

  Attributes:
    rotational_stiffness: N m/rad on each rotation axis (``ArmConfig.rotational_stiffness``).
    gains_time_constant: s, the gains' first-order filter (``ArmConfig.gains_time_constant``).
    translational_error_clip, rotational_error_clip: m and rad, per axis.
    max_delta_tau: N m per tick, the torque-rate limit.
    lower_limits, upper_limits: (7,) rad, the joint limits the repulsion pushes from.
    limit_distance: rad, the repulsion acts this close to a limit (0: off).
    limit_stiffness, limit_damping, limit_max_torque: the repulsion's N m, N m s/rad and N m.
    tau_max: (7,) N m, the robot's clip of the command.
  """
  rotational_stiffness: jax.Array
  gains_time_constant: jax.Array
  translational_error_clip: jax.Array
  rotational_error_clip: jax.Array
  max_delta_tau: jax.Array
  lower_limits: jax.Array
  upper_limits: jax.Array
  limit_distance: jax.Array
  limit_stiffness: jax.Array
  limit_damping: jax.Array
  limit_max_torque: jax.Array
  tau_max: jax.Array

  @classmethod
  def default(cls, lower_limits, upper_limits, tau_max,
              rotational_stiffness: float = ROTATIONAL_STIFFNESS,
              gains_time_constant: float = GAINS_TIME_CONSTANT,
              limit_distance: float = JOINT_LIMIT_MARGIN) -> "FrankyParams":
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return cls(rotational_stiffness=f32(rotational_stiffness),
               gains_time_constant=f32(gains_time_constant),
               translational_error_clip=f32(0.10), rotational_error_clip=f32(0.25),
               max_delta_tau=f32(1.0), lower_limits=f32(lower_limits),
               upper_limits=f32(upper_limits), limit_distance=f32(limit_distance),
               limit_stiffness=f32(4.0), limit_damping=f32(1.0), limit_max_torque=f32(5.0),
               tau_max=f32(tau_max))


class FrankyState(NamedTuple):
  """The tracker's state between ticks, one robot.

  Attributes:
    stiffness: (6,) the filtered diagonal stiffness K_c, N/m and N m/rad.
    damping: (6,) the filtered diagonal damping D_c, N s/m and N m s/rad.
    torque: (7,) N m, the last command after the robot's clip (libfranka's ``tau_J_d``).
    set_stiffness: (3,) N/m, the translational stiffness the tracker was last given.
    set_target: (3,) m, the target it was last given (world frame).
  """
  stiffness: jax.Array
  damping: jax.Array
  torque: jax.Array
  set_stiffness: jax.Array
  set_target: jax.Array


def settled(stiffness: jax.Array, target: jax.Array, params: FrankyParams) -> FrankyState:
  """The tracker at rest after a long hold of ``stiffness`` (3,) N/m at ``target`` (3,) m."""
  k = jnp.concatenate([jnp.asarray(stiffness, jnp.float32),
                       jnp.full(3, params.rotational_stiffness)])
  return FrankyState(stiffness=k, damping=critical_damping(k), torque=jnp.zeros(7, jnp.float32),
                     set_stiffness=jnp.asarray(stiffness, jnp.float32),
                     set_target=jnp.asarray(target, jnp.float32))


def critical_damping(stiffness: jax.Array) -> jax.Array:
  """franky's default damping of a diagonal stiffness: 2 sqrt(K) per axis (unit mass)."""
  return 2.0 * jnp.sqrt(jnp.maximum(stiffness, 0.0))


def joint_limit_torque(q: jax.Array, qd: jax.Array, params: FrankyParams) -> jax.Array:
  """(7,) N m, franky's soft joint-limit repulsion (``computeJointLimitTorque``)."""
  dist = jnp.maximum(params.limit_distance, 1e-6)
  low, high = params.lower_limits + dist, params.upper_limits - dist
  push_up = params.limit_stiffness * (jnp.exp(jnp.minimum((low - q) / dist, 50.0)) - 1.0)
  push_up = jnp.minimum(push_up + params.limit_damping * jnp.maximum(-qd, 0.0),
                        params.limit_max_torque)
  push_down = -params.limit_stiffness * (jnp.exp(jnp.minimum((q - high) / dist, 50.0)) - 1.0)
  push_down = jnp.maximum(push_down - params.limit_damping * jnp.maximum(qd, 0.0),
                          -params.limit_max_torque)
  tau = jnp.where(q < low, push_up, jnp.where(q > high, push_down, 0.0))
  return jnp.where(params.limit_distance > 0.0, tau, 0.0)


def tick(arm: ArmState, state: FrankyState, set_stiffness: jax.Array, set_target: jax.Array,
         target_rot: jax.Array, params: FrankyParams,
         dt: float) -> tuple[jax.Array, FrankyState, jax.Array]:
  """One 1 ms tick of franky's law for one robot (vmap for a batch).

  Args:
    arm: the sensed ``ArmState``.
    state: the tracker's ``FrankyState`` before the tick.
    set_stiffness: (3,) N/m, the translational stiffness the tracker holds now.
    set_target: (3,) m, its target position (world frame).
    target_rot: (3, 3), its target orientation.
    params: ``FrankyParams``.
    dt: s, the tick (franky's ``time_step``; static).

  Returns:
    (tau (7,) N m: the command plus the bias force, what the joints get; the new state;
    saturation: max |command| / tau_max before the robot's clip).
  """
  alpha = 1.0 - jnp.exp(-dt / params.gains_time_constant)
  goal = jnp.concatenate([set_stiffness, jnp.full(3, params.rotational_stiffness)])
  k = state.stiffness + alpha * (goal - state.stiffness)
  k = jnp.where(jnp.abs(k - goal) <= SNAP, goal, k)
  d = state.damping + alpha * (critical_damping(k) - state.damping)

  e_pos = jnp.clip(arm.tcp_pos - set_target, -params.translational_error_clip,
                   params.translational_error_clip)
  e_rot = jnp.clip(-orientation_error(target_rot, arm.tcp_rot), -params.rotational_error_clip,
                   params.rotational_error_clip)
  twist = jnp.matmul(arm.jacobian, arm.qd, precision=HIGHEST)
  wrench = -k * jnp.concatenate([e_pos, e_rot]) - d * twist
  command = (jnp.matmul(arm.jacobian.T, wrench, precision=HIGHEST)
             + joint_limit_torque(arm.q, arm.qd, params))
  command = state.torque + jnp.clip(command - state.torque, -params.max_delta_tau,
                                    params.max_delta_tau)
  saturation = jnp.max(jnp.abs(command) / params.tau_max)
  command = jnp.clip(command, -params.tau_max, params.tau_max)
  new_state = FrankyState(stiffness=k, damping=d, torque=command, set_stiffness=set_stiffness,
                          set_target=set_target)
  return command + arm.bias, new_state, saturation
