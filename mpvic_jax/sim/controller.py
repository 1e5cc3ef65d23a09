"""Variable impedance control (VIC) with inertia shaping: the paper's eqs. (1)-(5).

Sign convention. ``force`` everywhere in mpvic_jax is the force the environment applies to the
end effector (world frame, N): a force pushing the TCP along +x is ``[+F, 0, 0]``. The paper's
``f_ext`` in eq. (1), ``Lambda xdd + Gamma xd + eta = f_c - f_ext``, is the force the robot
exerts, i.e. ``f_ext = -force``. With that, eq. (3) ``M dxdd + D dxd + K dx = f_ext`` with
``dx = x_r - x`` settles at ``x = x_r + force / K``: the arm yields along the push by |F|/K.

The law (translation; orientation uses a constant stiffness about the target orientation):
  alpha = M^-1 (D dxd + K dx + force),  D = 2 sqrt(K)     (eq. 5 with xdd_r = 0, paper's M = I)
  tau   = J^T (Lambda alpha - force) + qfrc_bias + N^T tau_null,  clipped to +-tau_max
which is f_c = Lambda alpha + Gamma xd + eta + f_ext mapped through J^T (eqs. 2, 4), with the
Coriolis and gravity terms taken from MuJoCo's joint-space bias force. The term Lambda Jdot qd is
neglected (as in robosuite's OSC): it is second order in the joint speed.
Lambda = (J H^-1 J^T)^-1 uses a damped (singularity-safe) inverse at full float32 precision.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mpvic_jax.sim import robot

HIGHEST = jax.lax.Precision.HIGHEST


class ArmState(NamedTuple):
  """What the controller senses of the arm, one robot (add leading axes for a batch).

  Attributes:
    q: (7,) joint positions, rad.
    qd: (7,) joint velocities, rad/s.
    mass_matrix: (7, 7) joint-space inertia H(q) of the arm, kg m^2 (armature included).
    jacobian: (6, 7) TCP geometric Jacobian, rows [linear (m/rad); angular (1)], world frame.
    bias: (7,) MuJoCo qfrc_bias of the arm dofs (Coriolis, centrifugal and gravity), N m.
    tcp_pos: (3,) TCP position in the world, m.
    tcp_rot: (3, 3) TCP orientation (columns = TCP axes in world coordinates).
    tau_constraint: (7,) N m, what contacts and equality constraints exert on the arm dofs
      (MuJoCo's qfrc_constraint less the joints' dry friction and limits: the joint-torque view
      of an external force, as a Franka's own estimate; zeros where the backend was not asked
      to sense it; ``physics.sensed_constraint_torque``).
    push_jacobian: (3, 7) linear Jacobian of the point where an applied force acts (the hand
      body's centre of mass, ``physics.make_physics(push_body=...)``); None where the force
      acts at the TCP (``jacobian[:3]``).
  """
  q: jax.Array
  qd: jax.Array
  mass_matrix: jax.Array
  jacobian: jax.Array
  bias: jax.Array
  tcp_pos: jax.Array
  tcp_rot: jax.Array
  tau_constraint: jax.Array
  push_jacobian: jax.Array | None = None


def external_force_estimate(arm: ArmState, damping: float = 1e-3) -> jax.Array:
  """(3,) N, the force the environment exerts on the TCP (world frame, the package's sign
  convention), from the constraint torques: the linear part of the least-squares wrench w with
  J^T w = tau_constraint (damped: w = (J J^T + damping^2 I)^-1 J tau)."""
  jac = arm.jacobian
  jjt = jnp.matmul(jac, jac.T, precision=HIGHEST) + damping ** 2 * jnp.eye(6)
  wrench = jnp.linalg.solve(jjt, jnp.matmul(jac, arm.tau_constraint, precision=HIGHEST))
  return wrench[:3]


@flax.struct.dataclass
class VICParams:
  """Tunable (traced) gains of the VIC law. Shapes are scalars unless stated.

  Attributes:
    apparent_mass: desired Cartesian inertia M (kg), isotropic; the paper uses M = I.
    orientation_stiffness: rotational stiffness (N m / rad per unit M); the authors' code: 5000.
    orientation_damping_ratio: rotational damping D_o = 2 ratio sqrt(K_o).
    nullspace_stiffness: posture stiffness toward ``nullspace_target`` (N m / rad).
    nullspace_damping: posture damping (N m s / rad).
    nullspace_target: (7,) posture the null space is pulled to, rad.
    singular_damping: mu of the damped inverse Lambda = V diag(l / (l^2 + mu^2)) V^T (1/kg).
    tau_max: (7,) torque limits, N m.
  """
  apparent_mass: jax.Array
  orientation_stiffness: jax.Array
  orientation_damping_ratio: jax.Array
  nullspace_stiffness: jax.Array
  nullspace_damping: jax.Array
  nullspace_target: jax.Array
  singular_damping: jax.Array
  tau_max: jax.Array

  @classmethod
  def default(cls) -> "VICParams":
    return cls(
        apparent_mass=jnp.float32(1.0),
        orientation_stiffness=jnp.float32(5000.0),
        orientation_damping_ratio=jnp.float32(1.0),
        nullspace_stiffness=jnp.float32(10.0),
        nullspace_damping=jnp.float32(2.0 * jnp.sqrt(10.0)),
        nullspace_target=jnp.asarray(robot.Q_HOME, jnp.float32),
        singular_damping=jnp.float32(1e-3),
        tau_max=jnp.asarray(robot.TAU_MAX, jnp.float32),
    )


def damping_from_stiffness(stiffness: jax.Array, apparent_mass: jax.Array = 1.0) -> jax.Array:
  """D = 2 sqrt(M K): critical damping of each axis (the paper's D = 2 sqrt(K) for M = 1)."""
  return 2.0 * jnp.sqrt(jnp.maximum(stiffness, 0.0) * apparent_mass)


def orientation_error(target_rot: jax.Array, rot: jax.Array) -> jax.Array:
  """(3,) rotation vector e with exp([e]) rot = target_rot, world frame (small-angle safe)."""
  err = jnp.matmul(target_rot, rot.T, precision=HIGHEST)
  # 0.5 * vee(R - R^T) = sin(theta) * axis; rescale by theta / sin(theta) away from pi.
  v = 0.5 * jnp.array([err[2, 1] - err[1, 2], err[0, 2] - err[2, 0], err[1, 0] - err[0, 1]])
  sin_t = jnp.linalg.norm(v)
  cos_t = 0.5 * (jnp.trace(err) - 1.0)
  theta = jnp.arctan2(sin_t, cos_t)
  scale = jnp.where(sin_t > 1e-6, theta / jnp.maximum(sin_t, 1e-12), 1.0)
  return v * scale


def task_space_inertia(mass_matrix: jax.Array, jacobian: jax.Array,
                       singular_damping: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Lambda = (J H^-1 J^T)^-1 with a damped inverse; returns (Lambda (6, 6), H^-1 J^T (7, 6))."""
  chol = jax.scipy.linalg.cho_factor(mass_matrix)
  minv_jt = jax.scipy.linalg.cho_solve(chol, jacobian.T)
  inv_lambda = jnp.matmul(jacobian, minv_jt, precision=HIGHEST)
  inv_lambda = 0.5 * (inv_lambda + inv_lambda.T)
  evals, evecs = jnp.linalg.eigh(inv_lambda)
  evals = jnp.maximum(evals, 0.0)
  inv_evals = evals / (evals * evals + singular_damping * singular_damping)
  lam = jnp.matmul(evecs * inv_evals, evecs.T, precision=HIGHEST)
  return lam, minv_jt


def vic_torque(arm: ArmState, stiffness: jax.Array, target_pos: jax.Array,
               target_rot: jax.Array, force: jax.Array,
               params: VICParams) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Joint torques (7,) N m of the VIC law for one robot (vmap for a batch).

  Args:
    arm: sensed ``ArmState``.
    stiffness: (3,) diagonal translational stiffness K, N/m (>= 0).
    target_pos: (3,) target TCP position x_r, world frame, m.
    target_rot: (3, 3) target TCP orientation.
    force: (3,) sensed external force on the TCP (environment on robot), world frame, N.
    params: ``VICParams``.

  Returns:
    (tau, info) with tau clipped to +-tau_max and info holding the unclipped torque norm ratio
    ``saturation`` (max |tau_raw| / tau_max) and the commanded acceleration ``alpha`` (6,).
  """
  jac = arm.jacobian
  tcp_vel = jnp.matmul(jac, arm.qd, precision=HIGHEST)  # (6,) [linear; angular]
  mass = params.apparent_mass
  damping = damping_from_stiffness(stiffness, mass)
  alpha_lin = (damping * -tcp_vel[:3] + stiffness * (target_pos - arm.tcp_pos) + force) / mass
  k_rot = params.orientation_stiffness
  d_rot = 2.0 * params.orientation_damping_ratio * jnp.sqrt(k_rot * mass)
  alpha_rot = (k_rot * orientation_error(target_rot, arm.tcp_rot) - d_rot * tcp_vel[3:]) / mass
  alpha = jnp.concatenate([alpha_lin, alpha_rot])

  lam, minv_jt = task_space_inertia(arm.mass_matrix, jac, params.singular_damping)
  wrench = jnp.matmul(lam, alpha, precision=HIGHEST) - jnp.concatenate([force, jnp.zeros(3)])
  tau_task = jnp.matmul(jac.T, wrench, precision=HIGHEST)

  # Dynamically consistent null-space projection N^T = I - J^T Jbar^T, Jbar = H^-1 J^T Lambda.
  jbar = jnp.matmul(minv_jt, lam, precision=HIGHEST)  # (7, 6)
  null_proj = jnp.eye(robot.N_JOINTS) - jnp.matmul(jac.T, jbar.T, precision=HIGHEST)
  tau_posture = (params.nullspace_stiffness * (params.nullspace_target - arm.q)
                 - params.nullspace_damping * arm.qd)
  tau_null = jnp.matmul(null_proj, tau_posture, precision=HIGHEST)

  tau_raw = tau_task + arm.bias + tau_null
  tau = jnp.clip(tau_raw, -params.tau_max, params.tau_max)
  info = {"saturation": jnp.max(jnp.abs(tau_raw) / params.tau_max), "alpha": alpha}
  return tau, info
