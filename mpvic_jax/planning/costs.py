"""The planner's costs: plain functions ``cost(params, step: StepInfo) -> (...)`` of one predicted
step, summed over the horizon by ``mpc.MPVICPlanner`` (called once per step, or vmapped over the
steps); ``params`` is any pytree of traced values (weights you can change without recompiling).
``tracking_cost`` is eq. (7); ``exploration_cost`` is Algorithm 1's. To write a task cost, write
such a function, e.g. a cost on z only::

  def hold_height(params, step):
    return params["q"] * (step.target[..., 2] - step.next_obs[..., 2]) ** 2

``mpc`` re-exports every name here (``mpc.tracking_cost`` etc.).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mpvic_jax._checks import require_float


class StepInfo(NamedTuple):
  """One predicted step of a batch of rollouts (leading shape ``...``), the argument of a cost.

  Attributes:
    obs: (..., 6) state before the step (m, m/s, relative to home).
    next_obs: (..., 6) predicted state after it.
    stiffness: (..., 3) stiffness applied during the step, N/m.
    force: (..., 3) force assumed during the step, N.
    target: (..., 3) target during the step, m.
    epistemic: (..., 6) eq. (6) variance of the members' predicted Δs ('mean' propagation only;
      None with 'ts_inf').
    step: index of the step within the horizon (int32 scalar).
  """
  obs: jax.Array
  next_obs: jax.Array
  stiffness: jax.Array
  force: jax.Array
  target: jax.Array
  epistemic: jax.Array | None
  step: jax.Array


def _check_python_numbers(params, ranges: dict[str, tuple[float, bool, bool, str]]) -> None:
  """Range checks of a cost-parameter dataclass's fields that hold Python numbers (what a user
  types). Arrays pass unchecked: JAX rebuilds these pytrees with tracers, gradients and other
  leaves (``jax.tree.map``, ``jax.grad``) that are not cost weights. ``ranges``: field ->
  (low, low_open, inf allowed, unit)."""
  for name, (low, low_open, inf_ok, unit) in ranges.items():
    value = getattr(params, name)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
      require_float(name, value, low, low_open=low_open, allow_inf=inf_ok,
                    unit=unit + (" or inf" if inf_ok else ""))


@flax.struct.dataclass
class TrackingCostParams:
  """Weights of eq. (7), all traced. C = α_Q g(δp) (δpᵀQ_p δp + δvᵀQ_v δv) + α_R λ̃ᵀ R λ̃ with
  δp = s_r - x (m), δv = -ẋ (m/s), λ̃ = K / stiffness_scale (the eigenvalues of the diagonal K,
  normalised) and g = 1 + q_linear ‖δp‖ (q_linear = 0: constant Q; > 0: Q grows linearly with the
  deviation, for tracking).

  ``work_scale`` (N m) makes R a function of the state, as eq. (7) allows: on each axis R_i is
  divided by 1 + (|f_i δp_i| / work_scale)², f the force assumed during the step and δp = s_r - x
  before it, so compliance is given up on an axis only while the arm holds its target against a
  resisting force far from it (a push), and comes back at rest (f = 0) and at the target
  (δp → 0). inf (the default): constant R, the paper's cost.

  With the defaults a constant force F held against stiffness K costs about
  100 (F/K)² + α_R (K / 3000)², minimised at K ≈ (9e8 F² / α_R)^¼: 970 N/m for F = 10 N and
  α_R = 0.1, 1730 N/m for α_R = 0.01, K_min without force.

  Fields given as Python numbers are range-checked on construction (ValueError naming the
  field: weights >= 0, stiffness_scale > 0, work_scale > 0 or inf); arrays are not checked.
  """
  q_position: jax.Array = dataclasses.field(default_factory=lambda: jnp.full(3, 100.0))
  q_velocity: jax.Array = dataclasses.field(default_factory=lambda: jnp.full(3, 1.0))
  r: jax.Array = dataclasses.field(default_factory=lambda: jnp.ones(3))
  alpha_q: jax.Array = 1.0
  alpha_r: jax.Array = 0.1
  q_linear: jax.Array = 0.0
  stiffness_scale: jax.Array = 3000.0
  work_scale: jax.Array = float("inf")

  def __post_init__(self):
    _check_python_numbers(self, {
        "alpha_q": (0.0, False, False, ""), "alpha_r": (0.0, False, False, ""),
        "q_linear": (0.0, False, False, " (1/m)"),
        "stiffness_scale": (0.0, True, False, " (N/m)"),
        "work_scale": (0.0, True, True, " (N m)")})


def tracking_cost(params: TrackingCostParams, step: StepInfo) -> jax.Array:
  """Eq. (7) for one step: (...,)."""
  dpos = step.target - step.next_obs[..., :3]
  dvel = -step.next_obs[..., 3:]
  gain = params.alpha_q * (1.0 + params.q_linear * jnp.linalg.norm(dpos, axis=-1))
  state_cost = jnp.sum(params.q_position * dpos ** 2 + params.q_velocity * dvel ** 2, axis=-1)
  lam = step.stiffness / params.stiffness_scale
  work = jnp.abs(step.force * (step.target - step.obs[..., :3]))  # N m per axis
  r = params.r / (1.0 + (work / params.work_scale) ** 2)  # exactly params.r at work_scale inf
  return gain * state_cost + params.alpha_r * jnp.sum(r * lam ** 2, axis=-1)


@flax.struct.dataclass
class ExplorationCostParams:
  """Traced parameters of ``exploration_cost``.

  Attributes:
    output_scale: (6,) divides the epistemic variance per output (e.g. the normaliser's
      target_std², so position and velocity count alike).
    position_bound: m; a predicted TCP position beyond it on an axis (|x_i| from home) costs
      ``bound_weight`` x (excess, m)² per axis. inf (the default, the paper's cost): no bound.
    bound_weight: 1/m²; 1e6 makes 1 cm of excess outweigh any variance the cost sees.
  Python numbers are range-checked on construction (position_bound >= 0 or inf,
  bound_weight >= 0), as in ``TrackingCostParams``.
  """
  output_scale: jax.Array = dataclasses.field(default_factory=lambda: jnp.ones(6))
  position_bound: jax.Array = float("inf")
  bound_weight: jax.Array = 1e6

  def __post_init__(self):
    _check_python_numbers(self, {"position_bound": (0.0, False, True, " (m)"),
                                 "bound_weight": (0.0, False, False, " (1/m²)")})


def exploration_cost(params: ExplorationCostParams, step: StepInfo) -> jax.Array:
  """Algorithm 1: minus the (scaled) epistemic variance summed over outputs, plus the workspace
  penalty of predicted positions beyond ``position_bound``: (...,)."""
  if step.epistemic is None:
    raise ValueError("exploration_cost needs propagation='mean' (the epistemic variance of all "
                     "members at each step)")
  excess = jnp.maximum(jnp.abs(step.next_obs[..., :3]) - params.position_bound, 0.0)
  return (-jnp.sum(step.epistemic / params.output_scale, axis=-1)
          + params.bound_weight * jnp.sum(excess ** 2, axis=-1))
